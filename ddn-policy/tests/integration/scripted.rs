//! Test doubles for the seam between the runner and simulators: a scripted corridor
//! simulator (not the embedded one), a scripted walker, and a probe of the oracle facts.

use std::sync::{Arc, Mutex};

use ddn_dataset::ObjectType;
use ddn_metrics::{BBox, Setting};
use ddn_policy::{Agent, PolicyError, Task};
use ddn_sim_bridge::{
    Action, CameraConfig, Episode, EpisodeStart, Frame, House, HouseRef, Object, ObjectView,
    Observation, Pose, Simulator, StepOutcome, Support,
};

/// Where the target stands (z, metres): 1.35 m from the third cell, 1.6 m from the second.
const TARGET_Z: f32 = 2.1;
/// The target's box in every frame.
pub const TARGET_BOX: BBox = BBox {
    x0: 2.0,
    y0: 2.0,
    x1: 6.0,
    y1: 6.0,
};
/// Moves before the corridor's end.
const CELLS: i32 = 3;

#[derive(Debug, thiserror::Error)]
#[error("scripted corridor: {0}")]
pub struct CorridorError(String);

/// A corridor along +z: MoveAhead works three times, then the wall blocks it; turns and looks
/// always work. One cup stands at the far end, always in frame.
pub struct Corridor {
    house: Arc<House>,
    pose: Option<Pose>,
    steps: u32,
    max_steps: u32,
    ended: bool,
    frame: Arc<Frame>,
}

impl Corridor {
    pub fn new(house: &HouseRef) -> Result<Corridor, CorridorError> {
        let HouseRef::Scene(name) = house else {
            return Err(CorridorError(format!("{house} is not a scene")));
        };
        if name != "corridor" && name != "corridor-2" {
            return Err(CorridorError(format!("no scene {name:?} (attic?)")));
        }
        let cup = Object {
            id: "Cup|1".into(),
            object_type: ObjectType::Cup,
            asset_id: None,
            center: [0.0, 0.9, TARGET_Z],
            size: [0.1, 0.1, 0.1],
            yaw_deg: 0.0,
            room: Some(0),
            parent: None,
            support: Support::Floor,
        };
        Ok(Corridor {
            house: Arc::new(House {
                name: name.clone(),
                rooms: Vec::new(),
                walls: Vec::new(),
                objects: vec![cup],
                ceiling_m: 2.5,
            }),
            pose: None,
            steps: 0,
            max_steps: 0,
            ended: false,
            frame: Arc::new(Frame::new(&CameraConfig::with_size(8, 8))),
        })
    }

    fn observe(&self, success: bool) -> Observation {
        Observation {
            pose: self.pose.unwrap_or(Pose {
                ix: 0,
                iz: 0,
                yaw: 0,
                horizon: 0,
            }),
            steps: self.steps,
            frame: None,
            last_action_success: success,
        }
    }
}

impl Simulator for Corridor {
    type Error = CorridorError;

    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation, CorridorError> {
        self.pose = Some(start.pose);
        self.steps = 0;
        self.max_steps = start.max_steps;
        self.ended = false;
        Ok(self.observe(true))
    }

    fn step(&mut self, action: Action) -> Result<StepOutcome, CorridorError> {
        let mut pose = self
            .pose
            .ok_or_else(|| CorridorError("step before reset".into()))?;
        if self.ended {
            return Err(CorridorError("step after the end".into()));
        }
        self.steps += 1;
        let mut success = true;
        match action {
            Action::MoveAhead if pose.iz < CELLS * 5 => pose.iz += 5,
            Action::MoveAhead => success = false,
            Action::Done => {}
            other => pose = pose.after(other).unwrap_or(pose),
        }
        self.pose = Some(pose);
        let done = action == Action::Done;
        let truncated = !done && self.steps >= self.max_steps;
        self.ended = done || truncated;
        Ok(StepOutcome {
            observation: self.observe(success),
            action,
            done,
            truncated,
        })
    }

    fn pose(&self) -> Option<Pose> {
        self.pose
    }

