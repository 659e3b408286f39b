//! The DDN agent: the trained policy acting on what the camera sees, with no privileged
//! facts. Each step the frame goes through the front end and the attribute module
//! ([`StepEncoder`]), the policy picks an action, and at Done the agent names the proposal
//! with the highest attribute score for the demand ([`AttributeArgmax`]); wrapped in
//! [`Grounded`](crate::learned::grounding::Grounded) it names the one a trained selector
//! picks.
//!
//! **Beyond the paper: the Done gate** ([`DoneGate`]). The agent's commonest failure is a
//! Done where nothing satisfying is near: the policy judges the stop from the same step
//! features as every move, and imitation labels a Done once a trajectory. A gate lets the
//! policy's Done stand only where the frame holds a proposal whose attribute score under
//! the demand, and (with a depth head) whose predicted depth, pass fixed thresholds;
//! otherwise the agent takes the policy's most likely move. The opposite failure, a policy
//! that never makes Done its most likely action (imitation from few trajectories), has
//! the gate's Done probability (`p=`): the agent wants Done once the policy gives Done at
//! least that probability, the way a stop threshold is set in instruction following.
//! The gate reads the agent's own perception of the frame and the policy's output (no
//! privileged fact), and its thresholds are chosen on validation houses
//! (`ddn validate --done-gate`).

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use ddn_attribute::nn::LstmState;
use ddn_grounding::{AttributeArgmax, Selector};
use ddn_metrics::BBox;
use ddn_sim_bridge::{Action, Frame, Observation};

use crate::agent::{Agent, Task};
use crate::error::{PolicyError, Result};
use crate::learned::features::{StepEncoder, StepFeatures};
use crate::learned::grounding::{LearnedStop, Proposals, candidates, frame_features};
use crate::learned::model::{BOX_FEATURES, DdnPolicy, START_ACTION, StepBatch, greedy, slot_mask};
use crate::learned::words::Vocabulary;

/// Demand texts to demand features (the frozen text encoder's, computed once per demand).
pub trait DemandFeatures: Send + Sync {
    /// The feature of `demand`.
    fn feature(&self, demand: &str) -> Result<Vec<f32>>;
}

/// Demand features encoded ahead of time (every demand of an episode list at once, which
/// keeps the text encoder out of the evaluation threads).
#[derive(Clone, Debug, Default)]
pub struct DemandTable(pub HashMap<String, Vec<f32>>);

impl DemandFeatures for DemandTable {
    fn feature(&self, demand: &str) -> Result<Vec<f32>> {
        self.0.get(demand).cloned().ok_or_else(|| {
            PolicyError::Model(format!(
                "no demand feature for {demand:?}; encode the episode list's demands first"
            ))
        })
    }
}

/// What every DDN agent of a run shares: the encoder, the policy and what feeds it,
/// checked against each other once, at [`DdnModels::new`]. A clone shares the weights.
#[derive(Clone)]
pub struct DdnModels {
    encoder: StepEncoder,
    proposals: Proposals,
    policy: DdnPolicy,
    demands: Arc<dyn DemandFeatures>,
    words: Option<Arc<Vocabulary>>,
    device: Device,
    gate: Option<DoneGate>,
    check: Option<LearnedStop>,
}

