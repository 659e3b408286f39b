//! The visual-grounding selector in the agent: the frames it learns from and is scored on,
//! and the wrapper that lets any agent name its box with it.
//!
//! **Frames.** A selector is used where an agent calls Done, so it learns from frames where
//! Done succeeds: the expert's final frame of each training episode ([`done_points`]),
//! frames from poses jittered around it by one or two random moves (an agent stops near a
//! target, not where the expert would), and the learned policy's own successful Done poses
//! ([`policy_done_points`], DAgger-style: the distribution the selector meets). A point is
//! kept only where the judge would count the Done as a navigation success (a satisfying
//! object in the frame within 1.5 m); its label is every proposal with IoU > 0.5 with such
//! an object's box ([`grounding_examples`]), the rule SSR applies.
//!
//! **Frames for a learned stop (beyond the paper).** A selector that abstains
//! ([`VgConfig::abstain`](ddn_grounding::VgConfig::abstain)) learns when Done succeeds,
//! so it also needs the frames where it does not: the frames of the policy's own walks with
//! its stop taken away ([`policy_walk_points`]), the walk a learned stop is put on, and the
//! Done poses above whether they succeed or not ([`ExampleSpec::keep_failures`]).
//!
//! **Using it.** [`Grounder`] is a selector with the step encoder whose features it reads
//! (front end and attribute module, which must be the ones it was trained on); [`Grounded`]
//! wraps any agent so that at Done the grounder names the box in the Done frame, which is
//! how every row of a table is evaluated with one selector, as in the paper. With a stop
//! threshold ([`Grounded::with_stop`]) the wrapper also calls Done itself where an
//! abstaining grounder is that sure a right proposal is in view.

use std::sync::Arc;

use ddn_dataset::hash::keyed_seed;
use ddn_grounding::vg::{ExampleShape, GroundingExample};
use ddn_grounding::{Candidates, Perception, Selection, Selector};
use ddn_metrics::{BBox, Judge};
use ddn_sim_bridge::{
    Action, CameraConfig, Episode, EpisodeStart, Frame, HouseRef, MAX_STEPS, Observation, Pose,
    SimConfig, Simulator,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::agent::{Agent, Task};
use crate::episodes::HouseSet;
use crate::error::{PolicyError, Result};
use crate::frames::rgb_image;
use crate::learned::agent::{DdnAgent, DdnModels, DemandFeatures};
use crate::learned::features::{SlotKind, StepEncoder, StepFeatures};
use crate::learned::prepare::run_episode;

/// The selector's candidates in one step's features (`k` slots a step) of a
/// `width` × `height` frame.
pub fn candidates<'a>(
    f: &'a StepFeatures,
    demand: &'a [f32],
    k: usize,
    width: u32,
    height: u32,
) -> Candidates<'a> {
    let n = f.scores.len();
    let slot = f.slots.len() / k.max(1);
    Candidates {
        demand,
        percept: &f.percept,
        attributes: &f.slots[..(n * slot).min(f.slots.len())],
        scores: &f.scores,
        width,
        height,
    }
}

/// Where a selector's proposals come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proposals {
    /// The front end's learned boxes (the method).
    Learned,
    /// The true boxes of the objects in view, from the simulator's instance ids, embedded
    /// by the front end's head (privileged, * in tables: the bound with perfect boxes).
    Segmentation,
}

/// The boxes of the segmentation proposals of `frame`: every object with a pixel in it,
/// largest first.
pub fn segmentation_boxes(frame: &Frame) -> Vec<BBox> {
    let mut d = frame.detections();
    d.sort_by(|a, b| b.pixels.cmp(&a.pixels).then(a.object.cmp(&b.object)));
    d.into_iter().map(|d| d.bbox).collect()
}

/// The features of `frame` under `demand` with `proposals`.
pub fn frame_features(
    encoder: &StepEncoder,
    proposals: Proposals,
    frame: &Frame,
    demand: &[f32],
) -> Result<StepFeatures> {
    let image = vec![rgb_image(frame)?];
    let mut f = match proposals {
        Proposals::Learned => encoder.encode(&image, demand)?,
        Proposals::Segmentation => {
            encoder.encode_boxes(&image, &[segmentation_boxes(frame)], demand)?
        }
    };
    Ok(f.remove(0))
}

