//! The `Simulator` trait, and the embedded simulator that implements it.

use std::sync::Arc;

use ddn_dataset::ObjectType;
use ddn_metrics::{BBox, ObjectFact};
use serde::{Deserialize, Serialize};

use crate::action::{Action, Pose};
use crate::error::{Result, SimError};
use crate::house::House;
use crate::nav::NavGrid;
use crate::render::{CameraConfig, Frame, Renderer, Scene};

/// DDN's step limit.
pub const MAX_STEPS: u32 = 100;
/// AI2-THOR's `visibilityDistance` in DDN, and DDN's success distance, metres.
pub const VISIBILITY_M: f32 = 1.5;

/// Where and how an episode starts.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeStart {
    /// The house.
    pub house: Arc<House>,
    /// The agent's starting pose.
    pub pose: Pose,
    /// Steps before the episode is truncated (DDN: 100).
    pub max_steps: u32,
}

/// What the agent perceives after a reset or a step.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// The agent's pose.
    pub pose: Pose,
    /// Actions taken so far.
    pub steps: u32,
    /// The rendered frame, when the simulator renders.
    pub frame: Option<&'a Frame>,
}

/// The result of one action.
#[derive(Clone, Copy, Debug)]
pub struct StepOutcome<'a> {
    /// The observation after the action.
    pub observation: Observation<'a>,
    /// The action taken.
    pub action: Action,
    /// Whether it did what it says (a blocked move or a look past the limit fails and leaves
    /// the pose unchanged, as AI2-THOR's `lastActionSuccess`).
    pub success: bool,
    /// The agent chose Done.
    pub done: bool,
    /// The step limit was reached without Done.
    pub truncated: bool,
}

/// An object as seen from the current pose: the facts both AI2-THOR's metadata and DDN's
/// judge use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectView {
    /// Index into `house.objects`.
    pub object: usize,
    /// The object's id.
    pub object_id: String,
    /// Its type.
    pub object_type: ObjectType,
    /// Planar (x, z) distance from the agent to the object's centre, metres.
    pub planar_distance_m: f32,
    /// Distance from the camera to the object's centre, metres.
    pub camera_distance_m: f32,
    /// Pixels of the object in the current frame.
    pub pixels: u32,
    /// Its box in the current frame, when it has pixels.
    pub bbox: Option<BBox>,
}

impl ObjectView {
    /// AI2-THOR's metadata `visible` flag: in the frame and its centre within
    /// `visibilityDistance` (1.5 m) of the camera.
    pub fn visible(&self) -> bool {
        self.pixels > 0 && self.camera_distance_m <= VISIBILITY_M
    }

    /// DDN's success fact: at least one pixel in the frame and the planar distance to the
    /// centre at most 1.5 m. It differs from [`ObjectView::visible`]: the camera stands
    /// 1.576 m above the floor, so an object on the floor 1.2 m away is 1.97 m from the camera
    /// (not `visible`) but counts for success.
    pub fn in_success_range(&self) -> bool {
        self.pixels > 0 && self.planar_distance_m <= VISIBILITY_M
    }

    /// The judge's view of it (ddn-metrics).
    pub fn fact(&self) -> ObjectFact {
        ObjectFact {
            object_id: self.object_id.clone(),
            object_type: self.object_type.as_str().to_owned(),
            distance_m: self.planar_distance_m,
            in_frame: self.pixels > 0,
            bbox: self.bbox,
        }
    }
}

/// An environment for DDN: plain Rust values in and out, no tensors.
///
/// Lifecycle: [`Simulator::reset`] starts an episode; [`Simulator::step`] applies actions
/// until Done or the step limit; a step after the end, or before any reset, is an error.
pub trait Simulator {
    /// How this simulator fails (a pipe for AI2-THOR, bad input for the embedded one).
    type Error: std::error::Error + Send + Sync + 'static;

    /// Starts an episode.
    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation<'_>, Self::Error>;

    /// Applies one action.
    fn step(&mut self, action: Action) -> Result<StepOutcome<'_>, Self::Error>;

    /// The agent's pose (`None` before the first reset).
    fn pose(&self) -> Option<Pose>;

    /// Every object of the current house as seen from the current pose, rendering the view
    /// if needed: pixel counts, boxes, distances.
    fn object_views(&mut self) -> Result<Vec<ObjectView>, Self::Error>;

    /// The current house (object positions and types).
    fn house(&self) -> Option<&House>;

    /// The frame of the current pose, rendered now if the simulator did not render it with
    /// the last step (agents that look only at Done ask for it then).
    fn current_frame(&mut self) -> Result<&Frame, Self::Error>;
}