impl DdnModels {
    /// The models of a run's agents. `encoder` turns frames into step features and
    /// `proposals` says where their boxes come from: the front end's (the method), or the
    /// true boxes of the frame's instance ids (privileged: an agent on these is starred).
    /// `demands` gives each demand's text feature. `words` is the vocabulary of a policy
    /// without the text encoder ([`PolicyConfig::words`](crate::learned::PolicyConfig::words)),
    /// whose demand input is the bag of the instruction's words; None for every other
    /// policy, whose input is the demand feature.
    ///
    /// Errors when the encoder's proposals, slot features or global feature are not the
    /// widths the policy reads, or when the vocabulary is not the policy's own (another
    /// vocabulary, one given to a policy that reads the text feature, or none given to one
    /// that reads words).
    pub fn new(
        encoder: StepEncoder,
        proposals: Proposals,
        policy: DdnPolicy,
        demands: Arc<dyn DemandFeatures>,
        words: Option<Arc<Vocabulary>>,
        device: Device,
    ) -> Result<DdnModels> {
        let c = policy.config();
        let made = (encoder.k(), encoder.slot_dim(), encoder.global_dim());
        if made != (c.k, c.slot_dim, c.global_dim) {
            return Err(PolicyError::Model(format!(
                "the step encoder makes {} proposals of {}-d slot features and a {}-d global \
                 feature, and the policy reads {} of {}-d and a {}-d global feature",
                made.0, made.1, made.2, c.k, c.slot_dim, c.global_dim
            )));
        }
        match (&words, c.words.as_ref()) {
            (None, None) => {}
            (Some(v), Some(w)) if v.config(w.hidden) == *w => {}
            (Some(v), Some(w)) => {
                return Err(PolicyError::Model(format!(
                    "a policy of a {}-word vocabulary ({}) was given one of {} words ({})",
                    w.vocabulary,
                    w.fingerprint,
                    v.len(),
                    v.fingerprint()
                )));
            }
            (None, Some(w)) => {
                return Err(PolicyError::Model(format!(
                    "the policy reads bags of words (a {}-word vocabulary), and none was given",
                    w.vocabulary
                )));
            }
            (Some(v), None) => {
                return Err(PolicyError::Model(format!(
                    "a {}-word vocabulary was given to a policy that reads the text feature",
                    v.len()
                )));
            }
        }
        Ok(DdnModels {
            encoder,
            proposals,
            policy,
            demands,
            words,
            device,
            gate: None,
            check: None,
        })
    }

    /// The same models whose agents' Done must pass `gate` (None: the policy's Done
    /// stands). Errors when the gate tests depth and the front end predicts none.
    pub fn with_done_gate(mut self, gate: Option<DoneGate>) -> Result<DdnModels> {
        if let Some(g) = &gate
            && g.max_depth.is_some()
            && !self.encoder.front_end().config().depth
        {
            return Err(PolicyError::Model(format!(
                "the Done gate {g} tests the proposals' predicted depth, and this front end has no depth head; give the gate no depth= part"
            )));
        }
        self.gate = gate;
        Ok(self)
    }

    /// The gate on the agents' Done.
    pub fn done_gate(&self) -> Option<DoneGate> {
        self.gate
    }

    /// The same models whose agents' Done, where the policy wants it and the gate lets it
    /// stand, must also pass `check`: its abstaining selector at least its threshold sure
    /// that a right proposal is in view (None: no check). Beyond the paper: the policy's
    /// memory of the walk decides *that* it is time, the selector, trained on the walk's
    /// frames, vetoes the Dones it does not believe; the opposite of a learned stop, which
    /// calls Done on its own ([`Grounded::with_stop`](crate::learned::Grounded::with_stop)).
    pub fn with_stop_check(mut self, check: Option<LearnedStop>) -> DdnModels {
        self.check = check;
        self
    }

    /// The check on the agents' Done.
    pub fn stop_check(&self) -> Option<&LearnedStop> {
        self.check.as_ref()
    }

    /// Frames to step features.
    pub fn encoder(&self) -> &StepEncoder {
        &self.encoder
    }

    /// Where the proposals come from.
    pub fn proposals(&self) -> Proposals {
        self.proposals
    }

    /// The policy.
    pub fn policy(&self) -> &DdnPolicy {
        &self.policy
    }

    /// The text feature of `demand`.
    pub fn demand_feature(&self, demand: &str) -> Result<Vec<f32>> {
        self.demands.feature(demand)
    }

    /// The vocabulary of a policy that reads words.
    pub fn words(&self) -> Option<&Vocabulary> {
        self.words.as_deref()
    }

    /// Where tensors live.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// One step of the policy on `features`, the policy's demand input `instruction`,
    /// after action index `prev` ([`START_ACTION`] at an episode's first step), which
    /// `moved` says did what it says: the logits, the next state, and the
    /// previous-action input it read (a blocked move is its own value).
    pub fn policy_step(
        &self,
        features: &StepFeatures,
        instruction: &[f32],
        prev: usize,
        moved: bool,
        state: &LstmState,
    ) -> Result<(Vec<f32>, LstmState, usize)> {
        let prev = match Action::from_index(prev) {
            Some(a) => self.policy.config().previous_action(a, moved),
            None => prev,
        };
        let batch = step_batch(features, instruction, prev, self.encoder.k(), &self.device)?;
        let (logits, next) = self.policy.step(&batch, state)?;
        Ok((logits.flatten_all()?.to_vec1()?, next, prev))
    }

