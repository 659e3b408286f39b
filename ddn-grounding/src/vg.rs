//! The visual-grounding classifier (paper, Section 4.4): a transformer encoder over a CLS
//! token, a demand token, a global-feature token and one token per proposal; the CLS output
//! points at the proposal that satisfies the demand.
//!
//! Each proposal's token is an MLP over its text-space embedding, its attribute feature
//! under the demand, its box (fractions of the frame), objectness and attribute score. The
//! paper classifies the CLS output into k slots; here the CLS output is a query whose dot
//! product with each proposal's output is that proposal's logit, so the choice does not
//! depend on the order in which the front end lists its proposals, and empty slots are
//! masked out of the softmax. Trained with the cross-entropy of "one of the right
//! proposals" (−log of the probability mass on every proposal that matches a satisfying
//! object with IoU > 0.5), since a frame often shows two satisfying objects or two boxes on
//! one object.
//!
//! Frames where no proposal matches are left out of training: no choice is right there, a
//! navigation success with such a frame fails SSR whatever is chosen, and an abstain
//! output would gain nothing when the agent has already decided to call Done (it must
//! name a box). They stay in the evaluation sets, so [`SelectionScores`] is the accuracy
//! given a navigation success.
//!
//! **Abstaining (beyond the paper).** With [`VgConfig::abstain`] the model has one more
//! output, "none of these", a logit read from the CLS output, in the same softmax as the
//! proposals. It is trained on every frame: where a proposal is right its mass goes to the
//! right proposals, elsewhere (no satisfying object in range, or none of the boxes on one)
//! to "none". One minus the probability of "none" is then the probability that Done here
//! succeeds with a right box, which makes the selector a learned stop: trained on the
//! frames of the policy's own walks, it tells the agent *when* to call Done, not only
//! which box to name (`ddn eval --learned-stop`). Its choice is still the most likely
//! proposal, so at a Done it names a box as every selector does.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{D, DType, Device, Tensor};
use ddn_attribute::nn::{
    AdamW, AdamWConfig, Init, LayerNorm, Linear, Params, Scope, TransformerBlock, checkpoint,
    epoch_batch, step_rng, warmup_cosine,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{GroundingError, Result};
use crate::selector::{Candidates, Selection, Selector, argmax, box_inputs};

/// The checkpoint format of a selector's training run.
pub const VG_FORMAT: &str = "ddn-grounding/1";
/// The file format of a trained selector's weights.
pub const VG_WEIGHTS_FORMAT: &str = "ddn-grounding-weights/1";
/// The file format of a set of selector examples.
pub const EXAMPLES_FORMAT: &str = "ddn-grounding-examples/1";

/// The additive logit of an empty slot.
const MASKED: f64 = -1e9;

/// Sizes of a [`VgModel`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VgConfig {
    /// Width of a proposal's text-space embedding (384).
    pub embedding_dim: usize,
    /// Width of a proposal's attribute feature (512).
    pub attribute_dim: usize,
    /// Width of the demand's text feature (384).
    pub demand_dim: usize,
    /// Width of the global image feature.
    pub global_dim: usize,
    /// Proposals a frame.
    pub k: usize,
    /// Token width.
    pub d_model: usize,
    /// Attention heads (divides `d_model`).
    pub heads: usize,
    /// Transformer encoder layers.
    pub layers: usize,
    /// Feed-forward width.
    pub ffn_dim: usize,
    /// Dropout in training, in [0, 1).
    pub dropout: f32,
    /// Whether each proposal token also reads the proposal's predicted log-depth
    /// ([`Candidates::token_inputs`]). Beyond the paper: SSR counts a box only on an object
    /// within 1.5 m. Off in configurations written before it existed.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub box_depth: bool,
    /// Whether the model also scores "none of these" (see the [module docs](self)): its
    /// logits have k + 1 columns, the last for none, and its confidence is one minus the
    /// probability of none. Off in configurations written before it existed.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub abstain: bool,
}

impl VgConfig {
    /// The paper's structure at a width this CPU trains in a minute: tokens of 64, two
    /// encoder layers, four heads.
    pub fn quick(
        embedding_dim: usize,
        attribute_dim: usize,
        demand_dim: usize,
        global_dim: usize,
        k: usize,
    ) -> VgConfig {
        VgConfig {
            embedding_dim,
            attribute_dim,
            demand_dim,
            global_dim,
            k,
            d_model: 64,
            heads: 4,
            layers: 2,
            ffn_dim: 128,
            dropout: 0.1,
            box_depth: false,
            abstain: false,
        }
    }

    /// Columns of the logits: k, and one more for "none" when the model abstains.
    pub fn outputs(&self) -> usize {
        self.k + usize::from(self.abstain)
    }

    /// Width of a proposal token's input: embedding, attribute feature, box, objectness,
    /// (log-depth,) score.
    pub fn token_dim(&self) -> usize {
        self.embedding_dim + self.attribute_dim + box_inputs(self.box_depth)
    }

    /// Checks the sizes, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        let sizes = [
            ("demand_dim", self.demand_dim),
            ("global_dim", self.global_dim),
            ("k", self.k),
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("layers", self.layers),
            ("ffn_dim", self.ffn_dim),
        ];
        if let Some((f, v)) = sizes.iter().find(|(_, v)| *v == 0) {
            return GroundingError::invalid(f, v.to_string(), "a positive size");
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return GroundingError::invalid(
                "heads",
                self.heads.to_string(),
                "a divisor of d_model",
            );
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return GroundingError::invalid("dropout", self.dropout.to_string(), "[0, 1)");
        }
        Ok(())
    }
}

/// The inputs of `n` frames.
#[derive(Clone, Debug)]
pub struct VgBatch {
    /// (n, k, token_dim) proposal inputs (zeros for empty slots).
    pub tokens: Tensor,
    /// (n, k): 1 for a proposal, 0 for an empty slot.
    pub mask: Tensor,
    /// (n, demand_dim).
    pub demand: Tensor,
    /// (n, global_dim).
    pub global: Tensor,
}

/// The visual-grounding classifier (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct VgModel {
    cfg: VgConfig,
    token1: Linear,
    token2: Linear,
    demand_token: Linear,
    global_token: Linear,
    cls: Tensor,
    blocks: Vec<TransformerBlock>,
    ln: LayerNorm,
    query: Linear,
    key: Linear,
    /// The "none of these" logit from the CLS output (abstaining models only).
    none: Option<Linear>,
}

