//! The DDN policy network: proposal tokens from attribute features, a fusion transformer,
//! a demand-and-scene query decoding them, a recurrent core and a six-way action head.
//!
//! Paper, Section 4.3 (Fig. 3): each of the k proposals of a frame gives a token (an MLP over
//! its attribute feature, box and objectness; here also its attribute score, the cosine
//! that ranks proposals for the demand, so the Done decision need not rediscover it); a transformer encoder fuses the tokens; a
//! transformer decoder queried by a token made from the demand's text feature and the global
//! image feature reads them; its output, with an embedding of the previous action, feeds a
//! 2-layer LSTM and the action head. A learned "nothing" token always sits in the memory, so
//! a frame without proposals (a wall) still has something to attend to.

use candle_core::{D, DType, Device, Tensor};
use ddn_attribute::nn::l2_normalize;
use ddn_attribute::nn::{
    DecoderBlock, Init, LayerNorm, Linear, Lstm, LstmState, Mlp, Params, Scope, TransformerBlock,
};
use ddn_sim_bridge::Action;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// Actions the head chooses from (MoveAhead, RotateLeft, RotateRight, LookUp, LookDown,
/// Done, in `Action::index` order).
pub const ACTIONS: usize = 6;
/// The "previous action" of an episode's first step.
pub const START_ACTION: usize = ACTIONS;
/// The "previous action" after a MoveAhead that did not move (blocked: AI2-THOR's
/// `lastActionSuccess` false), for a policy with [`PolicyConfig::blocked_move`].
pub const BLOCKED_MOVE: usize = ACTIONS + 1;
/// Per-proposal scalars of a step's features besides its slot feature: the box (x0, y0, x1,
/// y1 as fractions of the frame), the objectness, the proposal's attribute score for the
/// demand (see [`StepFeatures::scores`](super::StepFeatures::scores)) and its predicted
/// log-depth (0 from a front end without a depth head). A token reads the first
/// [`PolicyConfig::box_inputs`] of them.
pub const BOX_FEATURES: usize = 7;
/// The per-proposal scalars of a policy without [`PolicyConfig::proposal_depth`] (and of
/// feature shards written before it): [`BOX_FEATURES`] less the depth.
pub const BOX_FEATURES_WITHOUT_DEPTH: usize = BOX_FEATURES - 1;

/// Sizes of a [`DdnPolicy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Width of a proposal's slot feature: the attribute module's output (512), or the
    /// perception embedding (384) for the no-attribute-module ablation.
    pub slot_dim: usize,
    /// Width of the demand feature (384 for MiniLM).
    pub demand_dim: usize,
    /// Width of the global image feature.
    pub global_dim: usize,
    /// Proposals a step.
    pub k: usize,
    /// Token width inside the transformers.
    pub d_model: usize,
    /// Attention heads (divides `d_model`).
    pub heads: usize,
    /// Transformer encoder layers over the proposal tokens.
    pub fusion_layers: usize,
    /// Feed-forward width of the transformer blocks.
    pub ffn_dim: usize,
    /// Width of the previous-action embedding.
    pub action_dim: usize,
    /// LSTM width.
    pub lstm_hidden: usize,
    /// LSTM layers (2 in the paper).
    pub lstm_layers: usize,
    /// Dropout in training, in [0, 1).
    pub dropout: f32,
    /// Whether the previous-action input tells a blocked MoveAhead ([`BLOCKED_MOVE`]) from
    /// one that moved: the collision bit every simulator reports (AI2-THOR's
    /// `lastActionSuccess`), which the paper's agent did not read. Without it a policy that
    /// meets a wall sees the same frame and the same previous action again, and repeats
    /// itself. Configurations written before it existed have none.
    #[serde(default)]
    pub blocked_move: bool,
    /// Whether each proposal's token also reads the front end's predicted log-depth of its
    /// box ([`ddn_grounding::Proposal::log_depth`]): how far the object is, which decides a
    /// success (within 1.5 m) and which the box's size tells only through the object's
    /// unknown real size. Configurations written before it existed have none, and one
    /// without it is written as they were (so earlier run folders keep their identity).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub proposal_depth: bool,
    /// The `w/o text encoder` ablation: the policy's demand input is a bag of words
    /// ([`Vocabulary::bag`](super::words::Vocabulary::bag)) that a learned MLP maps to the
    /// `demand_dim`-wide feature the query reads, instead of the text encoder's feature.
    /// Configurations without it are written as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub words: Option<WordsConfig>,
    /// An auxiliary head (beyond the paper): from each step's fused output, before the
    /// LSTM, a logit of whether an object that satisfies the demand is in view
    /// ([`in_view_labels`](super::prepare::in_view_labels)), trained beside the actions
    /// ([`PolicyTrainConfig::aux_weight`](super::train::PolicyTrainConfig::aux_weight)).
    /// Behaviour cloning labels Done once a trajectory; this labels every step with what
    /// the Done decision and the approach need to see. Acting never reads the head.
    /// Configurations without it are written as before.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub aux_in_view: bool,
}