/// A selector with the step encoder whose features it reads.
pub struct Grounder {
    encoder: StepEncoder,
    proposals: Proposals,
    selector: Arc<dyn Selector>,
    demands: Arc<dyn DemandFeatures>,
}

impl std::fmt::Debug for Grounder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Grounder")
            .field("selector", &self.selector.name())
            .finish_non_exhaustive()
    }
}

impl Grounder {
    /// A grounder; the encoder must make attribute features (the selector reads them).
    pub fn new(
        encoder: StepEncoder,
        proposals: Proposals,
        selector: Arc<dyn Selector>,
        demands: Arc<dyn DemandFeatures>,
    ) -> Result<Grounder> {
        if encoder.kind() != SlotKind::Attribute {
            return Err(PolicyError::Model(
                "a selector reads attribute features: its step encoder needs an attribute module"
                    .into(),
            ));
        }
        Ok(Grounder {
            encoder,
            proposals,
            selector,
            demands,
        })
    }

    /// The selector's name.
    pub fn name(&self) -> &str {
        self.selector.name()
    }

    /// Whether its selector abstains ([`Selector::abstains`]): whether its confidence can
    /// decide when to call Done.
    pub fn abstains(&self) -> bool {
        self.selector.abstains()
    }

    /// Where its proposals come from.
    pub fn proposals(&self) -> Proposals {
        self.proposals
    }

    /// Its encoder.
    pub fn encoder(&self) -> &StepEncoder {
        &self.encoder
    }

    /// The demand feature of `demand`.
    pub fn demand(&self, demand: &str) -> Result<Vec<f32>> {
        self.demands.feature(demand)
    }

    /// The choice in `frame` for a demand of feature `demand` where its confidence is at
    /// least `least` (None where it is less, or where the frame has no proposal).
    pub fn confident(
        &self,
        frame: &Frame,
        demand: &[f32],
        least: f32,
    ) -> Result<Option<Selection>> {
        let (s, _) = self.select(frame, demand)?;
        Ok(s.filter(|s| s.confidence >= least))
    }

    /// The choice in `frame` for a demand of feature `demand`, and the frame's features.
    pub fn select(
        &self,
        frame: &Frame,
        demand: &[f32],
    ) -> Result<(Option<Selection>, StepFeatures)> {
        let f = frame_features(&self.encoder, self.proposals, frame, demand)?;
        let c = candidates(&f, demand, self.encoder.k(), frame.width, frame.height);
        let s = self.selector.select(&c)?;
        Ok((s, f))
    }
}

/// Any agent, naming its box at Done with a [`Grounder`] instead of its own rule, and with
/// a stop threshold ([`Grounded::with_stop`]) calling Done where the grounder is sure.
#[derive(Debug)]
pub struct Grounded<A> {
    inner: A,
    grounder: Arc<Grounder>,
    demand: Vec<f32>,
    stop: Option<LearnedStop>,
    name: Option<String>,
    /// The box the grounder chose where the stop called Done.
    chosen: Option<BBox>,
}

impl<A> Grounded<A> {
    /// `inner`, grounded by `grounder`.
    pub fn new(inner: A, grounder: Arc<Grounder>) -> Grounded<A> {
        Grounded {
            inner,
            grounder,
            demand: Vec::new(),
            stop: None,
            name: None,
            chosen: None,
        }
    }
}

/// A learned stop: a grounder whose selector abstains and the confidence at which it calls
/// Done ([`Grounded::with_stop`]).
#[derive(Clone, Debug)]
pub struct LearnedStop {
    grounder: Arc<Grounder>,
    threshold: f32,
}

impl LearnedStop {
    /// Errors unless the grounder's selector abstains (the confidence of one that does not
    /// is a share among the proposals, not a probability that one is right) and `threshold`
    /// is in 0..=1.
    pub fn new(grounder: Arc<Grounder>, threshold: f32) -> Result<LearnedStop> {
        if !grounder.abstains() {
            return Err(PolicyError::Model(format!(
                "a learned stop needs a selector that abstains (`ddn train grounding --abstain`); {:?} does not",
                grounder.name()
            )));
        }
        if !(0.0..=1.0).contains(&threshold) {
            return Err(PolicyError::Model(format!(
                "a learned stop's threshold is a probability in 0..=1, not {threshold}"
            )));
        }
        Ok(LearnedStop {
            grounder,
            threshold,
        })
    }

