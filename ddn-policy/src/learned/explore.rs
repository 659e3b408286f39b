//! **Beyond the paper: a modular DDN agent** ([`ExploreAgent`]). The learned policy's walk
//! is what limits the DDN agent here (the policy sections of README.md): FBE\*, frontier
//! exploration with an oracle recognizer, reaches 43–53% NSR where the learned agent
//! reaches 10–20%. This agent keeps the method's recognition, the perception front end's
//! proposals read through the attribute module under the demand, and replaces the learned
//! walk with a hand-built one over a map of what it has seen:
//!
//! - **The map** ([`OccupancyMap`]) is built from the log-depth the front end's depth
//!   head predicts from RGB (its 16 × 16 grid, each cell lifted to 3-D through the
//!   camera) and from blocked moves (AI2-THOR's `lastActionSuccess`). It reads the agent's
//!   own pose, which AI2-THOR's agent metadata and Habitat's GPS+compass give and which the
//!   paper's agent does not read.
//! - **Done** when a proposal's attribute score and predicted depth pass the
//!   [`ExploreConfig`]'s thresholds (the learned agent's [`DoneGate`], here the whole
//!   Done decision), and, with `p=P`, when the run's trained policy, run beside the walk on
//!   the same frames and fed the explorer's own actions, gives Done a probability of at
//!   least P: the policy as a learned recognizer of where to stop, its moves unused; and,
//!   with `vg=C`, where a trained visual-grounding selector picks a proposal with a
//!   confidence of at least C.
//! - **Approach**: a proposal whose score passes the approach threshold becomes a goal,
//!   placed on the map at its box centre's predicted depth; the agent walks a
//!   breadth-first path to within 0.9 m of it, turns to face it, and gives it up if no
//!   Done follows (or after [`GOAL_PATIENCE`] steps).
//! - **Otherwise it explores**: one turn on the spot, then the nearest frontier (a seen
//!   free cell beside unseen ones), as FBE\* does.
//!
//! It reads no privileged fact: RGB, its pose and the collision bit. Its thresholds are
//! chosen on validation houses (`ddn validate --agent explore`).

use std::sync::Arc;

use ddn_attribute::nn::LstmState;
use ddn_grounding::DepthGrid;
use ddn_metrics::BBox;
use ddn_sim_bridge::{Action, CameraConfig, Frame, Observation, Pose};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::agent::{Agent, Task};
use crate::error::{PolicyError, Result};
use crate::frames::rgb_image;
use crate::learned::agent::{DdnModels, DoneGate, done_probability};
use crate::learned::features::{StepEncoder, StepFeatures};
use crate::learned::grounding::{Grounder, Proposals};
use crate::learned::model::START_ACTION;
use crate::map::{OccupancyMap, View, look_around, steer};

/// Steps the agent spends walking to one goal before it gives the goal up.
pub const GOAL_PATIENCE: u32 = 30;
/// The agent stops walking to a goal within this many metres of it (planar), under the
/// 1.5 m of a success, to leave room for the predicted depth's error.
pub const REACH_M: f32 = 0.9;
/// A proposal placed within this many metres of a goal given up is not a goal again.
pub const REJECT_RADIUS_M: f32 = 0.75;
/// Predicted depths farther than this are not mapped (the depth head's error grows with
/// distance).
pub const PREDICTED_RANGE_M: f32 = 4.0;

/// The explorer's thresholds (see the [module docs](self)), written and parsed as
/// `score=0.7,depth=1.5,p=0.2,approach=0.6` (`score`, `depth` or `p` at least; no
/// `approach`: it never walks toward what it sees, only explores).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExploreConfig {
    /// When the agent calls Done: a proposal of at least this score and at most this
    /// predicted depth, and (`p`) at least this Done probability of the run's policy.
    pub done: DoneGate,
    /// The least score of a proposal the agent walks toward; None: it does not.
    pub approach: Option<f32>,
    /// Predicted-depth hits less than this high above the floor count as floor (the depth
    /// head's error puts floor hits some centimetres above or below it).
    pub floor_m: f32,
    /// The least confidence of a trained selector's pick that lets Done stand (with a
    /// selector given to [`ExploreModels::new`]); None: no selector test.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vg: Option<f32>,
    /// What the map is built from: the front end's predicted depth (RGB only, the default)
    /// or the simulator's depth image (an RGB-D agent, as AI2-THOR can render one).
    #[serde(default)]
    pub map: MapDepth,
}