/// The learned instruction encoder of a [`PolicyConfig::words`] policy: a bag of
/// `vocabulary` words → `hidden` (ReLU, dropout) → the policy's `demand_dim`, scaled to
/// unit length as the text encoder's features are.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WordsConfig {
    /// Words in the vocabulary (the width of a bag).
    pub vocabulary: usize,
    /// Width of the MLP's hidden layer.
    pub hidden: usize,
    /// [`Vocabulary::fingerprint`](super::words::Vocabulary::fingerprint) of the words the
    /// bag's inputs stand for: weights are refused with another vocabulary of the same size.
    pub fingerprint: String,
}

impl WordsConfig {
    /// The MLP's hidden width of the ablation's runs: 256, about a bag's width (263 words
    /// on the official data's seen instructions) and below the 384-d feature it replaces.
    pub const HIDDEN: usize = 256;
}

impl PolicyConfig {
    /// The paper's structure (2-layer fusion encoder, one decoder block, 2-layer LSTM) at
    /// widths this CPU trains in minutes: tokens of 128, LSTM of 256.
    pub fn paper(slot_dim: usize, demand_dim: usize, global_dim: usize, k: usize) -> Self {
        PolicyConfig {
            slot_dim,
            demand_dim,
            global_dim,
            k,
            d_model: 128,
            heads: 4,
            fusion_layers: 2,
            ffn_dim: 256,
            action_dim: 16,
            lstm_hidden: 256,
            lstm_layers: 2,
            dropout: 0.1,
            blocked_move: true,
            proposal_depth: true,
            words: None,
            aux_in_view: false,
        }
    }

    /// The same structure narrowed for a 2-minute run: tokens of 64, one fusion layer, LSTM
    /// of 128.
    pub fn quick(slot_dim: usize, demand_dim: usize, global_dim: usize, k: usize) -> Self {
        PolicyConfig {
            d_model: 64,
            fusion_layers: 1,
            ffn_dim: 128,
            lstm_hidden: 128,
            ..PolicyConfig::paper(slot_dim, demand_dim, global_dim, k)
        }
    }

    /// A preset by name: `quick` or `paper`.
    pub fn preset(
        name: &str,
        slot_dim: usize,
        demand_dim: usize,
        global_dim: usize,
        k: usize,
    ) -> Result<Self> {
        match name {
            "quick" => Ok(Self::quick(slot_dim, demand_dim, global_dim, k)),
            "paper" => Ok(Self::paper(slot_dim, demand_dim, global_dim, k)),
            other => Err(PolicyError::Model(format!(
                "unknown policy preset {other:?}; expected quick or paper"
            ))),
        }
    }

    /// The per-proposal scalars a token reads: [`BOX_FEATURES`], less the depth without
    /// [`PolicyConfig::proposal_depth`].
    pub fn box_inputs(&self) -> usize {
        if self.proposal_depth {
            BOX_FEATURES
        } else {
            BOX_FEATURES_WITHOUT_DEPTH
        }
    }