    /// The grounder.
    pub fn grounder(&self) -> &Arc<Grounder> {
        &self.grounder
    }

    /// The confidence at which it calls Done.
    pub fn threshold(&self) -> f32 {
        self.threshold
    }

    /// Its grounder's choice in `frame` for a demand of feature `demand` where the
    /// grounder is at least its threshold sure that a right proposal is in view (None
    /// where it is less sure, or where the frame has no proposal).
    pub fn sure(&self, frame: &Frame, demand: &[f32]) -> Result<Option<Selection>> {
        self.grounder.confident(frame, demand, self.threshold)
    }
}

impl<A: Agent<Error = PolicyError>> Grounded<A> {
    /// `inner`, grounded by `stop`'s grounder, with its learned stop: before each step the
    /// grounder reads the frame, and where its confidence that a right proposal is in view
    /// is at least the threshold the agent calls Done and names that proposal; otherwise
    /// `inner` acts (its own Done stands too: give a learned policy [`DoneGate::NEVER`] to
    /// leave the stop to the grounder alone).
    ///
    /// [`DoneGate::NEVER`]: crate::learned::DoneGate::NEVER
    pub fn with_stop(inner: A, stop: &LearnedStop) -> Grounded<A> {
        let name = format!("{} + learned stop ({})", inner.name(), stop.threshold);
        Grounded {
            stop: Some(stop.clone()),
            name: Some(name),
            ..Grounded::new(inner, stop.grounder.clone())
        }
    }
}

impl<A: Agent<Error = PolicyError>> Agent for Grounded<A> {
    type Error = PolicyError;

    fn name(&self) -> &str {
        self.name.as_deref().unwrap_or_else(|| self.inner.name())
    }

    fn reset(&mut self, task: &Task<'_>) -> Result<()> {
        self.demand = self.grounder.demand(task.demand)?;
        self.chosen = None;
        self.inner.reset(task)
    }

    fn act(&mut self, obs: &Observation) -> Result<Action> {
        self.chosen = None;
        if let (Some(stop), Some(frame)) = (&self.stop, obs.frame.as_deref())
            && let Some(s) = stop.sure(frame, &self.demand)?
        {
            self.chosen = Some(s.bbox);
            return Ok(Action::Done);
        }
        self.inner.act(obs)
    }

    fn select_box(&mut self, _obs: &Observation, frame: &Frame) -> Result<Option<BBox>> {
        if let Some(b) = self.chosen {
            return Ok(Some(b));
        }
        Ok(self.grounder.select(frame, &self.demand)?.0.map(|s| s.bbox))
    }

    fn uses_frames(&self) -> bool {
        self.inner.uses_frames()
    }

    fn privileged(&self) -> bool {
        self.inner.privileged()
    }
}

/// Where a selector frame is taken.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FramePoint {
    /// `<episode id>/final`, `<episode id>/jitter-<j>` or `<episode id>/policy`.
    pub id: String,
    /// The house.
    pub house: HouseRef,
    /// The pose.
    pub pose: Pose,
    /// The demand.
    pub demand: String,
    /// The object types that satisfy it.
    pub satisfying: Vec<String>,
}

fn point(e: &Episode, tag: &str, pose: Pose) -> FramePoint {
    FramePoint {
        id: format!("{}/{tag}", e.id),
        house: e.house.clone(),
        pose,
        demand: e.demand.clone(),
        satisfying: e
            .satisfying_types
            .iter()
            .map(|t| t.as_str().to_owned())
            .collect(),
    }
}

/// The moves a jitter draws from (no Done).
const MOVES: [Action; 5] = [
    Action::MoveAhead,
    Action::RotateLeft,
    Action::RotateRight,
    Action::LookUp,
    Action::LookDown,
];