    /// The box the attribute argmax names in `frame` for a demand of text feature
    /// `demand`: among the proposals of `features` when given (the frame's, computed as
    /// the agent acted), else of the frame encoded now.
    pub fn argmax_box(
        &self,
        features: Option<&StepFeatures>,
        frame: &Frame,
        demand: &[f32],
    ) -> Result<Option<BBox>> {
        let encoded;
        let features = match features {
            Some(f) => f,
            None => {
                encoded = frame_features(&self.encoder, self.proposals, frame, demand)?;
                &encoded
            }
        };
        let c = candidates(
            features,
            demand,
            self.encoder.k(),
            frame.width,
            frame.height,
        );
        Ok(AttributeArgmax.select(&c)?.map(|s| s.bbox))
    }

    /// The policy's demand input for `demand`, whose text feature (what the attribute
    /// module reads) is `feature`: that feature, or the bag of the instruction's words for a
    /// policy that reads words (whose vocabulary [`DdnModels::new`] checked).
    pub fn instruction(&self, demand: &str, feature: &[f32]) -> Vec<f32> {
        match &self.words {
            Some(v) => v.bag(demand),
            None => feature.to_vec(),
        }
    }
}

impl std::fmt::Debug for DdnModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DdnModels")
            .field("policy", self.policy.config())
            .field("words", &self.words.as_ref().map(|v| v.len()))
            .finish_non_exhaustive()
    }
}

/// One step's policy input from its features and the policy's demand input.
pub fn step_batch(
    features: &StepFeatures,
    demand: &[f32],
    prev: usize,
    k: usize,
    device: &Device,
) -> Result<StepBatch> {
    let f = features.slots.len() / k.max(1);
    let mask = slot_mask(&features.boxes);
    Ok(StepBatch {
        slots: Tensor::from_slice(&features.slots, (1, k, f), device)?,
        boxes: Tensor::from_slice(&features.boxes, (1, k, BOX_FEATURES), device)?,
        mask: Tensor::from_vec(mask, (1, k), device)?,
        global: Tensor::from_slice(&features.global, (1, features.global.len()), device)?,
        demand: Tensor::from_slice(demand, (1, demand.len()), device)?,
        prev_action: Tensor::from_vec(vec![prev as u32], 1, device)?,
    })
}

/// How the agent turns the policy's logits into an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Acting {
    /// The most likely action.
    Greedy,
    /// An action drawn from the policy's distribution, from a stream seeded per episode
    /// (a greedy policy that meets a wall it did not expect sees the same frame again and
    /// repeats itself; a draw breaks the loop).
    Sample,
    /// Done only when it is the most likely action; otherwise a draw among the five moves
    /// (sampling keeps the agent from repeating itself, and the small Done probability of
    /// every step no longer adds up to an early stop).
    SampleMoves,
}

/// The learned DDN agent (see the [module docs](self)).
#[derive(Debug)]
pub struct DdnAgent {
    name: String,
    models: Arc<DdnModels>,
    acting: Acting,
    rng: rand_chacha::ChaCha8Rng,
    /// The demand's text feature (what the attribute module reads).
    demand: Vec<f32>,
    /// What the policy reads of the demand ([`DdnModels::instruction`]).
    instruction: Vec<f32>,
    state: Option<LstmState>,
    prev: usize,
    last: Option<StepFeatures>,
    /// The previous-action input the policy read at the last step.
    last_prev: usize,
}

impl DdnAgent {
    /// A greedy agent named `name` (for tables) on shared models.
    pub fn new(name: impl Into<String>, models: Arc<DdnModels>) -> DdnAgent {
        DdnAgent::with_acting(name, models, Acting::Greedy, 0)
    }

    /// An agent that acts as `acting` says, drawing (when it samples) from a stream seeded
    /// by `seed` (the runner's per-episode stream).
    pub fn with_acting(
        name: impl Into<String>,
        models: Arc<DdnModels>,
        acting: Acting,
        seed: u64,
    ) -> DdnAgent {
        DdnAgent {
            name: name.into(),
            models,
            acting,
            rng: rand::SeedableRng::seed_from_u64(seed),
            demand: Vec::new(),
            instruction: Vec::new(),
            state: None,
            prev: START_ACTION,
            last: None,
            last_prev: START_ACTION,
        }
    }