impl VgModel {
    /// A model with weights drawn from `rng` into `s`.
    pub fn new(cfg: &VgConfig, mut s: Scope<'_>, rng: &mut (impl Rng + ?Sized)) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.d_model;
        let token1 = Linear::new(s.pp("token.0"), cfg.token_dim(), d, rng)?;
        let token2 = Linear::new(s.pp("token.1"), d, d, rng)?;
        let demand_token = Linear::new(s.pp("demand_token"), cfg.demand_dim, d, rng)?;
        let global_token = Linear::new(s.pp("global_token"), cfg.global_dim, d, rng)?;
        let cls = s.var("cls", &[1, 1, d], Init::Uniform(0.035), rng)?;
        let blocks = (0..cfg.layers)
            .map(|l| {
                TransformerBlock::new(
                    s.pp(&format!("encoder.{l}")),
                    d,
                    cfg.heads,
                    cfg.ffn_dim,
                    cfg.dropout,
                    rng,
                )
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let ln = LayerNorm::new(s.pp("ln"), d)?;
        let query = Linear::new(s.pp("query"), d, d, rng)?;
        let key = Linear::new(s.pp("key"), d, d, rng)?;
        let none = if cfg.abstain {
            Some(Linear::new(s.pp("none"), d, 1, rng)?)
        } else {
            None
        };
        Ok(VgModel {
            cfg: cfg.clone(),
            token1,
            token2,
            demand_token,
            global_token,
            cls,
            blocks,
            ln,
            query,
            key,
            none,
        })
    }

    /// A model in a new parameter store on `device`.
    pub fn init(
        cfg: &VgConfig,
        device: &Device,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<(Self, Params)> {
        let mut params = Params::new(device);
        let m = VgModel::new(cfg, params.root(), rng)?;
        Ok((m, params))
    }

    /// Its sizes.
    pub fn config(&self) -> &VgConfig {
        &self.cfg
    }

    /// Proposal logits (n, k), empty slots at −1e9, and for an abstaining model a last
    /// column for "none" ((n, k + 1)); dropout masks from `rng` when training.
    pub fn logits<R: Rng + ?Sized>(&self, b: &VgBatch, mut rng: Option<&mut R>) -> Result<Tensor> {
        let (n, k, w) = b.tokens.dims3()?;
        if k != self.cfg.k || w != self.cfg.token_dim() {
            return Err(GroundingError::Input(format!(
                "a selector of k {} and token inputs of {} got tokens of shape {:?}",
                self.cfg.k,
                self.cfg.token_dim(),
                b.tokens.dims()
            )));
        }
        let d = self.cfg.d_model;
        let props = self
            .token2
            .forward(&self.token1.forward(&b.tokens)?.relu()?)?;
        let cls = self.cls.broadcast_as((n, 1, d))?;
        let dem = self.demand_token.forward(&b.demand)?.unsqueeze(1)?;
        let glo = self.global_token.forward(&b.global)?.unsqueeze(1)?;
        let mut x = Tensor::cat(&[&cls, &dem, &glo, &props], 1)?;
        let mask = b.mask.to_dtype(DType::F32)?;
        let keep = Tensor::cat(&[&Tensor::ones((n, 3), DType::F32, x.device())?, &mask], 1)?;
        for block in &self.blocks {
            x = block.forward_t(&x, Some(&keep), rng.as_deref_mut())?;
        }
        let x = self.ln.forward(&x)?;
        let q = self.query.forward(&x.narrow(1, 0, 1)?)?; // (n, 1, d)
        let keys = self.key.forward(&x.narrow(1, 3, k)?)?; // (n, k, d)
        let logits =
            (keys.matmul(&q.transpose(1, 2)?.contiguous()?)?.squeeze(2)? / (d as f64).sqrt())?;
        let logits = logits.broadcast_add(&((mask - 1.0)? * -MASKED)?)?;
        match &self.none {
            Some(none) => {
                let z = none.forward(&x.narrow(1, 0, 1)?.squeeze(1)?)?; // (n, 1)
                Ok(Tensor::cat(&[&logits, &z], 1)?)
            }
            None => Ok(logits),
        }
    }

    /// The targets of [`selection_loss`] for frames whose right proposals are `positives`
    /// ((n, k) of 0/1): the flags themselves, and for an abstaining model a last column
    /// that is 1 where no proposal is right ((n, k + 1)).
    pub fn targets(&self, positives: &Tensor) -> Result<Tensor> {
        if !self.cfg.abstain {
            return Ok(positives.clone());
        }
        let none = (1.0 - positives.max_keepdim(1)?)?;
        Ok(Tensor::cat(&[positives, &none], 1)?)
    }

    /// Whether choosing column `i` of the logits is right for example `e`: a right
    /// proposal, or "none" (column k) where no proposal is right.
    pub fn is_right(&self, e: &GroundingExample, i: usize) -> bool {
        if self.cfg.abstain && i == self.cfg.k {
            !e.has_positive()
        } else {
            e.is_right(i)
        }
    }
}

impl Selector for VgModel {
    fn name(&self) -> &str {
        "vg"
    }

    fn select(&self, c: &Candidates<'_>) -> Result<Option<Selection>> {
        if c.is_empty() {
            return Ok(None);
        }
        let cfg = &self.cfg;
        let (rows, mask) = c.token_inputs(cfg.k, cfg.box_depth)?;
        if c.demand.len() != cfg.demand_dim || c.percept.global.len() != cfg.global_dim {
            return Err(GroundingError::Input(format!(
                "a selector for {}-d demands and {}-d global features got {} and {}",
                cfg.demand_dim,
                cfg.global_dim,
                c.demand.len(),
                c.percept.global.len()
            )));
        }
        let device = self.cls.device();
        let batch = VgBatch {
            tokens: Tensor::from_vec(rows.clone(), (1, cfg.k, rows.len() / cfg.k), device)?,
            mask: Tensor::from_vec(mask, (1, cfg.k), device)?,
            demand: Tensor::from_slice(c.demand, (1, cfg.demand_dim), device)?,
            global: Tensor::from_slice(&c.percept.global, (1, cfg.global_dim), device)?,
        };
        let logits: Vec<f32> = self
            .logits::<ChaCha8Rng>(&batch, None)?
            .flatten_all()?
            .to_vec1()?;
        let n = c.len().min(cfg.k);
        if cfg.abstain {
            // The proposals and "none" in one softmax; the choice is the likeliest proposal.
            let mut z = logits[..n].to_vec();
            z.push(logits[cfg.k]);
            let p = softmax(&z);
            return Ok(argmax(&p[..n]).map(|i| Selection {
                index: i,
                bbox: c.percept.proposals[i].bbox,
                confidence: 1.0 - p[n],
            }));
        }
        let p = softmax(&logits[..n]);
        Ok(argmax(&p).map(|i| Selection {
            index: i,
            bbox: c.percept.proposals[i].bbox,
            confidence: p[i],
        }))
    }

    fn abstains(&self) -> bool {
        self.cfg.abstain
    }
}

fn softmax(v: &[f32]) -> Vec<f32> {
    let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = v.iter().map(|x| (x - m).exp()).collect();
    let s: f32 = e.iter().sum();
    e.into_iter().map(|x| x / s).collect()
}

/// log Σ exp over the last axis, (n, k) → (n,), shifted by the (detached) row maximum.
fn logsumexp(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    Ok((x.broadcast_sub(&m)?.exp()?.sum_keepdim(D::Minus1)?.log()? + m)?.squeeze(D::Minus1)?)
}

/// Per frame, −log of the probability mass the logits (n, k) put on the right proposals
/// (`positives`, (n, k) of 0/1): (n,). Every frame needs a positive (for an abstaining
/// model, [`VgModel::targets`] gives every frame one).
pub fn selection_loss(logits: &Tensor, positives: &Tensor) -> Result<Tensor> {
    let pos = (logits + ((positives - 1.0)? * -MASKED)?)?;
    Ok((logsumexp(logits)? - logsumexp(&pos)?)?)
}

/// One frame's selector inputs and its labels.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundingExample {
    /// Where it comes from (`train/0012/final`, `val/0003/jitter-1`, …).
    pub id: String,
    /// The demand's text feature.
    pub demand: Vec<f32>,
    /// k × token_dim proposal inputs ([`Candidates::token_inputs`]).
    pub tokens: Vec<f32>,
    /// Real proposals (the first `n` rows of `tokens`).
    pub n: usize,
    /// The global image feature.
    pub global: Vec<f32>,
    /// k flags: 1 where the proposal matches a satisfying object in range (IoU > 0.5).
    pub positives: Vec<f32>,
}

impl GroundingExample {
    /// Whether some proposal is right.
    pub fn has_positive(&self) -> bool {
        self.positives.iter().any(|&p| p > 0.0)
    }

    /// Whether choosing proposal `i` is right (a real proposal that matches).
    pub fn is_right(&self, i: usize) -> bool {
        i < self.n && self.positives.get(i).is_some_and(|&p| p > 0.0)
    }

    /// The real proposals' attribute scores (the last input of each token).
    pub fn scores(&self, token_dim: usize) -> Vec<f32> {
        (0..self.n)
            .map(|i| self.tokens[(i + 1) * token_dim - 1])
            .collect()
    }
}

/// Widths of a set of examples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExampleShape {
    /// Proposals a frame.
    pub k: usize,
    /// Width of a proposal token's input.
    pub token_dim: usize,
    /// Width of the demand feature.
    pub demand_dim: usize,
    /// Width of the global feature.
    pub global_dim: usize,
}

/// Examples of one shape.
#[derive(Clone, Debug, PartialEq)]
pub struct ExampleSet {
    /// Their widths.
    pub shape: ExampleShape,
    /// The examples.
    pub examples: Vec<GroundingExample>,
}

impl ExampleSet {
    /// A set, checking every example against `shape`.
    pub fn new(shape: ExampleShape, examples: Vec<GroundingExample>) -> Result<ExampleSet> {
        for e in &examples {
            let ok = e.tokens.len() == shape.k * shape.token_dim
                && e.demand.len() == shape.demand_dim
                && e.global.len() == shape.global_dim
                && e.positives.len() == shape.k
                && e.n <= shape.k;
            if !ok {
                return Err(GroundingError::Input(format!(
                    "example {}: {} token values, {}-d demand, {}-d global, {} flags, {} proposals; the set wants {shape:?}",
                    e.id,
                    e.tokens.len(),
                    e.demand.len(),
                    e.global.len(),
                    e.positives.len(),
                    e.n
                )));
            }
        }
        Ok(ExampleSet { shape, examples })
    }

