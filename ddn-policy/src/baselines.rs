//! Baselines: random, the A*-following oracle, and frontier-based exploration with an
//! oracle recognizer (FBE*).

use std::collections::VecDeque;

use crate::map::{OccupancyMap, View, look_around};

use ddn_metrics::BBox;
use ddn_sim_bridge::{Action, CameraConfig, Frame, Observation, Pose, VISIBILITY_M};

use crate::error::PolicyError;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::agent::{Agent, Oracle, Task};

/// Uniform over the six actions; at Done, a box chosen uniformly among the instances with
/// pixels in the frame. Seeded: the same seed gives the same episode.
#[derive(Clone, Debug)]
pub struct RandomAgent {
    rng: ChaCha8Rng,
}

impl RandomAgent {
    /// A random agent drawing from its own ChaCha8 stream.
    pub fn new(seed: u64) -> RandomAgent {
        RandomAgent {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Agent for RandomAgent {
    type Error = PolicyError;
    fn name(&self) -> &str {
        "random"
    }
    fn reset(&mut self, _task: &Task<'_>) -> Result<(), PolicyError> {
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        Ok(Action::ALL[self.rng.random_range(0..Action::ALL.len())])
    }
    fn select_box(
        &mut self,
        _obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        let det = frame.detections();
        Ok((!det.is_empty()).then(|| det[self.rng.random_range(0..det.len())].bbox))
    }
    fn uses_frames(&self) -> bool {
        false
    }
}

/// What a starred baseline keeps of the oracle facts: the house and the targets, to
/// recognise a target in view and name its box.
#[derive(Clone, Debug, Default)]
struct Recognizer {
    house: Option<std::sync::Arc<ddn_sim_bridge::House>>,
    targets: Vec<usize>,
}

impl Recognizer {
    /// Takes the facts of `task`, or the error that says the runner gave none; returns them
    /// for the rest of the agent's reset.
    fn reset<'a>(
        &mut self,
        task: &Task<'a>,
        agent: &'static str,
    ) -> Result<Oracle<'a>, PolicyError> {
        let oracle = task.oracle.ok_or(PolicyError::NoOracle(agent))?;
        self.house = Some(oracle.house.clone());
        self.targets = oracle.targets.to_vec();
        Ok(oracle)
    }

    /// The box a recognizer names: the target detection with most pixels among the targets
    /// within 1.5 m (planar) of the agent.
    fn target_box(&self, pose: &Pose, frame: &Frame) -> Option<BBox> {
        let house = self.house.as_deref()?;
        frame
            .detections()
            .into_iter()
            .filter(|d| self.targets.contains(&d.object))
            .filter(|d| {
                let o = &house.objects[d.object];
                let (dx, dz) = (o.center[0] - pose.x(), o.center[2] - pose.z());
                (dx * dx + dz * dz).sqrt() <= VISIBILITY_M
            })
            .max_by_key(|d| (d.pixels, std::cmp::Reverse(d.object)))
            .map(|d| d.bbox)
    }
}

/// Follows the A* expert's actions and names the true box: the upper bound (privileged).
#[derive(Clone, Debug, Default)]
pub struct OracleAgent {
    plan: VecDeque<Action>,
    recognizer: Recognizer,
}

impl OracleAgent {
    /// A new oracle.
    pub fn new() -> OracleAgent {
        OracleAgent::default()
    }
}

impl Agent for OracleAgent {
    type Error = PolicyError;
    fn name(&self) -> &str {
        "oracle"
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        let oracle = self.recognizer.reset(task, "oracle")?;
        self.plan = oracle.expert_actions.iter().copied().collect();
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        Ok(self.plan.pop_front().unwrap_or(Action::Done))
    }
    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(self.recognizer.target_box(&obs.pose, frame))
    }
    fn uses_frames(&self) -> bool {
        false
    }
    fn privileged(&self) -> bool {
        true
    }
}