    /// The features of the last frame it acted on (proposals and their attribute scores).
    pub fn last_features(&self) -> Option<&StepFeatures> {
        self.last.as_ref()
    }

    /// The previous-action input the policy read at the last step ([`START_ACTION`] at an
    /// episode's first, a blocked move's own value after one).
    pub fn last_previous_action(&self) -> usize {
        self.last_prev
    }
}

impl Agent for DdnAgent {
    type Error = PolicyError;

    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, task: &Task<'_>) -> Result<()> {
        self.demand = self.models.demands.feature(task.demand)?;
        self.instruction = self.models.instruction(task.demand, &self.demand);
        self.state = Some(self.models.policy.start_state(1)?);
        self.prev = START_ACTION;
        self.last = None;
        self.last_prev = START_ACTION;
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Action> {
        let frame = obs.frame.as_ref().ok_or_else(|| {
            PolicyError::Model(
                "the DDN agent needs a frame every step; the simulator rendered none".into(),
            )
        })?;
        let m = &self.models;
        let features = frame_features(&m.encoder, m.proposals, frame, &self.demand)?;
        let state = match &self.state {
            Some(s) => s,
            None => return Err(PolicyError::Model("act before reset".into())),
        };
        let (logits, next, prev) = m.policy_step(
            &features,
            &self.instruction,
            self.prev,
            obs.last_action_success,
            state,
        )?;
        let mut action = match self.acting {
            Acting::Greedy => greedy(&logits),
            Acting::Sample => sample(&logits, &mut self.rng),
            Acting::SampleMoves => match greedy(&logits) {
                Action::Done => Action::Done,
                _ => sample(&logits[..Action::Done.index()], &mut self.rng),
            },
        };
        if m.gate.is_some() || m.check.is_some() {
            let wants = match m.gate {
                Some(gate) => {
                    gate.wants_done(action, done_probability(&logits)) && gate.admits(&features)
                }
                None => action == Action::Done,
            };
            let done = wants
                && match &m.check {
                    Some(c) => c.sure(frame, &self.demand)?.is_some(),
                    None => true,
                };
            if done {
                action = Action::Done;
            } else if action == Action::Done {
                let moves = &logits[..Action::Done.index()];
                action = match self.acting {
                    Acting::Greedy => greedy(moves),
                    Acting::Sample | Acting::SampleMoves => sample(moves, &mut self.rng),
                };
            }
        }
        self.state = Some(next);
        self.prev = action.index();
        self.last = Some(features);
        self.last_prev = prev;
        Ok(action)
    }

    fn select_box(&mut self, _obs: &Observation, frame: &Frame) -> Result<Option<BBox>> {
        self.models
            .argmax_box(self.last.as_ref(), frame, &self.demand)
    }

    /// On segmentation proposals the agent reads the frame's instance ids, which no real
    /// camera gives: it is a starred row.
    fn privileged(&self) -> bool {
        self.models.proposals == Proposals::Segmentation
    }
}

/// The softmax probability of Done among the six `logits`.
pub fn done_probability(logits: &[f32]) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let total: f32 = logits.iter().map(|&v| (v - max).exp()).sum();
    (logits[Action::Done.index()] - max).exp() / total
}

/// An action drawn from the softmax of `logits`.
pub fn sample(logits: &[f32], rng: &mut impl rand::Rng) -> Action {
    use rand::RngExt;
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let p: Vec<f64> = logits.iter().map(|&v| f64::from(v - max).exp()).collect();
    let total: f64 = p.iter().sum();
    let mut u = rng.random_range(0.0..total);
    for (i, &pi) in p.iter().enumerate() {
        if u < pi {
            return Action::from_index(i).unwrap_or(Action::Done);
        }
        u -= pi;
    }
    Action::from_index(p.len() - 1).unwrap_or(Action::Done)
}