    /// How many examples have a right proposal.
    pub fn positive_frames(&self) -> usize {
        self.examples.iter().filter(|e| e.has_positive()).count()
    }

    /// The examples where some proposal is right (what training uses).
    pub fn with_positives(&self) -> ExampleSet {
        ExampleSet {
            shape: self.shape,
            examples: self
                .examples
                .iter()
                .filter(|e| e.has_positive())
                .cloned()
                .collect(),
        }
    }

    /// Writes the set atomically with `identity` (what made it), checksummed. The tensors
    /// are written from the examples a piece at a time ([`checkpoint::save_pieces`]), so
    /// saving holds no second copy of the set.
    pub fn save(&self, path: &Path, identity: &str) -> Result<()> {
        let s = self.shape;
        let n = self.examples.len();
        type Field = fn(&GroundingExample) -> &[f32];
        let column = |shape: Vec<usize>, f: Field| checkpoint::Pieces {
            shape,
            values: Box::new(move |sink| self.examples.iter().for_each(|e| sink(f(e)))),
        };
        let mut tensors = BTreeMap::from([
            (
                "tokens".to_owned(),
                column(vec![n, s.k, s.token_dim], |e| &e.tokens),
            ),
            (
                "demand".to_owned(),
                column(vec![n, s.demand_dim], |e| &e.demand),
            ),
            (
                "global".to_owned(),
                column(vec![n, s.global_dim], |e| &e.global),
            ),
            (
                "positives".to_owned(),
                column(vec![n, s.k], |e| &e.positives),
            ),
        ]);
        tensors.insert(
            "n".to_owned(),
            checkpoint::Pieces {
                shape: vec![n],
                values: Box::new(|sink| {
                    self.examples.iter().for_each(|e| sink(&[e.n as f32]));
                }),
            },
        );
        let ids: Vec<&str> = self.examples.iter().map(|e| e.id.as_str()).collect();
        let meta = HashMap::from([
            ("identity".to_owned(), identity.to_owned()),
            ("shape".to_owned(), to_json(&s)?),
            ("ids".to_owned(), to_json(&ids)?),
        ]);
        Ok(checkpoint::save_pieces(
            path,
            EXAMPLES_FORMAT,
            &tensors,
            meta,
        )?)
    }