/// What [`ExploreAgent`] maps from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MapDepth {
    /// The depth the front end predicts from RGB.
    #[default]
    Predicted,
    /// The camera's depth image (a depth sensor; every 6th pixel of a 300 px frame).
    Sensor,
}

/// The default floor band of predicted depth, in metres.
pub const PREDICTED_FLOOR_M: f32 = 0.25;

impl std::fmt::Display for ExploreConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.done)?;
        if let Some(a) = self.approach {
            write!(f, ",approach={a}")?;
        }
        if self.floor_m != PREDICTED_FLOOR_M {
            write!(f, ",floor={}", self.floor_m)?;
        }
        if let Some(c) = self.vg {
            write!(f, ",vg={c}")?;
        }
        if self.map == MapDepth::Sensor {
            write!(f, ",map=sensor")?;
        }
        Ok(())
    }
}

impl std::str::FromStr for ExploreConfig {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<ExploreConfig, String> {
        let mut gate = Vec::new();
        let mut approach = None;
        let mut floor_m = PREDICTED_FLOOR_M;
        let mut map = MapDepth::Predicted;
        let mut vg = None;
        for part in s.split(',') {
            let (key, value) = part.split_once('=').ok_or_else(|| {
                format!(
                    "{part:?} in {s:?} is not KEY=VALUE; an explorer is score=S[,depth=D][,p=P][,vg=C][,approach=A][,floor=F][,map=M]"
                )
            })?;
            let number = || {
                value
                    .trim()
                    .parse::<f32>()
                    .map_err(|_| format!("{key}={value:?} in {s:?}: the value is not a number"))
            };
            match key.trim() {
                "approach" => {
                    let v = number()?;
                    if !(-1.0..=1.0).contains(&v) {
                        return Err(format!(
                            "approach={v} in {s:?}: an attribute score is a cosine, in -1..=1"
                        ));
                    }
                    approach = Some(v);
                }
                "floor" => {
                    let v = number()?;
                    if !(v.is_finite() && v > 0.0 && v < 1.0) {
                        return Err(format!(
                            "floor={v} in {s:?}: the floor band is between 0 and 1 metre"
                        ));
                    }
                    floor_m = v;
                }
                "vg" => {
                    let v = number()?;
                    if !(0.0..=1.0).contains(&v) {
                        return Err(format!(
                            "vg={v} in {s:?}: a selector's confidence is a probability, in 0..=1"
                        ));
                    }
                    vg = Some(v);
                }
                "map" => {
                    map = match value.trim() {
                        "predicted" => MapDepth::Predicted,
                        "sensor" => MapDepth::Sensor,
                        other => {
                            return Err(format!(
                                "map={other:?} in {s:?}: the map is built from predicted or sensor depth"
                            ));
                        }
                    };
                }
                _ => gate.push(part),
            }
        }
        if gate.is_empty() {
            return Err(format!(
                "{s:?} says nothing of when to call Done; give score=S, depth=D or p=P"
            ));
        }
        let done: DoneGate = gate.join(",").parse()?;
        Ok(ExploreConfig {
            done,
            approach,
            floor_m,
            vg,
            map,
        })
    }
}

/// What every explorer of a run shares: the run's models (the step encoder, the demand
/// features and the policy whose Done probability `p=` reads), the camera and the
/// thresholds.
pub struct ExploreModels {
    ddn: Arc<DdnModels>,
    grounder: Option<Arc<Grounder>>,
    camera: CameraConfig,
    config: ExploreConfig,
}