    fn object_views(&mut self) -> Result<Vec<ObjectView>, CorridorError> {
        let pose = self
            .pose
            .ok_or_else(|| CorridorError("views before reset".into()))?;
        let o = &self.house.objects[0];
        let d = (o.center[2] - pose.z()).abs();
        Ok(vec![ObjectView {
            object: 0,
            object_id: o.id.clone(),
            object_type: o.object_type,
            planar_distance_m: d,
            camera_distance_m: d,
            pixels: 16,
            bbox: Some(TARGET_BOX),
        }])
    }

    fn house(&self) -> &Arc<House> {
        &self.house
    }

    fn current_frame(&mut self) -> Result<Arc<Frame>, CorridorError> {
        Ok(self.frame.clone())
    }
}

/// Two episodes, one per corridor scene.
pub fn episodes() -> Vec<Episode> {
    (0..2)
        .map(|k| Episode {
            id: format!("scripted/{k}"),
            setting: Setting::SeenHouseSeenInstruction,
            house: HouseRef::Scene(if k == 0 { "corridor" } else { "corridor-2" }.into()),
            start: Pose {
                ix: 0,
                iz: 0,
                yaw: 0,
                horizon: 0,
            },
            demand: "I am thirsty.".into(),
            satisfying_types: vec![ObjectType::Cup],
            targets: vec!["Cup|1".into()],
            expert_actions: vec![Action::MoveAhead; 3]
                .into_iter()
                .chain([Action::Done])
                .collect(),
            shortest_path_m: 0.75,
        })
        .collect()
}

/// Moves ahead `n` times (counting blocked moves), then calls Done and names the target.
pub struct Walker {
    n: u32,
    moved: u32,
}

impl Walker {
    pub fn new(n: u32) -> Walker {
        Walker { n, moved: 0 }
    }
}

impl Agent for Walker {
    type Error = PolicyError;
    fn name(&self) -> &str {
        "walker"
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        assert!(task.oracle.is_none(), "the walker is not privileged");
        self.moved = 0;
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        assert!(
            obs.frame.is_some(),
            "walkers use frames: the rollout must fill them"
        );
        // The fourth move in a three-cell corridor is the first to fail.
        assert_eq!(obs.last_action_success, self.moved <= CELLS as u32);
        if self.moved < self.n {
            self.moved += 1;
            return Ok(Action::MoveAhead);
        }
        Ok(Action::Done)
    }
    fn select_box(
        &mut self,
        _obs: &Observation,
        _frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(Some(TARGET_BOX))
    }
}

/// Records whether it was given oracle facts, then calls Done.
pub struct Probe<'a> {
    privileged: bool,
    seen: &'a Mutex<Vec<bool>>,
}

impl<'a> Probe<'a> {
    pub fn new(privileged: bool, seen: &'a Mutex<Vec<bool>>) -> Probe<'a> {
        Probe { privileged, seen }
    }
}

impl Agent for Probe<'_> {
    type Error = PolicyError;
    fn name(&self) -> &str {
        "probe"
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        if let Ok(mut s) = self.seen.lock() {
            s.push(task.oracle.is_some());
        }
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        Ok(Action::Done)
    }
    fn select_box(
        &mut self,
        _obs: &Observation,
        _frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(None)
    }
    fn uses_frames(&self) -> bool {
        false
    }
    fn privileged(&self) -> bool {
        self.privileged
    }
}

/// Wraps an agent and hides that it is privileged, so the runner gives it no oracle.
pub struct Unprivileged<A>(pub A);

impl<A: Agent> Agent for Unprivileged<A> {
    type Error = A::Error;
    fn name(&self) -> &str {
        self.0.name()
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), A::Error> {
        self.0.reset(task)
    }
    fn act(&mut self, obs: &Observation) -> Result<Action, A::Error> {
        self.0.act(obs)
    }
    fn select_box(&mut self, obs: &Observation, frame: &Frame) -> Result<Option<BBox>, A::Error> {
        self.0.select_box(obs, frame)
    }
}