    /// Reads a set written by [`ExampleSet::save`] with the same `identity`; a set of other
    /// inputs is refused naming both identities.
    pub fn load(path: &Path, identity: &str) -> Result<ExampleSet> {
        checkpoint::load_with(path, EXAMPLES_FORMAT, |tensors, metadata| {
            let theirs = metadata.get("identity").map_or("(missing)", String::as_str);
            if theirs != identity {
                return Err(GroundingError::Checkpoint(format!(
                    "{}: examples of other inputs: {theirs} (now {identity}); delete the file to rebuild it",
                    path.display()
                )));
            }
            let shape: ExampleShape = checkpoint::metadata_value(path, metadata, "shape")?;
            let ids: Vec<String> = checkpoint::metadata_value(path, metadata, "ids")?;
            let get = |name: &str, width: usize| -> Result<&checkpoint::TensorBytes<'_>> {
                let t = tensors.iter().find(|t| t.name == name).ok_or_else(|| {
                    GroundingError::Checkpoint(format!("{}: no tensor {name:?}", path.display()))
                })?;
                if t.bytes.len() != ids.len() * width * 4 {
                    return Err(GroundingError::Checkpoint(format!(
                        "{}: tensor {name:?} holds {} values for {} examples of {width}",
                        path.display(),
                        t.bytes.len() / 4,
                        ids.len()
                    )));
                }
                Ok(t)
            };
            let (tw, s) = (shape.k * shape.token_dim, shape);
            let (tokens, demand, global) = (
                get("tokens", tw)?,
                get("demand", s.demand_dim)?,
                get("global", s.global_dim)?,
            );
            let (positives, counts) = (get("positives", s.k)?, get("n", 1)?);
            // Every length was checked above, so each row is there.
            let row = |t: &checkpoint::TensorBytes<'_>, i: usize, w: usize| {
                t.values(i * w, w).unwrap_or_default()
            };
            let examples = ids
                .into_iter()
                .enumerate()
                .map(|(i, id)| GroundingExample {
                    id,
                    tokens: row(tokens, i, tw),
                    demand: row(demand, i, s.demand_dim),
                    global: row(global, i, s.global_dim),
                    positives: row(positives, i, s.k),
                    n: row(counts, i, 1)[0] as usize,
                })
                .collect();
            ExampleSet::new(shape, examples)
        })
    }

    /// Examples `idx` as a batch and their (n, k) positive flags.
    pub fn batch(&self, idx: &[usize], device: &Device) -> Result<(VgBatch, Tensor)> {
        let s = self.shape;
        let n = idx.len();
        let pick = |f: &dyn Fn(&GroundingExample) -> &[f32]| -> Vec<f32> {
            idx.iter()
                .flat_map(|&i| f(&self.examples[i]).iter().copied())
                .collect()
        };
        let mut mask = vec![0f32; n * s.k];
        for (r, &i) in idx.iter().enumerate() {
            mask[r * s.k..r * s.k + self.examples[i].n].fill(1.0);
        }
        let batch = VgBatch {
            tokens: Tensor::from_vec(pick(&|e| &e.tokens), (n, s.k, s.token_dim), device)?,
            mask: Tensor::from_vec(mask, (n, s.k), device)?,
            demand: Tensor::from_vec(pick(&|e| &e.demand), (n, s.demand_dim), device)?,
            global: Tensor::from_vec(pick(&|e| &e.global), (n, s.global_dim), device)?,
        };
        let positives = Tensor::from_vec(pick(&|e| &e.positives), (n, s.k), device)?;
        Ok((batch, positives))
    }
}

/// How a selector is trained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VgTrainConfig {
    /// Passes over the training frames.
    pub epochs: usize,
    /// Frames per batch.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Warm-up steps.
    pub warmup: usize,
    /// Seed of the weights, the batches and dropout.
    pub seed: u64,
}

impl Default for VgTrainConfig {
    fn default() -> Self {
        VgTrainConfig {
            epochs: 30,
            batch: 64,
            lr: 1e-3,
            warmup: 30,
            seed: 2023,
        }
    }
}

impl VgTrainConfig {
    /// Checks the values, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        if !(1..=100_000).contains(&self.epochs) {
            return GroundingError::invalid("epochs", self.epochs.to_string(), "1..=100000");
        }
        if !(1..=4096).contains(&self.batch) {
            return GroundingError::invalid("batch", self.batch.to_string(), "1..=4096 frames");
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr <= 1.0) {
            return GroundingError::invalid("lr", self.lr.to_string(), "a learning rate in (0, 1]");
        }
        Ok(())
    }
}

/// One optimiser step's figures.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VgLogEntry {
    /// Steps done after it.
    pub step: usize,
    /// Its epoch (1-based).
    pub epoch: usize,
    /// Mean loss of the batch.
    pub loss: f32,
    /// Share of the batch's frames where the choice is right.
    pub accuracy: f32,
    /// Learning rate.
    pub lr: f32,
}

/// Validation figures after an epoch.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VgValidation {
    /// The epoch (1-based).
    pub epoch: usize,
    /// Mean loss on the validation frames that have a right proposal.
    pub loss: f32,
    /// Selection accuracy on all validation frames (given a navigation success).
    pub accuracy: f32,
    /// For an abstaining model given the frames of validation walks: the mean loss over
    /// all of them, "none" the target where no proposal is right (what the epoch of such
    /// a model is chosen by).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_loss: Option<f32>,
    /// On the same frames, the share where the likeliest output (a proposal or "none") is
    /// right.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_accuracy: Option<f32>,
}

/// Selection accuracy given a navigation success, on a set of frames (every frame counts,
/// those where no proposal is right too).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectionScores {
    /// Frames.
    pub frames: usize,
    /// The trained selector (None when none was given).
    pub vg: Option<f32>,
    /// [`AttributeArgmax`](crate::selector::AttributeArgmax).
    pub argmax: f32,
    /// A proposal drawn uniformly (the expected accuracy: right proposals / proposals).
    pub random: f32,
    /// The best proposal (the share of frames where some proposal is right: what boxes
    /// allow).
    pub oracle_proposal: f32,
    /// The true box (1 by definition: the bound with perfect boxes).
    pub oracle_box: f32,
}

/// A model's outputs on one example.
#[derive(Clone, Copy, Debug)]
struct Choice {
    /// The likeliest proposal (the box named at Done).
    proposal: usize,
    /// The likeliest output: a proposal, or k for "none" (an abstaining model).
    output: usize,
    /// The frame's loss, where it has a target: a right proposal, or for an abstaining
    /// model every frame.
    loss: Option<f32>,
}

/// `model`'s logits (no dropout) on every example of `set`, 256 at a time: `f` gets each
/// batch's example indices, logits and positive flags.
fn over_batches(
    model: &VgModel,
    set: &ExampleSet,
    device: &Device,
    mut f: impl FnMut(&[usize], &Tensor, &Tensor) -> Result<()>,
) -> Result<()> {
    let idx: Vec<usize> = (0..set.examples.len()).collect();
    for chunk in idx.chunks(256) {
        let (batch, positives) = set.batch(chunk, device)?;
        let logits = model.logits::<ChaCha8Rng>(&batch, None)?;
        f(chunk, &logits, &positives)?;
    }
    Ok(())
}

