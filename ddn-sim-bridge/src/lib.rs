//! # ddn-sim-bridge
//!
//! The environment side of Demand-Driven Navigation (DDN): the [`Simulator`] trait (actions,
//! poses, observations and step outcomes in plain Rust types, no candle), and the embedded
//! simulator [`EmbeddedSim`] that reproduces AI2-THOR's navigation semantics as DDN uses them,
//! fast enough that data collection and evaluation take seconds on a CPU.
//!
//! - **Kinematics** (DDN's AI2-THOR settings): MoveAhead 0.25 m, all or nothing, for a
//!   capsule of radius 0.2 m and height 1.8 m; positions on a 0.05 m lattice (ties round away
//!   from zero, so a move and its reverse cancel exactly); RotateLeft/Right 30°; LookUp/Down
//!   30° within a horizon of [-30°, 60°]; camera 1.576 m above the floor, vertical field of
//!   view 90°, 300×300 by default; 100 steps. See [`action`] and [`nav`].
//! - **Houses**: a seeded generator of ProcTHOR-like houses whose object statistics and sizes
//!   are ProcTHOR's own ([`generator`]: room layout, walls with doors and windows, furniture
//!   that keeps a walkway, objects on receptacles and walls; [`tables`]), and a loader for
//!   ProcTHOR house JSON ([`procthor`]).
//! - **Rendering**: a CPU rasteriser producing RGB, depth and instance ids ([`render`]: a
//!   house's triangles built once into a [`Scene`], drawn by a [`Renderer`]), with per-object
//!   shapes and colours ([`shapes`]); the [`Frame`] it fills and the per-object boxes read
//!   from its segmentation ([`Detection`]) are in [`frame`].
//! - **Visibility**: both AI2-THOR's `visible` flag and DDN's success fact
//!   ([`ObjectView::visible`], [`ObjectView::in_success_range`]).
//!
//! ## Valid input
//!
//! A house file is untrusted input, so nothing is sized by an unchecked number.
//! [`load_house`] refuses a file over 16 MiB before reading it; every count and number of a
//! house is checked against [`limits`] before the lattice or the scene is built from it:
//! coordinates finite and within ±1,000 m, the house at most 64 m per side, walls and
//! ceilings at most 20 m high, objects at most 16 m per side, angles within ±3,600°, at most
//! 64 rooms of at most 64 floor points, 1,024 walls and 4,096 objects (doors, windows and
//! children included). The error names the house, the element, the value and the valid
//! range ([`House::check_limits`], run by [`House::validate`], [`NavGrid::try_build`] and
//! [`Scene::build`]). Real ProcTHOR houses are far inside: `train_4.json` is 79 kB, 14.7 m
//! across, with 104 objects.
//!
//! ## Where the embedded simulator differs from AI2-THOR
//!
//! Where AI2-THOR's controller code and the DDN environment are silent, ddn follows
//! AI2-THOR; where it cannot, it says so here.
//! - **Collision shapes.** AI2-THOR collides with mesh colliders; ddn with each object's
//!   bounding-box footprint (and zero-thickness walls). Concave assets therefore block more:
//!   an L-shaped ProcTHOR counter blocks its whole bounding rectangle, so a pose AI2-THOR
//!   allows inside the L can be blocked here (train_4.json's saved agent pose is one).
//! - **Grid.** AI2-THOR moves continuously and snaps only with `snapToGrid`; DDN's 30° turns
//!   make that snapping matter. ddn always snaps to 0.05 m, rounding ties away from zero, so
//!   the twelve moves are the exact 0.25 m vectors (0, 5), (3, 4), (4, 3), … in lattice ticks.
//! - **Sweep.** AI2-THOR's capsule cast stops a move at the first contact and then rejects
//!   it; ddn rejects a move whose swept disk (the segment between the two centres inflated
//!   by 0.2 m) touches any blocking footprint or wall — the same all-or-nothing rule.
//! - **Looks and Done** behave as in AI2-THOR: a look past the horizon limit fails and
//!   changes nothing; Done ends the episode and always succeeds.
//! - **Pictures.** Flat-shaded coloured boxes, not Unity's materials: types are recognisable
//!   by colour and silhouette ([`shapes`]), which is what a perception model trained on these
//!   frames can use; it will not transfer to AI2-THOR's images without retraining.
//! - **Depth** is the distance along the camera's forward axis (AI2-THOR's depth frame);
//!   `visible` uses the camera-to-centre distance (AI2-THOR's `visibilityDistance` 1.5 m),
//!   DDN's success uses the planar agent-to-centre distance.
//!
//! It depends on `ddn-dataset` (object types) and `ddn-metrics` (boxes, judge facts);
//! `ddn-policy` drives it. [`conformance::run_all`] checks any implementation of the trait.
//!
//! ```
//! use std::sync::Arc;
//! use ddn_sim_bridge::{Action, EmbeddedSim, GeneratorConfig, PreparedHouse, SimConfig, Simulator};
//!
//! let house = Arc::new(ddn_sim_bridge::generate_house(42, &GeneratorConfig::default())?);
//! let start = ddn_sim_bridge::conformance::a_start(&house)?;
//! let mut sim = EmbeddedSim::new(SimConfig::default(), PreparedHouse::new(house.clone())?)?;
//! let obs = sim.reset(&start)?;
//! let frame = obs.frame.expect("rendering is on");
//! assert_eq!(frame.rgb.len(), 300 * 300 * 3);
//! let out = sim.step(Action::RotateLeft)?;
//! assert!(out.success() && !out.done);
//! assert_eq!(out.observation.pose.yaw_deg(), 330);
//! let views = sim.object_views()?;
//! assert_eq!(views.len(), house.objects.len());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

pub mod action;
pub mod conformance;
mod embedded;
pub mod episode;
mod error;
pub mod expert;
pub mod frame;
pub mod generator;
pub mod geometry;
pub mod house;
pub mod limits;
pub mod nav;
pub mod procthor;
pub mod render;
pub mod shapes;
mod sim;
pub mod tables;
pub mod thor;

pub use action::{Action, Pose};
pub use embedded::{EmbeddedSim, PreparedHouse, SimConfig};
pub use episode::{Episode, Skip, SkipCounts, draw_episode, setting_splits, targets_of};
pub use error::{Result, SimError};
pub use expert::{Expert, ExpertConfig, ExpertStats, NoPlan, Plan};
pub use frame::{Detection, Frame};
pub use generator::{GeneratorConfig, HouseSplit, generate_house};
pub use house::{House, Object, Room, RoomType, Support, Wall};
pub use nav::NavGrid;
pub use procthor::{HouseLine, LoadedHouse, load_house, load_house_lines, parse_house};
pub use render::{CameraConfig, Renderer, Scene};
pub use sim::{
    BadHouseRef, EpisodeStart, HouseRef, MAX_STEPS, ObjectView, Observation, Simulator,
    StepOutcome, VISIBILITY_M,
};
pub use thor::{ThorConfig, ThorError, ThorPool, ThorSim};