    /// Values the previous-action input takes: the six actions, [`START_ACTION`] and, with
    /// [`PolicyConfig::blocked_move`], [`BLOCKED_MOVE`].
    pub fn previous_actions(&self) -> usize {
        ACTIONS + 1 + usize::from(self.blocked_move)
    }

    /// The previous-action input after `action`, which `moved` says did what it says: a
    /// blocked MoveAhead is [`BLOCKED_MOVE`] when the policy reads it.
    pub fn previous_action(&self, action: Action, moved: bool) -> usize {
        if self.blocked_move && action == Action::MoveAhead && !moved {
            BLOCKED_MOVE
        } else {
            action.index()
        }
    }

    /// Width of the demand input a step batch holds: the bag of words of a
    /// [`words`](Self::words) policy, else the demand feature.
    pub fn demand_input(&self) -> usize {
        self.words
            .as_ref()
            .map_or(self.demand_dim, |w| w.vocabulary)
    }

    /// Checks the sizes.
    pub fn validate(&self) -> Result<()> {
        let mut sizes = vec![
            ("slot_dim", self.slot_dim),
            ("demand_dim", self.demand_dim),
            ("global_dim", self.global_dim),
            ("k", self.k),
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("ffn_dim", self.ffn_dim),
            ("action_dim", self.action_dim),
            ("lstm_hidden", self.lstm_hidden),
            ("lstm_layers", self.lstm_layers),
        ];
        if let Some(w) = &self.words {
            sizes.extend([
                ("words.vocabulary", w.vocabulary),
                ("words.hidden", w.hidden),
            ]);
        }
        if let Some((f, _)) = sizes.iter().find(|(_, v)| *v == 0) {
            return Err(PolicyError::Model(format!(
                "policy config: {f} is 0; every size must be positive"
            )));
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(PolicyError::Model(format!(
                "policy config: heads {} does not divide d_model {}",
                self.heads, self.d_model
            )));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(PolicyError::Model(format!(
                "policy config: dropout {} is outside [0, 1)",
                self.dropout
            )));
        }
        Ok(())
    }
}

/// The inputs of `n` steps (flattened over batch and time).
#[derive(Clone, Debug)]
pub struct StepBatch {
    /// (n, k, slot_dim): each proposal's slot feature (zeros for empty slots).
    pub slots: Tensor,
    /// (n, k, [`BOX_FEATURES`]): box as fractions of the frame, objectness, attribute score
    /// and log-depth (zeros for empty slots).
    pub boxes: Tensor,
    /// (n, k): 1 for a real proposal, 0 for an empty slot.
    pub mask: Tensor,
    /// (n, global_dim).
    pub global: Tensor,
    /// (n, demand_dim): the demand feature; (n, vocabulary) bags of words for a
    /// [`PolicyConfig::words`] policy.
    pub demand: Tensor,
    /// (n,) u32: the previous action's index, [`START_ACTION`] at a first step.
    pub prev_action: Tensor,
}

/// The (n·k) keep-mask of slots whose box features (k × [`BOX_FEATURES`] a step) are a
/// real proposal's: 1 where the objectness is positive, 0 for an empty slot.
pub fn slot_mask(boxes: &[f32]) -> Vec<f32> {
    boxes
        .chunks(BOX_FEATURES)
        .map(|c| if c[4] > 0.0 { 1.0 } else { 0.0 })
        .collect()
}

/// The DDN policy (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct DdnPolicy {
    cfg: PolicyConfig,
    token1: Linear,
    token2: Linear,
    nothing: Tensor,
    fusion: Vec<TransformerBlock>,
    memory_ln: LayerNorm,
    query: Linear,
    decoder: DecoderBlock,
    out_ln: LayerNorm,
    action_emb: Tensor,
    lstm: Lstm,
    head: Linear,
    /// The bag-of-words instruction encoder of a [`PolicyConfig::words`] policy.
    words: Option<Mlp>,
    /// The in-view head of a [`PolicyConfig::aux_in_view`] policy.
    aux: Option<Linear>,
}