/// For each episode, the pose where its expert calls Done, and `jitter` poses one or two
/// random moves from it (each drawn from its own stream, `keyed_seed(seed, point id)`). In
/// parallel, in order.
pub fn done_points(
    episodes: &[Episode],
    houses: &HouseSet,
    jitter: usize,
    seed: u64,
) -> Result<Vec<FramePoint>> {
    let cfg = SimConfig {
        camera: CameraConfig::with_size(16, 16),
        render: false,
    };
    let per = episodes
        .par_iter()
        .map(|e| -> Result<Vec<FramePoint>> {
            let (mut sim, mut pose) = houses.simulator_at_start(e, cfg)?;
            for a in e.expert_actions.iter().filter(|a| **a != Action::Done) {
                pose = sim.step(*a)?.observation.pose;
            }
            let mut out = vec![point(e, "final", pose)];
            for j in 0..jitter {
                let tag = format!("jitter-{j}");
                let mut rng =
                    ChaCha8Rng::seed_from_u64(keyed_seed(seed, &format!("{}/{tag}", e.id)));
                let mut p = sim
                    .reset(&EpisodeStart {
                        pose,
                        max_steps: MAX_STEPS,
                    })?
                    .pose;
                for _ in 0..rng.random_range(1..=2) {
                    p = sim
                        .step(MOVES[rng.random_range(0..MOVES.len())])?
                        .observation
                        .pose;
                }
                out.push(point(e, &tag, p));
            }
            Ok(out)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(per.into_iter().flatten().collect())
}

/// The poses where the policy of `models`, acting greedily, calls Done on `episodes` (one a
/// Done; episodes that run out of steps give none). In parallel, in order.
pub fn policy_done_points(
    episodes: &[Episode],
    houses: &HouseSet,
    camera: CameraConfig,
    models: &Arc<DdnModels>,
) -> Result<Vec<FramePoint>> {
    let per = greedy_rollouts(episodes, houses, camera, models, |e, r| {
        r.record
            .called_done
            .then(|| point(e, "policy", *r.poses.last().unwrap_or(&e.start)))
    })?;
    Ok(per.into_iter().flatten().collect())
}

/// `keep` of each episode's rollout by the greedy agent of `models`. In parallel, in order.
fn greedy_rollouts<T: Send>(
    episodes: &[Episode],
    houses: &HouseSet,
    camera: CameraConfig,
    models: &Arc<DdnModels>,
    keep: impl Fn(&Episode, crate::Rollout) -> T + Sync,
) -> Result<Vec<T>> {
    let cfg = SimConfig {
        camera,
        render: false,
    };
    episodes
        .par_iter()
        .map(|e| -> Result<T> {
            let mut sim = houses.simulator(&e.house, cfg)?;
            let mut agent = DdnAgent::new("policy", models.clone());
            Ok(keep(e, run_episode(&mut sim, e, &mut agent)?))
        })
        .collect()
}

/// Every `every`-th pose of the walks of the policy of `models` on `episodes`, its stop
/// taken away ([`DoneGate::NEVER`](crate::learned::DoneGate::NEVER)): each walk runs its
/// 100 steps, and the poses after steps `every`, 2 × `every`, … are kept (tagged
/// `walk-<step>`). Acting greedily, as the evaluated agent does. In parallel, in order.
pub fn policy_walk_points(
    episodes: &[Episode],
    houses: &HouseSet,
    camera: CameraConfig,
    models: &DdnModels,
    every: usize,
) -> Result<Vec<FramePoint>> {
    if every == 0 {
        return Err(PolicyError::Model(
            "a walk's poses are kept every 1 or more steps, not every 0".into(),
        ));
    }
    let models = Arc::new(
        models
            .clone()
            .with_done_gate(Some(crate::learned::DoneGate::NEVER))?,
    );
    let per = greedy_rollouts(episodes, houses, camera, &models, |e, r| {
        // poses[0] is the start; poses[t] the pose after step t.
        r.poses
            .iter()
            .enumerate()
            .skip(every)
            .step_by(every)
            .map(|(t, p)| point(e, &format!("walk-{t}"), *p))
            .collect::<Vec<_>>()
    })?;
    Ok(per.into_iter().flatten().collect())
}

/// A selector example with what made it.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundingFrame {
    /// Where it was taken.
    pub point: FramePoint,
    /// The selector's inputs and labels.
    pub example: GroundingExample,
    /// The proposals' boxes, in pixels.
    pub proposals: Vec<BBox>,
    /// The boxes of the objects that make Done succeed there.
    pub targets: Vec<BBox>,
}

/// The shape of the examples `encoder` makes under `demand_dim`-d demand features, with
/// each proposal's log-depth in its token or without (`depth`).
pub fn example_shape(encoder: &StepEncoder, demand_dim: usize, depth: bool) -> ExampleShape {
    ExampleShape {
        k: encoder.k(),
        token_dim: encoder.front_end().dim()
            + encoder.slot_dim()
            + ddn_grounding::selector::box_inputs(depth),
        demand_dim,
        global_dim: encoder.global_dim(),
    }
}

/// How frames become selector examples: whose proposals, the rule that labels them, and
/// whether the tokens hold each proposal's log-depth
/// ([`Candidates::token_inputs`](ddn_grounding::Candidates::token_inputs)).
#[derive(Clone, Copy, Debug)]
pub struct ExampleSpec<'a> {
    /// The proposals the selector chooses from.
    pub proposals: Proposals,
    /// What counts as a right proposal.
    pub judge: &'a Judge,
    /// Each token also reads its proposal's predicted log-depth.
    pub box_depth: bool,
    /// Keep the points where Done would fail too, with no right proposal (the frames an
    /// abstaining selector learns "none" from); otherwise they are left out.
    pub keep_failures: bool,
}