/// The choices of `model` on every example of `set`.
fn choices(model: &VgModel, set: &ExampleSet, device: &Device) -> Result<Vec<Choice>> {
    let k = model.config().k;
    let mut out = Vec::with_capacity(set.examples.len());
    over_batches(model, set, device, |chunk, logits, positives| {
        let proposal = logits.narrow(1, 0, k)?.argmax(1)?.to_vec1::<u32>()?;
        let output = logits.argmax(1)?.to_vec1::<u32>()?;
        let loss = selection_loss(logits, &model.targets(positives)?)?.to_vec1::<f32>()?;
        for (((&i, p), o), l) in chunk.iter().zip(proposal).zip(output).zip(loss) {
            let e = &set.examples[i];
            out.push(Choice {
                proposal: p as usize,
                output: o as usize,
                loss: (model.config().abstain || e.has_positive()).then_some(l),
            });
        }
        Ok(())
    })?;
    Ok(out)
}

/// The share of `set`'s examples whose chosen proposal in `choices` is right.
fn hit_rate(choices: &[Choice], set: &ExampleSet) -> f32 {
    let hits = choices
        .iter()
        .zip(&set.examples)
        .filter(|(c, e)| e.is_right(c.proposal))
        .count();
    hits as f32 / set.examples.len().max(1) as f32
}

fn mean(v: impl Iterator<Item = f32>) -> f32 {
    let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    sum / n.max(1) as f32
}

/// For each example of `set`, an abstaining `model`'s probability that some proposal is
/// right (one minus that of "none": its confidence, what a learned stop compares with its
/// threshold). Errors for a model that does not abstain.
pub fn stop_probabilities(model: &VgModel, set: &ExampleSet, device: &Device) -> Result<Vec<f32>> {
    let k = model.config().k;
    if !model.config().abstain {
        return GroundingError::invalid("abstain", "false".into(), "a selector that abstains");
    }
    let mut out = Vec::with_capacity(set.examples.len());
    over_batches(model, set, device, |_, logits, _| {
        // Masked slots sit at −1e9 and take no mass, as in `select`.
        let rows: Vec<Vec<f32>> = logits.to_vec2()?;
        out.extend(rows.iter().map(|r| 1.0 - softmax(r)[k]));
        Ok(())
    })?;
    Ok(out)
}

/// [`SelectionScores`] of `model` (if any) and the training-free selectors on `set`.
pub fn selection_scores(
    model: Option<&VgModel>,
    set: &ExampleSet,
    device: &Device,
) -> Result<SelectionScores> {
    let n = set.examples.len().max(1) as f32;
    let argmax_hits = set
        .examples
        .iter()
        .filter(|e| argmax(&e.scores(set.shape.token_dim)).is_some_and(|i| e.is_right(i)))
        .count();
    let random: f32 = set
        .examples
        .iter()
        .filter(|e| e.n > 0)
        .map(|e| e.positives.iter().sum::<f32>() / e.n as f32)
        .sum();
    let vg = match model {
        Some(m) => Some(hit_rate(&choices(m, set, device)?, set)),
        None => None,
    };
    Ok(SelectionScores {
        frames: set.examples.len(),
        vg,
        argmax: argmax_hits as f32 / n,
        random: random / n,
        oracle_proposal: set.positive_frames() as f32 / n,
        oracle_box: 1.0,
    })
}

/// Trains a [`VgModel`] on the frames of an [`ExampleSet`] that have a right proposal (on
/// every frame, for an abstaining model).
pub struct VgTrainer {
    model: VgModel,
    params: Params,
    opt: AdamW,
    cfg: VgTrainConfig,
    data: ExampleSet,
    fingerprint: String,
    step: usize,
    log: Vec<VgLogEntry>,
    validation: Vec<VgValidation>,
}

impl VgTrainer {
    /// A trainer of a selector of `model` on `data` (whose identity is `fingerprint`);
    /// frames without a right proposal are left out, unless the model abstains (they teach
    /// it "none"). It takes the set, which holds most of a run's memory, rather than a copy.
    pub fn new(
        model: &VgConfig,
        cfg: VgTrainConfig,
        data: ExampleSet,
        fingerprint: String,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let data = if model.abstain {
            data
        } else {
            data.with_positives()
        };
        if data.positive_frames() == 0 {
            return Err(GroundingError::Input(
                "no training frame has a proposal that matches a satisfying object".into(),
            ));
        }
        let s = data.shape;
        if (s.k, s.token_dim, s.demand_dim, s.global_dim)
            != (
                model.k,
                model.token_dim(),
                model.demand_dim,
                model.global_dim,
            )
        {
            return Err(GroundingError::Input(format!(
                "examples of {s:?} for a selector of k {}, token inputs {}, demand {}, global {}",
                model.k,
                model.token_dim(),
                model.demand_dim,
                model.global_dim
            )));
        }
        let (m, params) = VgModel::init(model, device, &mut ChaCha8Rng::seed_from_u64(cfg.seed))?;
        let opt = AdamW::new(
            AdamWConfig {
                lr: cfg.lr,
                ..AdamWConfig::default()
            },
            &params,
        )?;
        Ok(VgTrainer {
            model: m,
            params,
            opt,
            cfg,
            data,
            fingerprint,
            step: 0,
            log: Vec::new(),
            validation: Vec::new(),
        })
    }

    /// Training frames (those with a right proposal, or all for an abstaining model).
    pub fn frames(&self) -> usize {
        self.data.examples.len()
    }

    /// Optimiser steps an epoch.
    pub fn steps_per_epoch(&self) -> usize {
        self.data.examples.len().div_ceil(self.cfg.batch)
    }

    /// All optimiser steps.
    pub fn total_steps(&self) -> usize {
        self.steps_per_epoch() * self.cfg.epochs
    }

    /// Steps done.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// Whether every step is done.
    pub fn finished(&self) -> bool {
        self.step >= self.total_steps()
    }

    /// The model.
    pub fn model(&self) -> &VgModel {
        &self.model
    }

    /// Its parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The training log.
    pub fn log(&self) -> &[VgLogEntry] {
        &self.log
    }

    /// The validation log.
    pub fn validation(&self) -> &[VgValidation] {
        &self.validation
    }

    /// Scores the model on `set` (frames where Done succeeds) and, for an abstaining
    /// model, on the frames of validation walks `walks`, and records the entry for the
    /// epoch just finished.
    pub fn validate(
        &mut self,
        set: &ExampleSet,
        walks: Option<&ExampleSet>,
    ) -> Result<VgValidation> {
        let device = self.params.device().clone();
        let c = choices(&self.model, set, &device)?;
        let (stop_loss, stop_accuracy) = match walks {
            Some(w) if self.model.config().abstain => {
                let cw = choices(&self.model, w, &device)?;
                let right = cw
                    .iter()
                    .zip(&w.examples)
                    .filter(|(c, e)| self.model.is_right(e, c.output))
                    .count();
                (
                    Some(mean(cw.iter().filter_map(|c| c.loss))),
                    Some(right as f32 / w.examples.len().max(1) as f32),
                )
            }
            _ => (None, None),
        };
        let v = VgValidation {
            epoch: self.step / self.steps_per_epoch().max(1),
            loss: mean(
                c.iter()
                    .zip(&set.examples)
                    .filter(|(_, e)| e.has_positive())
                    .filter_map(|(c, _)| c.loss),
            ),
            accuracy: hit_rate(&c, set),
            stop_loss,
            stop_accuracy,
        };
        self.validation.push(v);
        Ok(v)
    }