impl<S: Simulator + ?Sized> Simulator for &mut S {
    type Error = S::Error;
    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation<'_>, Self::Error> {
        (**self).reset(start)
    }
    fn step(&mut self, action: Action) -> Result<StepOutcome<'_>, Self::Error> {
        (**self).step(action)
    }
    fn pose(&self) -> Option<Pose> {
        (**self).pose()
    }
    fn object_views(&mut self) -> Result<Vec<ObjectView>, Self::Error> {
        (**self).object_views()
    }
    fn house(&self) -> Option<&House> {
        (**self).house()
    }
    fn current_frame(&mut self) -> Result<&Frame, Self::Error> {
        (**self).current_frame()
    }
}

impl<S: Simulator + ?Sized> Simulator for Box<S> {
    type Error = S::Error;
    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation<'_>, Self::Error> {
        (**self).reset(start)
    }
    fn step(&mut self, action: Action) -> Result<StepOutcome<'_>, Self::Error> {
        (**self).step(action)
    }
    fn pose(&self) -> Option<Pose> {
        (**self).pose()
    }
    fn object_views(&mut self) -> Result<Vec<ObjectView>, Self::Error> {
        (**self).object_views()
    }
    fn house(&self) -> Option<&House> {
        (**self).house()
    }
    fn current_frame(&mut self) -> Result<&Frame, Self::Error> {
        (**self).current_frame()
    }
}

/// Settings of the embedded simulator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// The camera.
    pub camera: CameraConfig,
    /// Render a frame after every reset and step (off: frames only on demand, for experts
    /// and fast rollouts).
    pub render: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            camera: CameraConfig::default(),
            render: true,
        }
    }
}

/// A house made ready for simulation: its navigation lattice and its triangles.
#[derive(Clone, Debug)]
pub struct PreparedHouse {
    /// The house.
    pub house: Arc<House>,
    /// Where the agent can stand and move.
    pub nav: Arc<NavGrid>,
    /// What the camera sees.
    pub scene: Arc<Scene>,
}

impl PreparedHouse {
    /// Validates the house, collision-checks its lattice and builds its triangles. A house
    /// with no free floor is an error.
    pub fn new(house: Arc<House>) -> Result<PreparedHouse> {
        house.validate()?;
        let nav = NavGrid::build(&house);
        if nav.free_count() == 0 {
            return Err(SimError::InvalidHouse {
                origin: house.name.clone(),
                element: "rooms".into(),
                message: "no floor position is free for an agent of radius 0.2 m".into(),
            });
        }
        let scene = Scene::build(&house)?;
        Ok(PreparedHouse {
            house,
            nav: Arc::new(nav),
            scene: Arc::new(scene),
        })
    }
}

#[derive(Clone, Debug)]
struct Running {
    prepared: PreparedHouse,
    pose: Pose,
    steps: u32,
    max_steps: u32,
    ended: bool,
    frame_pose: Option<Pose>,
}

/// The embedded simulator: AI2-THOR's navigation semantics as DDN uses them, on the CPU.
#[derive(Clone, Debug)]
pub struct EmbeddedSim {
    cfg: SimConfig,
    renderer: Renderer,
    frame: Frame,
    run: Option<Running>,
    known: Vec<PreparedHouse>,
}

impl EmbeddedSim {
    /// A simulator with `cfg`.
    pub fn new(cfg: SimConfig) -> Result<EmbeddedSim> {
        let renderer = Renderer::new(cfg.camera)?;
        Ok(EmbeddedSim {
            frame: Frame::new(&cfg.camera),
            cfg,
            renderer,
            run: None,
            known: Vec::new(),
        })
    }

    /// Registers prepared houses, so that [`Simulator::reset`] with one of their `Arc`s
    /// reuses the lattice and triangles instead of rebuilding them.
    pub fn register(&mut self, houses: impl IntoIterator<Item = PreparedHouse>) {
        self.known.extend(houses);
    }