/// The frame at each point through `encoder` with `spec.proposals`, labelled by
/// `spec.judge`: the proposals with IoU above its threshold with the box of an object that
/// makes Done succeed. Points where Done would not succeed are left out unless
/// `spec.keep_failures`. In parallel, in order.
pub fn grounding_examples(
    points: &[FramePoint],
    houses: &HouseSet,
    camera: CameraConfig,
    encoder: &StepEncoder,
    demands: &dyn DemandFeatures,
    spec: ExampleSpec<'_>,
) -> Result<Vec<GroundingFrame>> {
    let ExampleSpec {
        proposals,
        judge,
        box_depth: depth,
        keep_failures,
    } = spec;
    if encoder.kind() != SlotKind::Attribute {
        return Err(PolicyError::Model(
            "selector examples need attribute features: the encoder has no attribute module".into(),
        ));
    }
    let cfg = SimConfig {
        camera,
        render: false,
    };
    let k = encoder.k();
    let out = points
        .par_iter()
        .map(|p| -> Result<Option<GroundingFrame>> {
            let mut sim = houses.simulator(&p.house, cfg)?;
            sim.reset(&EpisodeStart {
                pose: p.pose,
                max_steps: MAX_STEPS,
            })?;
            let targets: Vec<BBox> = sim
                .object_views()?
                .iter()
                .map(|v| v.fact())
                .filter(|o| judge.is_target(o, &p.satisfying))
                .filter_map(|o| o.bbox)
                .collect();
            if targets.is_empty() && !keep_failures {
                return Ok(None);
            }
            let frame = sim.current_frame()?;
            let demand = demands.feature(&p.demand)?;
            let f = frame_features(encoder, proposals, &frame, &demand)?;
            let c = candidates(&f, &demand, k, frame.width, frame.height);
            let (mut tokens, _) = c.token_inputs(k, depth)?;
            if f.percept.proposals.is_empty() {
                // No proposal gives no embedding width; the set's rows are all empty.
                tokens = vec![0.0; k * example_shape(encoder, demand.len(), depth).token_dim];
            }
            let proposals: Vec<BBox> = f.percept.proposals.iter().take(k).map(|q| q.bbox).collect();
            let mut positives = vec![0f32; k];
            for (i, b) in proposals.iter().enumerate() {
                if targets.iter().any(|t| b.iou(t) > judge.iou_threshold) {
                    positives[i] = 1.0;
                }
            }
            Ok(Some(GroundingFrame {
                point: p.clone(),
                example: GroundingExample {
                    id: p.id.clone(),
                    demand,
                    tokens,
                    n: proposals.len(),
                    global: f.global.clone(),
                    positives,
                },
                proposals,
                targets,
            }))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(out.into_iter().flatten().collect())
}