impl std::fmt::Debug for ExploreModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExploreModels")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl ExploreModels {
    /// The explorer's models on a run's `ddn` models (their Done gate is not used: the
    /// explorer's is `config.done`). Errors when the front end has no depth head (the map
    /// is built from it, and the Done test reads it), or when the run's proposals are the
    /// segmentation boxes, or when `config` tests a selector's confidence (`vg=`) and no
    /// `grounder` is given.
    pub fn new(
        ddn: Arc<DdnModels>,
        grounder: Option<Arc<Grounder>>,
        camera: CameraConfig,
        config: ExploreConfig,
    ) -> Result<ExploreModels> {
        if config.vg.is_some() && grounder.is_none() {
            return Err(PolicyError::Model(format!(
                "the explorer {config} tests a selector's confidence, and no selector was given (--grounding DIR)"
            )));
        }
        if !ddn.encoder().front_end().config().depth {
            return Err(PolicyError::Model(
                "the explorer maps what it sees from the front end's predicted depth, and this front end has no depth head".into(),
            ));
        }
        if ddn.proposals() != Proposals::Learned {
            return Err(PolicyError::Model(
                "the explorer reads the front end's own proposals; this run's are the segmentation boxes".into(),
            ));
        }
        Ok(ExploreModels {
            ddn,
            grounder,
            camera,
            config,
        })
    }

    /// The thresholds.
    pub fn config(&self) -> ExploreConfig {
        self.config
    }

    /// The step encoder.
    pub fn encoder(&self) -> &StepEncoder {
        self.ddn.encoder()
    }
}

/// A place the agent walks to: where a promising proposal was seen.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Goal {
    at: [f32; 2],
    score: f32,
    steps: u32,
}

/// The modular DDN agent (see the [module docs](self)).
#[derive(Debug)]
pub struct ExploreAgent {
    name: String,
    models: Arc<ExploreModels>,
    map: OccupancyMap,
    demand: Vec<f32>,
    /// What the policy reads of the demand, its state and its previous-action input, when
    /// `p=` runs it beside the walk.
    instruction: Vec<f32>,
    shadow: Option<(LstmState, usize)>,
    spin: u32,
    last: Option<(Pose, Action)>,
    goal: Option<Goal>,
    rejected: Vec<[f32; 2]>,
    features: Option<StepFeatures>,
    rng: ChaCha8Rng,
}