    /// One optimiser step.
    pub fn step(&mut self) -> Result<VgLogEntry> {
        let (epoch, idx) = epoch_batch(
            self.cfg.seed,
            self.data.examples.len(),
            self.cfg.batch,
            self.step,
        );
        let device = self.params.device().clone();
        let (batch, positives) = self.data.batch(&idx, &device)?;
        let mut drop_rng = step_rng(self.cfg.seed, self.step);
        let logits = self.model.logits(&batch, Some(&mut drop_rng))?;
        let loss = selection_loss(&logits, &self.model.targets(&positives)?)?.mean_all()?;
        let pick = logits.argmax(1)?.to_vec1::<u32>()?;
        let hits = idx
            .iter()
            .zip(pick)
            .filter(|(i, p)| self.model.is_right(&self.data.examples[**i], *p as usize))
            .count();
        let lr = warmup_cosine(
            self.step,
            self.cfg.warmup,
            self.total_steps(),
            self.cfg.lr,
            0.05,
        );
        let grads = loss.backward()?;
        self.opt.step(&self.params, &grads, lr)?;
        self.step += 1;
        let e = VgLogEntry {
            step: self.step,
            epoch: epoch + 1,
            loss: loss.to_scalar()?,
            accuracy: hits as f32 / idx.len().max(1) as f32,
            lr: lr as f32,
        };
        self.log.push(e);
        Ok(e)
    }

    fn metadata(&self) -> Result<HashMap<String, String>> {
        Ok(HashMap::from([
            ("model_config".to_owned(), to_json(self.model.config())?),
            ("train_config".to_owned(), to_json(&self.cfg)?),
            ("fingerprint".to_owned(), self.fingerprint.clone()),
        ]))
    }

    /// Writes weights, moments and logs atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut meta = self.metadata()?;
        meta.insert("validation".into(), to_json(&self.validation)?);
        let at = (&self.params, &self.opt, self.step);
        crate::train::save_with_log(path, VG_FORMAT, at, meta, &self.log)
    }

    /// Resumes from a checkpoint of the same model, training and data; anything else is
    /// refused naming what differs.
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let id = self.metadata()?;
        let (step, log, meta) =
            crate::train::resume_with_log(path, VG_FORMAT, &id, &self.params, &mut self.opt)?;
        self.log = log;
        self.validation = checkpoint::metadata_value(path, &meta, "validation")?;
        self.step = step;
        Ok(())
    }

    /// Writes the model's weights alone (what [`load_vg`] reads).
    pub fn save_model(&self, path: &Path) -> Result<()> {
        save_vg(path, self.model.config(), &self.params)
    }
}

/// Writes a selector's weights and config atomically.
pub fn save_vg(path: &Path, cfg: &VgConfig, params: &Params) -> Result<()> {
    let meta = HashMap::from([("model_config".to_owned(), to_json(cfg)?)]);
    Ok(checkpoint::save(
        path,
        VG_WEIGHTS_FORMAT,
        &params.export()?,
        meta,
    )?)
}

/// Loads a selector written by [`save_vg`]; a damaged file, another format or weights that
/// do not fit the config are errors naming the file.
pub fn load_vg(path: &Path, device: &Device) -> Result<VgModel> {
    let ck = checkpoint::load(path, VG_WEIGHTS_FORMAT)?;
    let cfg: VgConfig = checkpoint::metadata_value(path, &ck.metadata, "model_config")?;
    let (m, params) = VgModel::init(&cfg, device, &mut ChaCha8Rng::seed_from_u64(0))?;
    params.import("", &ck.tensors)?;
    Ok(m)
}