/// Frontier-based exploration (Yamauchi 1997) on an occupancy map built from depth, with an
/// oracle recognizer that calls Done as soon as an object satisfying the demand has pixels
/// in the frame within 1.5 m — the paper's FBE*, privileged recognition and all.
///
/// The map ([`OccupancyMap`]) is a 0.1 m grid: depth pixels (every 6th row and column) are
/// lifted to 3-D, floor hits and the rays to them mark free cells, hits between 0.05 m and
/// 1.8 m mark obstacles. The agent spins once, then walks a breadth-first path (over free
/// cells at least 0.2 m from any obstacle) to the nearest frontier, a free cell beside
/// unknown ones.
#[derive(Clone, Debug)]
pub struct FbeAgent {
    cam: CameraConfig,
    map: OccupancyMap,
    recognizer: Recognizer,
    spin: u32,
    last: Option<(Pose, Action)>,
    rng: ChaCha8Rng,
}

/// Floor hits of the renderer's exact depth lie within this of the floor.
const FBE_FLOOR_M: f32 = 0.05;

impl FbeAgent {
    /// An FBE* agent for frames from `cam`; `seed` breaks ties when no frontier is left.
    pub fn new(cam: CameraConfig, seed: u64) -> FbeAgent {
        FbeAgent {
            cam,
            map: OccupancyMap::new(),
            recognizer: Recognizer::default(),
            spin: 0,
            last: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Agent for FbeAgent {
    type Error = PolicyError;

    fn name(&self) -> &str {
        "fbe*"
    }

    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        self.recognizer.reset(task, "fbe*")?;
        self.map.reset([0.0; 2]);
        self.spin = 0;
        self.last = None;
        Ok(())
    }

    fn privileged(&self) -> bool {
        true
    }

    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        let pose = obs.pose;
        if self.last.is_none() {
            self.map.reset([pose.x(), pose.z()]);
        }
        let Some(frame) = obs.frame.as_deref() else {
            return Ok(Action::RotateRight); // no frames: nothing to map
        };
        // Oracle recognizer.
        if self.recognizer.target_box(&pose, frame).is_some() {
            return Ok(Action::Done);
        }
        let view = View::new(&self.cam, &pose, frame.width as f32, frame.height as f32);
        self.map.add_depth_image(&view, frame, FBE_FLOOR_M);
        // A blocked move marks the cell ahead as an obstacle.
        if let Some((p, Action::MoveAhead)) = self.last
            && p == pose
        {
            self.map.mark_blocked(&pose);
        }
        let action = match look_around(&pose, &mut self.spin) {
            Some(a) => a,
            None => self.map.toward_frontier(&pose, &mut self.rng),
        };
        self.last = Some((pose, action));
        Ok(action)
    }

    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(self.recognizer.target_box(&obs.pose, frame))
    }
}

/// Any agent with the oracle's stop (privileged, a starred row): Done as soon as an object
/// that satisfies the demand has pixels in the frame within 1.5 m, the test FBE\* stops by;
/// otherwise the inner agent acts, with no privileged fact of its own. It measures how
/// often an agent's walk passes a place where Done succeeds, whatever its own stop says.
/// The inner agent's own Done stands; give it a stop that never fires (for the learned
/// agents, a Done gate no frame passes, such as `score=-1,depth=0.01`) to measure its walk
/// alone. At Done it names the true box.
#[derive(Debug)]
pub struct OracleStop<A> {
    inner: A,
    name: String,
    recognizer: Recognizer,
}

impl<A: Agent<Error = PolicyError>> OracleStop<A> {
    /// `inner` with the oracle's stop.
    pub fn new(inner: A) -> OracleStop<A> {
        let name = format!("{} + oracle stop*", inner.name());
        OracleStop {
            inner,
            name,
            recognizer: Recognizer::default(),
        }
    }
}

impl<A: Agent<Error = PolicyError>> Agent for OracleStop<A> {
    type Error = PolicyError;

    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        self.recognizer.reset(task, "oracle stop")?;
        // The inner agent gets the oracle's facts only if it is starred itself.
        let inner_task = Task {
            demand: task.demand,
            oracle: if self.inner.privileged() {
                task.oracle
            } else {
                None
            },
        };
        self.inner.reset(&inner_task)
    }

    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        if let Some(frame) = obs.frame.as_deref()
            && self.recognizer.target_box(&obs.pose, frame).is_some()
        {
            return Ok(Action::Done);
        }
        self.inner.act(obs)
    }

    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(self.recognizer.target_box(&obs.pose, frame))
    }

    fn privileged(&self) -> bool {
        true
    }
}