impl DdnPolicy {
    /// A policy with weights drawn from `rng` into `s`.
    pub fn new(
        cfg: &PolicyConfig,
        mut s: Scope<'_>,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.d_model;
        let token1 = Linear::new(s.pp("token.0"), cfg.slot_dim + cfg.box_inputs(), d, rng)?;
        let token2 = Linear::new(s.pp("token.1"), d, d, rng)?;
        let nothing = s.var("nothing", &[1, 1, d], Init::Uniform(0.035), rng)?;
        let fusion = (0..cfg.fusion_layers)
            .map(|l| {
                TransformerBlock::new(
                    s.pp(&format!("fusion.{l}")),
                    d,
                    cfg.heads,
                    cfg.ffn_dim,
                    cfg.dropout,
                    rng,
                )
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let memory_ln = LayerNorm::new(s.pp("memory_ln"), d)?;
        let query = Linear::new(s.pp("query"), cfg.demand_dim + cfg.global_dim, d, rng)?;
        let decoder = DecoderBlock::new(
            s.pp("decoder"),
            d,
            d,
            cfg.heads,
            cfg.ffn_dim,
            cfg.dropout,
            rng,
        )?;
        let out_ln = LayerNorm::new(s.pp("out_ln"), d)?;
        let action_emb = s.var(
            "action_embedding",
            &[cfg.previous_actions(), cfg.action_dim],
            Init::Uniform(0.035),
            rng,
        )?;
        let lstm = Lstm::new(
            s.pp("lstm"),
            d + cfg.action_dim,
            cfg.lstm_hidden,
            cfg.lstm_layers,
            rng,
        )?;
        let head = Linear::new(s.pp("head"), cfg.lstm_hidden, ACTIONS, rng)?;
        // Drawn last, so the other weights of a seed are those of a policy without it.
        let words = cfg
            .words
            .as_ref()
            .map(|w| {
                Mlp::new(
                    s.pp("words"),
                    &[w.vocabulary, w.hidden, cfg.demand_dim],
                    cfg.dropout,
                    rng,
                )
            })
            .transpose()?;
        // After the words, for the same reason.
        let aux = cfg
            .aux_in_view
            .then(|| Linear::new(s.pp("aux_in_view"), d, 1, rng))
            .transpose()?;
        Ok(DdnPolicy {
            cfg: cfg.clone(),
            token1,
            token2,
            nothing,
            fusion,
            memory_ln,
            query,
            decoder,
            out_ln,
            action_emb,
            lstm,
            head,
            words,
            aux,
        })
    }

    /// A policy in a new parameter store on `device`.
    pub fn init(
        cfg: &PolicyConfig,
        device: &Device,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<(Self, Params)> {
        let mut params = Params::new(device);
        let p = DdnPolicy::new(cfg, params.root(), rng)?;
        Ok((p, params))
    }

    /// Its sizes.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The per-step encoding (everything before the LSTM) of `n` steps: (n, d_model +
    /// action_dim). Dropout masks come from `rng` when training.
    pub fn encode<R: Rng + ?Sized>(
        &self,
        b: &StepBatch,
        mut rng: Option<&mut R>,
    ) -> Result<Tensor> {
        let (n, k, f) = b.slots.dims3()?;
        if k != self.cfg.k || f != self.cfg.slot_dim {
            return Err(PolicyError::Model(format!(
                "a policy of k {} and slot_dim {} got slot features of shape {:?}",
                self.cfg.k,
                self.cfg.slot_dim,
                b.slots.dims()
            )));
        }
        let (dn, dd) = b.demand.dims2()?;
        if dn != n || dd != self.cfg.demand_input() {
            return Err(PolicyError::Model(format!(
                "a policy reading {}-d {} got a demand input of shape {:?} for {n} steps",
                self.cfg.demand_input(),
                if self.cfg.words.is_some() {
                    "bags of words"
                } else {
                    "demand features"
                },
                b.demand.dims()
            )));
        }
        let boxes = if self.cfg.proposal_depth {
            b.boxes.clone()
        } else {
            b.boxes.narrow(2, 0, BOX_FEATURES_WITHOUT_DEPTH)?
        };
        let x = Tensor::cat(&[&b.slots, &boxes], 2)?;
        let tokens = self.token2.forward(&self.token1.forward(&x)?.relu()?)?;
        let nothing = self.nothing.broadcast_as((n, 1, self.cfg.d_model))?;
        let mut memory = Tensor::cat(&[&nothing, &tokens], 1)?;
        let ones = Tensor::ones((n, 1), DType::F32, b.mask.device())?;
        let mask = Tensor::cat(&[&ones, &b.mask.to_dtype(DType::F32)?], 1)?;
        for block in &self.fusion {
            memory = block.forward_t(&memory, Some(&mask), rng.as_deref_mut())?;
        }
        let memory = self.memory_ln.forward(&memory)?;
        let demand = match &self.words {
            // At unit length, as the text encoder's features are.
            Some(mlp) => l2_normalize(&mlp.forward_t(&b.demand, rng.as_deref_mut())?)?,
            None => b.demand.clone(),
        };
        let q = self
            .query
            .forward(&Tensor::cat(&[&demand, &b.global], 1)?)?
            .unsqueeze(1)?;
        let o = self
            .decoder
            .forward_t(&q, None, &memory, Some(&mask), rng)?
            .squeeze(1)?;
        let o = self.out_ln.forward(&o)?;
        let a = self.action_emb.index_select(&b.prev_action, 0)?;
        Ok(Tensor::cat(&[&o, &a], D::Minus1)?)
    }

    /// Action logits (b, t, 6) for `b` sequences of `t` steps from zero recurrent state.
    /// `steps` holds only the real steps (any order); `layout` (b·t, u32) names, for each
    /// (sequence, time) slot in sequence-major order, its row of `steps`, or `steps`' row
    /// count for padding (which reads zeros). The per-step encoder so runs on real steps
    /// only, not on the padding of short sequences.
    pub fn forward_sequences<R: Rng + ?Sized>(
        &self,
        steps: &StepBatch,
        layout: &Tensor,
        b: usize,
        t: usize,
        rng: Option<&mut R>,
    ) -> Result<Tensor> {
        Ok(self.forward_with_aux(steps, layout, b, t, rng)?.0)
    }

    /// [`forward_sequences`](Self::forward_sequences) and, for a
    /// [`PolicyConfig::aux_in_view`] policy, the in-view logits of the real steps (n, in
    /// `steps`' order).
    pub fn forward_with_aux<R: Rng + ?Sized>(
        &self,
        steps: &StepBatch,
        layout: &Tensor,
        b: usize,
        t: usize,
        rng: Option<&mut R>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let x = self.encode(steps, rng)?;
        let aux = match &self.aux {
            // The fused output, before the previous action joins it.
            Some(head) => Some(
                head.forward(&x.narrow(1, 0, self.cfg.d_model)?)?
                    .squeeze(1)?,
            ),
            None => None,
        };
        let w = x.dim(1)?;
        let zero = Tensor::zeros((1, w), x.dtype(), x.device())?;
        let x = Tensor::cat(&[&x, &zero], 0)?
            .index_select(layout, 0)?
            .reshape((b, t, w))?;
        let (h, _) = self.lstm.forward(&x, None)?;
        Ok((self.head.forward(&h)?, aux))
    }

    /// The recurrent state of `batch` episodes at their start.
    pub fn start_state(&self, batch: usize) -> Result<LstmState> {
        Ok(self.lstm.zero_state(batch, self.nothing.device())?)
    }

    /// One step of `n` episodes: logits (n, 6) and the next state.
    pub fn step(&self, steps: &StepBatch, state: &LstmState) -> Result<(Tensor, LstmState)> {
        let x = self.encode::<rand_chacha::ChaCha8Rng>(steps, None)?;
        let (h, s) = self.lstm.step(&x, state)?;
        Ok((self.head.forward(&h)?, s))
    }
}

/// The action of a row of logits: the most likely one (ties to the lower index).
pub fn greedy(logits: &[f32]) -> Action {
    let mut best = 0;
    for (i, &v) in logits.iter().enumerate() {
        if v > logits[best] {
            best = i;
        }
    }
    Action::from_index(best).unwrap_or(Action::Done)
}
