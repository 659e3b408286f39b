//! # ddn-grounding
//!
//! What the Demand-Driven Navigation (DDN) agent sees, and which box it names. Its place in
//! the pipeline: **perception now** — an RGB frame becomes up to k object proposals (a box,
//! an objectness score and an embedding in the text encoder's space, so that the attribute
//! module trained on language applies to what the camera sees) plus a global image feature;
//! **the visual-grounding selector** — at Done, a classifier over the final frame's
//! proposals picks the box that satisfies the demand, which `ddn-metrics` judges (IoU > 0.5
//! with a satisfying object in range).
//!
//! It reads plain RGB images ([`RgbImage`]), never a simulator: `ddn-policy` fills them from
//! simulator frames, so the same code runs on AI2-THOR frames or photos. It depends on
//! `ddn-attribute` (encoders, the neural-network toolkit) and `ddn-metrics` (boxes).
//!
//! Speed on the CPU: set `RAYON_NUM_THREADS` in the process that perceives (the `ddn`
//! binary sets it at start). candle 0.11's matrix product asks for its thread count on every
//! call, and without the variable it reads and parses `/proc/cpuinfo` each time: a 300 × 300
//! frame on two threads took 3.50 ms without it and 3.11 ms with it in the crate's bench.
//!
//! The pieces:
//! - [`Perception`], [`Proposal`], [`Percept`]: the interface; [`RgbImage`]: the input.
//! - [`FrontEnd`] ([`front_end`]): the learned front end, a small encoder–decoder CNN
//!   with TTFNet-style box heads (an objectness heatmap and distances to the box's sides)
//!   and an embedding head into the text space; [`decode`]: peaks and NMS;
//!   [`FrontEnd::perceive_boxes`]: the segmentation-proposal upper bound (true boxes,
//!   learned embeddings; privileged); [`depth`]: the coarse depth it learns from RGB, so
//!   its global feature says where there is room to move; [`refine`]: the box refiner, a
//!   second look at each proposal cropped out of the full frame, which regresses its box
//!   again (attached with [`FrontEnd::with_refiner`], loaded with the checkpoint).
//! - [`loss`] and [`train`]: its targets, losses (focal, GIoU, symmetric InfoNCE against the
//!   type phrases), a resumable trainer and [`train::load_front_end_for`]; [`eval`] and
//!   [`matching`]: box and type scores; [`transfer`]: does the attribute module, trained on
//!   text, rank what the camera sees?
//! - [`Selector`], [`Candidates`], [`Selection`] ([`selector`]): the selector interface;
//!   [`AttributeArgmax`]: training-free; [`VgModel`] ([`vg`]): the trained classifier, its
//!   examples, loss, resumable trainer and [`vg::selection_scores`].
//!
//! **Status:** perception is built, trained by `ddn train perception` and scored (boxes,
//! types, the segmentation upper bound and the language → vision transfer); the selector
//! is built, trained by `ddn train grounding` and scored (selection accuracy given a
//! navigation success, SSR).
//!
//! ```
//! use ddn_grounding::decode::{HeadMaps, decode_peaks};
//! // A 2 × 2 grid at stride 8 with one object peaking in cell (0, 1), whose centre is
//! // (12, 4): its box reaches 3 pixels left and right of it and 2 up and down.
//! let heat = [0.1, 0.9, 0.2, 0.3];
//! let ltrb = [0.0, 3.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0];
//! let maps = HeadMaps { w: 2, h: 2, stride: 8.0, heat: &heat, ltrb: &ltrb };
//! let peaks = decode_peaks(&maps, 16, 0.5, None, 16.0, 16.0);
//! assert_eq!(peaks.len(), 1);
//! assert_eq!(peaks[0].bbox, ddn_metrics::BBox::new(9.0, 2.0, 15.0, 6.0));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

pub mod clip;
pub mod decode;
pub mod depth;
mod error;
pub mod eval;
pub mod front_end;
mod image;
pub mod loss;
pub mod matching;
mod perception;
pub mod refine;
pub mod selector;
pub mod train;
pub mod transfer;
pub mod vg;

pub use depth::DepthGrid;
pub use error::{GroundingError, Result};
pub use front_end::{FrontEnd, FrontEndConfig, Heads};
pub use image::RgbImage;
pub use perception::{DEFAULT_K, Percept, Perception, Proposal};
pub use selector::{AttributeArgmax, Candidates, Selection, Selector};
pub use vg::{VgConfig, VgModel};