    /// Starts an episode in an already prepared house (no re-validation, no rebuild).
    pub fn reset_prepared(
        &mut self,
        prepared: &PreparedHouse,
        pose: Pose,
        max_steps: u32,
    ) -> Result<Observation<'_>> {
        if !prepared.nav.admits(&pose) {
            return Err(SimError::UnreachablePose {
                pose: pose.to_string(),
                house: prepared.house.name.clone(),
            });
        }
        self.run = Some(Running {
            prepared: prepared.clone(),
            pose,
            steps: 0,
            max_steps,
            ended: false,
            frame_pose: None,
        });
        Ok(self.observe())
    }

    fn observe(&mut self) -> Observation<'_> {
        let Some(run) = self.run.as_mut() else {
            unreachable_observation()
        };
        let frame = if self.cfg.render {
            if run.frame_pose != Some(run.pose) {
                self.renderer
                    .render(&run.prepared.scene, &run.pose, &mut self.frame);
                run.frame_pose = Some(run.pose);
            }
            Some(&self.frame)
        } else {
            None
        };
        Observation {
            pose: run.pose,
            steps: run.steps,
            frame,
        }
    }

    /// The prepared house of the running episode.
    pub fn prepared(&self) -> Option<&PreparedHouse> {
        self.run.as_ref().map(|r| &r.prepared)
    }

    /// Renders the current pose (even when `render` is off) and returns the frame.
    pub fn render_now(&mut self) -> Result<&Frame> {
        let run = self
            .run
            .as_mut()
            .ok_or(SimError::Lifecycle("render before reset: call reset first"))?;
        if run.frame_pose != Some(run.pose) {
            self.renderer
                .render(&run.prepared.scene, &run.pose, &mut self.frame);
            run.frame_pose = Some(run.pose);
        }
        Ok(&self.frame)
    }

    /// Whether the running episode has ended (Done or truncation).
    pub fn ended(&self) -> bool {
        self.run.as_ref().is_some_and(|r| r.ended)
    }

    /// Actions taken in the running episode.
    pub fn steps(&self) -> u32 {
        self.run.as_ref().map_or(0, |r| r.steps)
    }

    /// The settings.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
}

fn unreachable_observation() -> ! {
    // `observe` is only called right after `run` was set.
    unreachable!("observation without an episode")
}

impl Simulator for EmbeddedSim {
    type Error = SimError;

    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation<'_>> {
        // Re-use the lattice and triangles when the same house comes again.
        let reuse = self
            .run
            .as_ref()
            .map(|r| &r.prepared)
            .filter(|p| Arc::ptr_eq(&p.house, &start.house))
            .or_else(|| {
                self.known
                    .iter()
                    .find(|p| Arc::ptr_eq(&p.house, &start.house))
            })
            .cloned();
        let prepared = match reuse {
            Some(p) => p,
            None => PreparedHouse::new(start.house.clone())?,
        };
        self.reset_prepared(&prepared, start.pose, start.max_steps)
    }

    fn step(&mut self, action: Action) -> Result<StepOutcome<'_>> {
        let run = self
            .run
            .as_mut()
            .ok_or(SimError::Lifecycle("step before reset: call reset first"))?;
        if run.ended {
            return Err(SimError::Lifecycle(
                "step after the episode ended (Done or step limit): call reset",
            ));
        }
        run.steps += 1;
        let mut success = true;
        let mut done = false;
        match action {
            Action::MoveAhead => {
                if run
                    .prepared
                    .nav
                    .can_move(run.pose.ix, run.pose.iz, run.pose.yaw)
                {
                    let (dx, dz) = run.pose.move_delta();
                    run.pose.ix += dx;
                    run.pose.iz += dz;
                } else {
                    success = false;
                }
            }
            Action::Done => done = true,
            other => match run.pose.after(other) {
                Some(p) => run.pose = p,
                None => success = false,
            },
        }
        let truncated = !done && run.steps >= run.max_steps;
        run.ended = done || truncated;
        let observation = self.observe();
        Ok(StepOutcome {
            observation,
            action,
            success,
            done,
            truncated,
        })
    }

    fn pose(&self) -> Option<Pose> {
        self.run.as_ref().map(|r| r.pose)
    }

    fn object_views(&mut self) -> Result<Vec<ObjectView>> {
        let frame = self.render_now()?;
        let detections = frame.detections();
        let Some(run) = self.run.as_ref() else {
            return Err(SimError::Lifecycle("object views before reset"));
        };
        let house = &run.prepared.house;
        let eye = [run.pose.x(), self.cfg.camera.eye_height_m, run.pose.z()];
        let mut det = detections.iter().peekable();
        let mut out = Vec::with_capacity(house.objects.len());
        for (i, o) in house.objects.iter().enumerate() {
            let (pixels, bbox) = match det.peek() {
                Some(d) if d.object == i => {
                    let d = det.next().copied();
                    d.map_or((0, None), |d| (d.pixels, Some(d.bbox)))
                }
                _ => (0, None),
            };
            let dx = o.center[0] - eye[0];
            let dz = o.center[2] - eye[2];
            let dy = o.center[1] - eye[1];
            out.push(ObjectView {
                object: i,
                object_id: o.id.clone(),
                object_type: o.object_type,
                planar_distance_m: (dx * dx + dz * dz).sqrt(),
                camera_distance_m: (dx * dx + dy * dy + dz * dz).sqrt(),
                pixels,
                bbox,
            });
        }
        Ok(out)
    }

    fn house(&self) -> Option<&House> {
        self.run.as_ref().map(|r| &*r.prepared.house)
    }

    fn current_frame(&mut self) -> Result<&Frame> {
        self.render_now()
    }
}