/// A check on the policy's Done (see the [module docs](self)): the Done stands only when
/// some proposal of the frame has an attribute score of at least `min_score` (when set)
/// and, when `max_depth` is set, a predicted depth (the median of the depth head's cells
/// in its box's centre) of at most `max_depth` metres. With `min_done_prob` set the gate
/// also decides when the policy wants Done: when its Done probability is at least that,
/// even where a move is more likely (imitation labels one Done a trajectory, so a policy
/// trained on few trajectories may never make Done its most likely action). Written and
/// parsed as `score=0.5,depth=1.5,p=0.2` (any of the three, at least one), or `never`:
/// a gate no Done passes, which takes the policy's own stop away and leaves its walk (for
/// `--oracle-stop` and `--learned-stop`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DoneGate {
    /// The least attribute score of a proposal that lets Done stand (a cosine, -1..=1);
    /// None: no score test.
    pub min_score: Option<f32>,
    /// The farthest predicted depth, in metres, of such a proposal; None: no depth test.
    pub max_depth: Option<f32>,
    /// The least Done probability at which the agent wants Done; None: it wants Done
    /// when its way of acting picks it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_done_prob: Option<f32>,
    /// No Done stands (the other fields are unused).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub never: bool,
}

impl DoneGate {
    /// The gate no Done passes: the policy's walk without its stop.
    pub const NEVER: DoneGate = DoneGate {
        min_score: None,
        max_depth: None,
        min_done_prob: None,
        never: true,
    };

    /// Whether the Done of a step with features `f` stands (always, for a gate that tests
    /// neither score nor depth; never for [`DoneGate::NEVER`]).
    pub fn admits(&self, f: &StepFeatures) -> bool {
        if self.never {
            return false;
        }
        if self.min_score.is_none() && self.max_depth.is_none() {
            return true;
        }
        f.scores
            .iter()
            .zip(&f.percept.proposals)
            .any(|(&score, p)| {
                self.min_score.is_none_or(|m| score >= m)
                    && match self.max_depth {
                        None => true,
                        Some(d) => p.log_depth.is_some_and(|l| l.exp() <= d),
                    }
            })
    }

    /// Whether an agent whose way of acting picked `picked` wants Done, given the policy's
    /// Done probability `p_done`.
    pub fn wants_done(&self, picked: Action, p_done: f32) -> bool {
        match self.min_done_prob {
            Some(p) => p_done >= p,
            None => picked == Action::Done,
        }
    }
}

impl std::fmt::Display for DoneGate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.never {
            return f.write_str("never");
        }
        let mut parts = Vec::new();
        if let Some(s) = self.min_score {
            parts.push(format!("score={s}"));
        }
        if let Some(d) = self.max_depth {
            parts.push(format!("depth={d}"));
        }
        if let Some(p) = self.min_done_prob {
            parts.push(format!("p={p}"));
        }
        f.write_str(&parts.join(","))
    }
}

impl std::str::FromStr for DoneGate {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<DoneGate, String> {
        if s.trim() == "never" {
            return Ok(DoneGate::NEVER);
        }
        let mut score = None;
        let mut depth = None;
        let mut prob = None;
        for part in s.split(',') {
            let (key, value) = part.split_once('=').ok_or_else(|| {
                format!(
                    "{part:?} in {s:?} is not KEY=VALUE; a gate is score=S[,depth=D][,p=P] or never"
                )
            })?;
            let v: f32 = value
                .trim()
                .parse()
                .map_err(|_| format!("{key}={value:?} in {s:?}: the value is not a number"))?;
            match key.trim() {
                "score" if (-1.0..=1.0).contains(&v) => score = Some(v),
                "score" => {
                    return Err(format!(
                        "score={v} in {s:?}: an attribute score is a cosine, in -1..=1"
                    ));
                }
                "depth" if v.is_finite() && v > 0.0 => depth = Some(v),
                "depth" => {
                    return Err(format!(
                        "depth={v} in {s:?}: a depth is a positive number of metres"
                    ));
                }
                "p" if (0.0..=1.0).contains(&v) => prob = Some(v),
                "p" => {
                    return Err(format!("p={v} in {s:?}: a Done probability is in 0..=1"));
                }
                other => {
                    return Err(format!(
                        "{other:?} in {s:?} is not a key of a gate; the keys are score, depth and p"
                    ));
                }
            }
        }
        Ok(DoneGate {
            min_score: score,
            max_depth: depth,
            min_done_prob: prob,
            never: false,
        })
    }
}
