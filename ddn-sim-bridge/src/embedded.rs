//! The embedded simulator: AI2-THOR's navigation semantics as DDN uses them, on the CPU.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::action::{Action, Pose};
use crate::error::{Result, SimError};
use crate::frame::Frame;
use crate::house::House;
use crate::nav::NavGrid;
use crate::render::{CameraConfig, Renderer, Scene};
use crate::sim::{EpisodeStart, ObjectView, Observation, Simulator, StepOutcome};

/// Settings of the embedded simulator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// The camera.
    pub camera: CameraConfig,
    /// Render a frame after every reset and step (off: frames only on demand, through
    /// [`Simulator::current_frame`], for experts and fast rollouts).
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

/// A house made ready for simulation: its navigation lattice and its triangles. Cloning
/// shares them.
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
        let nav = NavGrid::try_build(&house)?;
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

#[derive(Clone, Copy, Debug)]
struct Running {
    pose: Pose,
    steps: u32,
    max_steps: u32,
    ended: bool,
}

/// The embedded simulator, bound to one prepared house (move it to another with
/// [`EmbeddedSim::set_house`], which keeps the frame buffers).
#[derive(Clone, Debug)]
pub struct EmbeddedSim {
    cfg: SimConfig,
    renderer: Renderer,
    prepared: PreparedHouse,
    /// Shared with the observations handed out; rendering into it copies only when an agent
    /// still holds the last frame.
    frame: Arc<Frame>,
    /// The pose `frame` shows.
    frame_pose: Option<Pose>,
    run: Option<Running>,
}

impl EmbeddedSim {
    /// A simulator with `cfg` in `house`.
    pub fn new(cfg: SimConfig, house: PreparedHouse) -> Result<EmbeddedSim> {
        let renderer = Renderer::new(cfg.camera)?;
        Ok(EmbeddedSim {
            frame: Arc::new(Frame::new(&cfg.camera)),
            cfg,
            renderer,
            prepared: house,
            frame_pose: None,
            run: None,
        })
    }

    /// Moves the simulator to another house; the next episode needs a [`Simulator::reset`].
    pub fn set_house(&mut self, house: PreparedHouse) {
        self.prepared = house;
        self.frame_pose = None;
        self.run = None;
    }

    /// The prepared house.
    pub fn prepared(&self) -> &PreparedHouse {
        &self.prepared
    }

    /// Renders the current pose unless the frame already shows it.
    fn render_if_stale(&mut self, pose: Pose) -> &Arc<Frame> {
        if self.frame_pose != Some(pose) {
            let frame = Arc::make_mut(&mut self.frame);
            self.renderer.render(&self.prepared.scene, &pose, frame);
            self.frame_pose = Some(pose);
        }
        &self.frame
    }

    fn observe(&mut self, run: Running, last_action_success: bool) -> Observation {
        let frame = self
            .cfg
            .render
            .then(|| self.render_if_stale(run.pose).clone());
        Observation {
            pose: run.pose,
            steps: run.steps,
            frame,
            last_action_success,
        }
    }

    /// Renders the current pose (even when `render` is off) and returns the frame.
    pub fn render_now(&mut self) -> Result<&Frame> {
        let pose = self
            .run
            .map(|r| r.pose)
            .ok_or(SimError::Lifecycle("render before reset: call reset first"))?;
        Ok(self.render_if_stale(pose))
    }

    /// Whether the running episode has ended (Done or truncation).
    pub fn ended(&self) -> bool {
        self.run.is_some_and(|r| r.ended)
    }

    /// Actions taken in the running episode.
    pub fn steps(&self) -> u32 {
        self.run.map_or(0, |r| r.steps)
    }

    /// The settings.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
}

impl Simulator for EmbeddedSim {
    type Error = SimError;

    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation> {
        if !self.prepared.nav.admits(&start.pose) {
            return Err(SimError::UnreachablePose {
                pose: start.pose.to_string(),
                house: self.prepared.house.name.clone(),
            });
        }
        let run = Running {
            pose: start.pose,
            steps: 0,
            max_steps: start.max_steps,
            ended: false,
        };
        self.run = Some(run);
        Ok(self.observe(run, true))
    }

    fn step(&mut self, action: Action) -> Result<StepOutcome> {
        let mut run = self
            .run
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
                if self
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
        self.run = Some(run);
        Ok(StepOutcome {
            observation: self.observe(run, success),
            action,
            done,
            truncated,
        })
    }

    fn pose(&self) -> Option<Pose> {
        self.run.map(|r| r.pose)
    }

    fn object_views(&mut self) -> Result<Vec<ObjectView>> {
        let pose = self.run.map(|r| r.pose).ok_or(SimError::Lifecycle(
            "object views before reset: call reset first",
        ))?;
        let detections = self.render_if_stale(pose).detections();
        let house = &self.prepared.house;
        let eye = [pose.x(), self.cfg.camera.eye_height_m, pose.z()];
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
            out.push(ObjectView::seen_from(i, o, o.center, eye, pixels, bbox));
        }
        Ok(out)
    }

    fn house(&self) -> &Arc<House> {
        &self.prepared.house
    }

    fn current_frame(&mut self) -> Result<Arc<Frame>> {
        self.render_now()?;
        Ok(self.frame.clone())
    }
}