impl ExploreAgent {
    /// An explorer named `name` (for tables) on shared models; `seed` breaks ties when no
    /// frontier is left.
    pub fn new(name: impl Into<String>, models: Arc<ExploreModels>, seed: u64) -> ExploreAgent {
        ExploreAgent {
            name: name.into(),
            models,
            map: OccupancyMap::new(),
            demand: Vec::new(),
            instruction: Vec::new(),
            shadow: None,
            spin: 0,
            last: None,
            goal: None,
            rejected: Vec::new(),
            features: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The features of the last frame it acted on.
    pub fn last_features(&self) -> Option<&StepFeatures> {
        self.features.as_ref()
    }

    /// The map so far.
    pub fn map(&self) -> &OccupancyMap {
        &self.map
    }

    /// Adds the predicted depth grid of a frame seen through `view` to the map: each
    /// cell's centre at its depth, within [`PREDICTED_RANGE_M`].
    fn integrate(&mut self, view: &View, grid: &DepthGrid, w: f32, h: f32) {
        let side = grid.side as f32;
        let samples = grid.log_depth.iter().enumerate().map(|(i, &l)| {
            let (r, c) = ((i / grid.side) as f32, (i % grid.side) as f32);
            ((c + 0.5) * w / side, (r + 0.5) * h / side, l.exp())
        });
        self.map
            .add_samples(view, samples, PREDICTED_RANGE_M, self.models.config.floor_m);
    }

    /// The most promising proposal of this frame to walk to: the highest score at least
    /// the approach threshold, placed at its box centre's predicted depth, away from the
    /// goals given up.
    fn candidate(&self, view: &View, f: &StepFeatures) -> Option<Goal> {
        let a = self.models.config.approach?;
        f.scores
            .iter()
            .zip(&f.percept.proposals)
            .filter(|(s, _)| **s >= a)
            .filter_map(|(&score, p)| {
                let z = p.log_depth?.exp();
                let b = p.bbox;
                let q = view.lift((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0, z);
                let at = [q[0], q[2]];
                let near_rejected = self
                    .rejected
                    .iter()
                    .any(|g| (g[0] - at[0]).hypot(g[1] - at[1]) <= REJECT_RADIUS_M);
                (!near_rejected).then_some(Goal {
                    at,
                    score,
                    steps: 0,
                })
            })
            .max_by(|x, y| x.score.total_cmp(&y.score))
    }

    /// One step of the policy beside the walk, when `p=` reads it: its Done probability
    /// on this frame (its previous-action input the explorer's last action).
    fn shadow_step(&mut self, features: &StepFeatures, moved: bool) -> Result<Option<f32>> {
        let Some((state, prev)) = &self.shadow else {
            return Ok(None);
        };
        let (logits, next, prev) =
            self.models
                .ddn
                .policy_step(features, &self.instruction, *prev, moved, state)?;
        self.shadow = Some((next, prev));
        Ok(Some(done_probability(&logits)))
    }

    /// Whether the selector's pick in `frame` is confident enough (always, without `vg=`).
    fn selector_admits(&self, frame: &Frame) -> Result<bool> {
        let (Some(least), Some(g)) = (self.models.config.vg, &self.models.grounder) else {
            return Ok(true);
        };
        Ok(g.confident(frame, &self.demand, least)?.is_some())
    }

    fn give_up_goal(&mut self) {
        if let Some(g) = self.goal.take() {
            self.rejected.push(g.at);
        }
    }

    /// The move toward the current goal (counted against its patience), or None when it
    /// is given up.
    fn toward_goal(&mut self, pose: &Pose) -> Option<Action> {
        let g = self.goal?;
        let dist = (g.at[0] - pose.x()).hypot(g.at[1] - pose.z());
        let action = if g.steps >= GOAL_PATIENCE {
            None
        } else if dist <= REACH_M {
            // Close enough: face it; facing it without a Done, give it up.
            Some(steer(pose, g.at)).filter(|a| *a != Action::MoveAhead)
        } else {
            self.map
                .waypoint(pose, true, |_, _, p| {
                    (p[0] - g.at[0]).hypot(p[1] - g.at[1]) <= REACH_M
                })
                .map(|wp| steer(pose, wp))
        };
        if action.is_none() {
            self.give_up_goal();
        } else if let Some(g) = self.goal.as_mut() {
            g.steps += 1;
        }
        action
    }
}

impl Agent for ExploreAgent {
    type Error = PolicyError;

    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, task: &Task<'_>) -> Result<()> {
        let ddn = &self.models.ddn;
        self.demand = ddn.demand_feature(task.demand)?;
        self.shadow = match self.models.config.done.min_done_prob {
            Some(_) => {
                self.instruction = ddn.instruction(task.demand, &self.demand);
                Some((ddn.policy().start_state(1)?, START_ACTION))
            }
            None => None,
        };
        self.map.reset([0.0; 2]);
        self.spin = 0;
        self.last = None;
        self.goal = None;
        self.rejected.clear();
        self.features = None;
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Action> {
        let frame = obs.frame.as_ref().ok_or_else(|| {
            PolicyError::Model(
                "the explorer needs a frame every step; the simulator rendered none".into(),
            )
        })?;
        let pose = obs.pose;
        if self.last.is_none() {
            self.map.reset([pose.x(), pose.z()]);
        }
        let (w, h) = (frame.width as f32, frame.height as f32);
        let (features, depth) = self
            .models
            .encoder()
            .encode_seen(&rgb_image(frame)?, &self.demand)?;
        let p_done = self.shadow_step(&features, obs.last_action_success)?;
        let gate = self.models.config.done;
        if p_done.is_none_or(|p| gate.wants_done(Action::Done, p))
            && gate.admits(&features)
            && self.selector_admits(frame)?
        {
            self.features = Some(features);
            self.last = Some((pose, Action::Done));
            return Ok(Action::Done);
        }
        let view = View::new(&self.models.camera, &pose, w, h);
        match (self.models.config.map, &depth) {
            (MapDepth::Sensor, _) => {
                let floor = self.models.config.floor_m;
                self.map.add_depth_image(&view, frame, floor);
            }
            (MapDepth::Predicted, Some(grid)) => self.integrate(&view, grid, w, h),
            (MapDepth::Predicted, None) => {}
        }
        if !obs.last_action_success
            && let Some((p, Action::MoveAhead)) = self.last
            && p == pose
        {
            self.map.mark_blocked(&pose);
        }
        if let Some(c) = self.candidate(&view, &features) {
            match &mut self.goal {
                // The same place seen again: follow the newer estimate.
                Some(g) if (g.at[0] - c.at[0]).hypot(g.at[1] - c.at[1]) <= REACH_M => {
                    g.at = c.at;
                    g.score = g.score.max(c.score);
                }
                Some(g) if c.score <= g.score => {}
                _ => self.goal = Some(c),
            }
        }
        self.features = Some(features);
        let action = if let Some(a) = look_around(&pose, &mut self.spin) {
            a
        } else if let Some(a) = self.toward_goal(&pose) {
            a
        } else {
            self.map.toward_frontier(&pose, &mut self.rng)
        };
        self.last = Some((pose, action));
        if let Some((_, prev)) = &mut self.shadow {
            *prev = action.index();
        }
        Ok(action)
    }

    fn select_box(&mut self, _obs: &Observation, frame: &Frame) -> Result<Option<BBox>> {
        self.models
            .ddn
            .argmax_box(self.features.as_ref(), frame, &self.demand)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn err_of(s: &str) -> String {
        s.parse::<ExploreConfig>().unwrap_err()
    }

    #[test]
    fn an_explorer_config_round_trips_and_bad_ones_say_why() {
        let c: ExploreConfig = "score=0.7,depth=1.5,approach=0.6".parse().unwrap();
        assert_eq!(c.done.min_score, Some(0.7));
        assert_eq!(c.done.max_depth, Some(1.5));
        assert_eq!(c.approach, Some(0.6));
        assert_eq!(c.floor_m, PREDICTED_FLOOR_M);
        assert_eq!(c.to_string().parse::<ExploreConfig>().unwrap(), c);
        let f: ExploreConfig = "depth=1,floor=0.1,map=sensor".parse().unwrap();
        assert_eq!(f.map, MapDepth::Sensor);
        assert_eq!(f.to_string(), "depth=1,floor=0.1,map=sensor");
        assert!(err_of("score=0.7,map=lidar").contains("predicted or sensor"));
        let err = err_of;
        assert!(err("approach=0.6").contains("nothing of when to call Done"));
        assert!(err("score=0.7,approach=2").contains("in -1..=1"));
        let v: ExploreConfig = "score=0.7,vg=0.5".parse().unwrap();
        assert_eq!(
            (v.vg, v.to_string().as_str()),
            (Some(0.5), "score=0.7,vg=0.5")
        );
        assert!(err("score=0.7,vg=1.5").contains("a probability"));
        let p: ExploreConfig = "p=0.3,approach=0.6".parse().unwrap();
        assert_eq!(p.done.min_done_prob, Some(0.3));
        assert_eq!(p.to_string(), "p=0.3,approach=0.6");
        assert!(err("score=0.7,floor=-1").contains("floor band"));
        assert!(err("score=x").contains("not a number"));
    }
}