fn to_json<T: Serialize + ?Sized>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| GroundingError::Checkpoint(e.to_string()))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use ddn_attribute::nn::missing_gradients;
    use ddn_metrics::BBox;
    use rand::RngExt;

    use super::*;
    use crate::perception::{Percept, Proposal};
    use crate::selector::AttributeArgmax;

    fn tiny() -> VgConfig {
        VgConfig {
            embedding_dim: 3,
            attribute_dim: 4,
            demand_dim: 5,
            global_dim: 2,
            k: 4,
            d_model: 8,
            heads: 2,
            layers: 2,
            ffn_dim: 16,
            dropout: 0.1,
            box_depth: false,
            abstain: false,
        }
    }

    fn shape() -> ExampleShape {
        let c = tiny();
        ExampleShape {
            k: c.k,
            token_dim: c.token_dim(),
            demand_dim: c.demand_dim,
            global_dim: c.global_dim,
        }
    }

    /// Frames whose right proposal is the one whose first embedding value has the sign of
    /// the demand's first value (a rule the scores do not give away); some frames have
    /// fewer proposals, some none right.
    fn examples(n: usize, seed: u64) -> ExampleSet {
        frames(n, seed, false)
    }

    /// As [`examples`]; with `visible_none`, the frames with no right proposal show it:
    /// every proposal has the other sign (what an abstaining model can learn).
    fn frames(n: usize, seed: u64, visible_none: bool) -> ExampleSet {
        let s = shape();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let examples = (0..n)
            .map(|i| {
                let real = rng.random_range(2..=s.k);
                let sign: f32 = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let mut demand: Vec<f32> = (0..s.demand_dim)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                demand[0] = sign;
                let right = rng.random_range(0..real);
                let mut tokens = vec![0f32; s.k * s.token_dim];
                let mut positives = vec![0f32; s.k];
                for j in 0..real {
                    let row = &mut tokens[j * s.token_dim..(j + 1) * s.token_dim];
                    for v in row.iter_mut() {
                        *v = rng.random_range(-0.5..0.5);
                    }
                    let none = visible_none && i % 7 == 3;
                    row[0] = if j == right && !none { sign } else { -sign };
                    row[s.token_dim - 2] = 0.5; // objectness
                }
                if i % 7 != 3 {
                    positives[right] = 1.0;
                }
                GroundingExample {
                    id: format!("t/{i}"),
                    demand,
                    tokens,
                    n: real,
                    global: vec![rng.random_range(-1.0..1.0), 0.5],
                    positives,
                }
            })
            .collect();
        ExampleSet::new(s, examples).unwrap()
    }

    fn train_cfg(epochs: usize) -> VgTrainConfig {
        VgTrainConfig {
            epochs,
            batch: 16,
            lr: 5e-3,
            warmup: 2,
            seed: 7,
        }
    }

    #[test]
    fn every_variable_gets_a_gradient_and_logits_mask_empty_slots() {
        let set = examples(8, 1);
        let (m, params) =
            VgModel::init(&tiny(), &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        let idx: Vec<usize> = (0..8).filter(|&i| set.examples[i].has_positive()).collect();
        let (batch, positives) = set.batch(&idx, &Device::Cpu).unwrap();
        let logits = m
            .logits(&batch, Some(&mut ChaCha8Rng::seed_from_u64(4)))
            .unwrap();
        assert_eq!(logits.dims(), &[idx.len(), 4]);
        let rows: Vec<Vec<f32>> = logits.to_vec2().unwrap();
        for (r, &i) in rows.iter().zip(&idx) {
            for (j, v) in r.iter().enumerate() {
                assert_eq!(
                    j >= set.examples[i].n,
                    *v < -1e8,
                    "slot {j} of example {i}: {v}"
                );
            }
        }
        let loss = selection_loss(&logits, &positives)
            .unwrap()
            .mean_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        assert_eq!(
            missing_gradients(&params, &grads).unwrap(),
            Vec::<String>::new()
        );
    }

    #[test]
    fn training_lowers_the_loss_and_beats_the_scores() {
        let train = examples(192, 1);
        let val = examples(64, 2);
        let mut t = VgTrainer::new(
            &tiny(),
            train_cfg(25),
            train.clone(),
            "t".into(),
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(t.frames(), train.with_positives().examples.len());
        let first = t.validate(&val, None).unwrap();
        while !t.finished() {
            t.step().unwrap();
        }
        let last = t.validate(&val, None).unwrap();
        assert!(last.loss < 0.5 * first.loss, "{first:?} → {last:?}");
        let s = selection_scores(Some(t.model()), &val, &Device::Cpu).unwrap();
        assert!(
            s.vg.unwrap() > s.argmax + 0.2 && s.vg.unwrap() > s.random + 0.2,
            "{s:?}"
        );
        assert!(s.vg.unwrap() <= s.oracle_proposal, "{s:?}");
        assert_eq!(s.frames, 64);
    }

    #[test]
    fn an_abstaining_selector_learns_when_no_proposal_is_right() {
        let cfg = VgConfig {
            abstain: true,
            ..tiny()
        };
        assert_eq!(cfg.outputs(), cfg.k + 1);
        // Configurations written before the option read as without it.
        let old = serde_json::to_value(tiny()).unwrap();
        assert!(old.get("abstain").is_none(), "{old}");
        let train = frames(224, 1, true);
        let val = frames(96, 2, true);
        let mut t =
            VgTrainer::new(&cfg, train_cfg(30), train.clone(), "t".into(), &Device::Cpu).unwrap();
        // Every frame trains, those with no right proposal too.
        assert_eq!(t.frames(), 224);
        assert!(train.positive_frames() < 224);
        // Every variable gets a gradient, the "none" head too, and the logits have k + 1
        // columns.
        let (batch, positives) = train.batch(&[0, 3, 10], &Device::Cpu).unwrap();
        let logits = t.model().logits::<ChaCha8Rng>(&batch, None).unwrap();
        assert_eq!(logits.dims(), &[3, 5]);
        let targets = t
            .model()
            .targets(&positives)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(
            targets[1][4], 1.0,
            "frame 3 has no right proposal: {targets:?}"
        );
        assert_eq!(targets[0][4], 0.0, "{targets:?}");
        let loss = selection_loss(&logits, &t.model().targets(&positives).unwrap())
            .unwrap()
            .mean_all()
            .unwrap();
        assert_eq!(
            missing_gradients(t.params(), &loss.backward().unwrap()).unwrap(),
            Vec::<String>::new()
        );
        let first = t.validate(&val, Some(&val)).unwrap();
        while !t.finished() {
            t.step().unwrap();
        }
        let last = t.validate(&val, Some(&val)).unwrap();
        let (l0, l1) = (first.stop_loss.unwrap(), last.stop_loss.unwrap());
        assert!(l1 < 0.5 * l0, "{first:?} → {last:?}");
        assert!(last.stop_accuracy.unwrap() > 0.9, "{last:?}");
        // Its confidence is low where no proposal is right and high where one is.
        let m = t.model();
        let conf = |e: &GroundingExample| {
            let s = val.shape;
            let percept = Percept {
                proposals: (0..e.n)
                    .map(|j| {
                        let row = &e.tokens[j * s.token_dim..(j + 1) * s.token_dim];
                        Proposal {
                            bbox: BBox::new(0.0, 0.0, 8.0, 8.0),
                            objectness: row[s.token_dim - 2],
                            embedding: row[..3].to_vec(),
                            log_depth: None,
                        }
                    })
                    .collect(),
                global: e.global.clone(),
            };
            let attributes: Vec<f32> = (0..e.n)
                .flat_map(|j| e.tokens[j * s.token_dim + 3..j * s.token_dim + 7].to_vec())
                .collect();
            let scores = e.scores(s.token_dim);
            let c = Candidates {
                demand: &e.demand,
                percept: &percept,
                attributes: &attributes,
                scores: &scores,
                width: 8,
                height: 8,
            };
            m.select(&c).unwrap().unwrap().confidence
        };
        let mean_of = |right: bool| {
            let v: Vec<f32> = val
                .examples
                .iter()
                .filter(|e| e.has_positive() == right)
                .map(conf)
                .collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let (with, without) = (mean_of(true), mean_of(false));
        assert!(with > 0.8 && without < 0.2, "{with} {without}");
        // The batched probabilities (on the stored tokens) tell the same apart.
        let batched = stop_probabilities(m, &val, &Device::Cpu).unwrap();
        assert_eq!(batched.len(), val.examples.len());
        for (e, p) in val.examples.iter().zip(&batched) {
            assert_eq!(e.has_positive(), *p > 0.5, "{} {p}", e.id);
        }
        let plain = VgModel::init(&tiny(), &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(3))
            .unwrap()
            .0;
        assert!(stop_probabilities(&plain, &val, &Device::Cpu).is_err());
        assert!(m.abstains() && !AttributeArgmax.abstains());
        // A model that does not abstain keeps k columns and its old loss.
        assert_eq!(tiny().outputs(), tiny().k);
    }

    #[test]
    fn resume_gives_the_same_bits_and_other_runs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let train = examples(48, 1);
        let ck = dir.path().join("c.safetensors");
        let trainer = |epochs| {
            VgTrainer::new(
                &tiny(),
                train_cfg(epochs),
                train.clone(),
                "fp".into(),
                &Device::Cpu,
            )
            .unwrap()
        };
        let mut a = trainer(4);
        for _ in 0..5 {
            a.step().unwrap();
        }
        a.save_checkpoint(&ck).unwrap();
        let mut b = trainer(4);
        b.resume(&ck).unwrap();
        while !a.finished() {
            a.step().unwrap();
            b.step().unwrap();
        }
        assert_eq!(a.params().export().unwrap(), b.params().export().unwrap());
        assert_eq!(a.log(), b.log());
        let mut other = trainer(5);
        let e = other.resume(&ck).unwrap_err().to_string();
        assert!(
            e.contains("c.safetensors") && e.contains("train_config"),
            "{e}"
        );
        let weights = dir.path().join("w.safetensors");
        a.save_model(&weights).unwrap();
        let m = load_vg(&weights, &Device::Cpu).unwrap();
        let (batch, _) = train.batch(&[0, 1], &Device::Cpu).unwrap();
        let want = a
            .model()
            .logits::<ChaCha8Rng>(&batch, None)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let got = m
            .logits::<ChaCha8Rng>(&batch, None)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(want, got);
        let e = load_vg(&ck, &Device::Cpu).unwrap_err().to_string();
        assert!(
            e.contains("c.safetensors") && e.contains(VG_WEIGHTS_FORMAT),
            "{e}"
        );
        let mut bytes = std::fs::read(&weights).unwrap();
        let at = bytes.len() - 3;
        bytes[at] ^= 0x40;
        std::fs::write(&weights, bytes).unwrap();
        let e = load_vg(&weights, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("w.safetensors") && e.contains("damaged"), "{e}");
    }

    #[test]
    fn example_sets_round_trip_and_refuse_other_inputs() {
        let dir = tempfile::tempdir().unwrap();
        let set = examples(10, 5);
        let p = dir.path().join("e.safetensors");
        set.save(&p, "inputs A").unwrap();
        assert_eq!(ExampleSet::load(&p, "inputs A").unwrap(), set);
        let e = ExampleSet::load(&p, "inputs B").unwrap_err().to_string();
        assert!(
            e.contains("e.safetensors") && e.contains("inputs A") && e.contains("inputs B"),
            "{e}"
        );
        let mut bad = set.examples[0].clone();
        bad.tokens.pop();
        let e = ExampleSet::new(shape(), vec![bad]).unwrap_err().to_string();
        assert!(e.contains("example t/0"), "{e}");
    }

    #[test]
    fn the_selector_picks_a_proposal_or_nothing() {
        let (m, _) =
            VgModel::init(&tiny(), &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        let percept = Percept {
            proposals: (0..3)
                .map(|i| Proposal {
                    bbox: BBox::new(0.0, 0.0, 10.0 + i as f32, 10.0),
                    objectness: 0.4,
                    embedding: vec![0.1 * i as f32; 3],
                    log_depth: None,
                })
                .collect(),
            global: vec![0.0, 1.0],
        };
        let attributes = vec![0.2; 3 * 4];
        let c = Candidates {
            demand: &[0.5; 5],
            percept: &percept,
            attributes: &attributes,
            scores: &[0.1, 0.2, 0.3],
            width: 32,
            height: 32,
        };
        let s = m.select(&c).unwrap().unwrap();
        assert!(
            s.index < 3 && s.confidence > 0.0 && s.confidence <= 1.0,
            "{s:?}"
        );
        assert_eq!(s.bbox, percept.proposals[s.index].bbox);
        let empty = Percept {
            proposals: vec![],
            global: vec![0.0, 1.0],
        };
        let none = Candidates {
            percept: &empty,
            attributes: &[],
            scores: &[],
            ..c
        };
        assert_eq!(m.select(&none).unwrap(), None);
        assert_eq!(AttributeArgmax.select(&none).unwrap(), None);
        let wrong = Candidates {
            demand: &[0.5; 4],
            ..c
        };
        let e = m.select(&wrong).unwrap_err().to_string();
        assert!(e.contains("5-d demands") && e.contains("got 4"), "{e}");
    }

    #[test]
    fn a_selector_with_box_depth_reads_it_and_old_configs_have_none() {
        let cfg = VgConfig {
            box_depth: true,
            ..tiny()
        };
        assert_eq!(cfg.token_dim(), tiny().token_dim() + 1);
        // Configurations written before the option read as without it, and one without it
        // is written as before.
        let old = serde_json::to_value(tiny()).unwrap();
        assert!(old.get("box_depth").is_none(), "{old}");
        assert_eq!(serde_json::from_value::<VgConfig>(old).unwrap(), tiny());
        let (m, params) =
            VgModel::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        let proposals = |depth: f32| Percept {
            proposals: (0..3)
                .map(|i| Proposal {
                    bbox: BBox::new(0.0, 0.0, 10.0 + i as f32, 10.0),
                    objectness: 0.4,
                    embedding: vec![0.1 * i as f32; 3],
                    log_depth: Some(depth * i as f32),
                })
                .collect(),
            global: vec![0.0, 1.0],
        };
        let (near, far) = (proposals(0.0), proposals(3.0));
        let attributes = vec![0.2; 3 * 4];
        let c = |p| Candidates {
            demand: &[0.5; 5],
            percept: p,
            attributes: &attributes,
            scores: &[0.1, 0.2, 0.3],
            width: 32,
            height: 32,
        };
        let (rows, _) = c(&far).token_inputs(4, true).unwrap();
        let w = cfg.token_dim();
        assert_eq!(rows.len(), 4 * w);
        assert_eq!(&rows[2 * w + w - 2..3 * w], &[6.0, 0.3]);
        // The depth changes the choice's confidence: the model reads it.
        let (a, b) = (
            m.select(&c(&near)).unwrap().unwrap(),
            m.select(&c(&far)).unwrap().unwrap(),
        );
        assert_ne!(a.confidence, b.confidence);
        // Every variable still gets a gradient.
        let set = ExampleSet::new(
            ExampleShape {
                token_dim: w,
                ..shape()
            },
            vec![GroundingExample {
                id: "d/0".into(),
                demand: vec![0.5; 5],
                tokens: rows,
                n: 3,
                global: vec![0.0, 1.0],
                positives: vec![0.0, 1.0, 0.0, 0.0],
            }],
        )
        .unwrap();
        let b = set.batch(&[0], &Device::Cpu).unwrap();
        let loss = selection_loss(&m.logits::<ChaCha8Rng>(&b.0, None).unwrap(), &b.1)
            .unwrap()
            .mean_all()
            .unwrap();
        assert_eq!(
            missing_gradients(&params, &loss.backward().unwrap()).unwrap(),
            Vec::<String>::new()
        );
    }
}
