//! Behaviour cloning: per-step cross-entropy against the expert over whole trajectories,
//! AdamW with warm-up and cosine decay, batches of trajectories drawn from a seeded stream
//! per epoch, atomic checkpoints with the optimiser's moments and the log, bit-exact resume.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use ddn_attribute::nn::{
    AdamW, AdamWConfig, Params, checkpoint, epoch_batch, step_rng, warmup_cosine,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};
use crate::learned::model::{ACTIONS, BOX_FEATURES, DdnPolicy, PolicyConfig, StepBatch, slot_mask};
use crate::learned::store::{FeatureStore, StoredTrajectory};

/// The checkpoint format of a policy run.
pub const POLICY_FORMAT: &str = "ddn-policy/1";

/// How a policy is trained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyTrainConfig {
    /// Passes over the training trajectories.
    pub epochs: usize,
    /// Trajectories per batch.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Warm-up steps.
    pub warmup: usize,
    /// Seed of the weights, batches and dropout.
    pub seed: u64,
    /// Weigh each step where the expert changes action by steps / such steps.
    pub inflection_weighting: bool,
    /// Weight of the in-view loss of a [`PolicyConfig::aux_in_view`] policy: binary
    /// cross-entropy per step against [`in_view_labels`](super::prepare::in_view_labels),
    /// added to the action loss (both means over the batch's steps). 0 for a policy
    /// without the head; configurations without it are written as before.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub aux_weight: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

impl PolicyTrainConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        if self.epochs == 0 || self.batch == 0 {
            return Err(PolicyError::Model(format!(
                "policy training needs epochs >= 1 and batch >= 1, got {} and {}",
                self.epochs, self.batch
            )));
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr <= 1.0) {
            return Err(PolicyError::Model(format!(
                "learning rate {} is outside (0, 1]",
                self.lr
            )));
        }
        if !(self.aux_weight.is_finite() && (0.0..=100.0).contains(&self.aux_weight)) {
            return Err(PolicyError::Model(format!(
                "in-view loss weight {} is outside [0, 100]",
                self.aux_weight
            )));
        }
        Ok(())
    }
}

/// One optimiser step's figures.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyLogEntry {
    /// Steps done after it.
    pub step: usize,
    /// The epoch it belongs to (1-based).
    pub epoch: usize,
    /// Mean cross-entropy per trajectory step.
    pub loss: f32,
    /// Share of its trajectory steps where the argmax is the expert's action.
    pub accuracy: f32,
    /// The learning rate.
    pub lr: f32,
    /// Mean in-view binary cross-entropy per step, for a policy with the in-view head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux_loss: Option<f32>,
}

/// Validation figures after an epoch.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValidationEntry {
    /// The epoch (1-based).
    pub epoch: usize,
    /// Offline cross-entropy on validation trajectories.
    pub loss: f32,
    /// Offline action accuracy on validation trajectories.
    pub accuracy: f32,
    /// Offline recall of Done (the expert's last step).
    pub done_recall: f32,
    /// Closed-loop NSR on the validation episodes, acting as the run acts (None when not
    /// run that epoch).
    pub nsr: Option<f32>,
    /// The same episodes acting the other way (greedy when the run samples, and the
    /// reverse), for comparison.
    pub nsr_other: Option<f32>,
    /// The in-view head's offline scores on the validation trajectories, for a policy with
    /// it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub in_view: Option<InViewScores>,
}

/// A batch of stored trajectories as tensors: the real steps (trajectory after
/// trajectory), the (sequence, time) layout over them for
/// [`DdnPolicy::forward_sequences`], and per (sequence, time) slot the one-hot label scaled
/// by the step's loss weight (zeros on padding).
#[derive(Clone, Debug)]
pub struct Batch {
    /// The real steps.
    pub steps: StepBatch,
    /// (b·t,) rows of `steps` (its row count for padding).
    pub layout: Tensor,
    /// (b·t, 6) weighted one-hot labels.
    pub targets: Tensor,
    /// (b·t, 6) unweighted one-hot labels.
    pub onehot: Tensor,
    /// Sequences.
    pub b: usize,
    /// Longest sequence.
    pub t: usize,
    /// Real steps.
    pub valid: usize,
    /// Sum of the real steps' loss weights.
    pub weight: f32,
}

/// The weight of a step in the loss: `inflection` where the expert's action differs from
/// its previous one (and at the first step), 1 elsewhere (inflection weighting, Wijmans et
/// al. 2019: long runs of MoveAhead would otherwise drown the turns and the Done).
pub fn step_weight(labels: &[u8], j: usize, inflection: f32) -> f32 {
    if j == 0 || labels[j] != labels[j - 1] {
        inflection
    } else {
        1.0
    }
}

/// The inflection weight that gives inflections as much total weight as the other steps:
/// steps / inflection steps (Wijmans et al. 2019), over a store.
pub fn inflection_weight(store: &FeatureStore) -> f32 {
    let (mut all, mut infl) = (0usize, 0usize);
    for t in &store.trajectories {
        all += t.len();
        infl += (0..t.len())
            .filter(|&j| step_weight(&t.labels, j, 2.0) > 1.0)
            .count();
    }
    all as f32 / infl.max(1) as f32
}

/// The tensors of trajectories `idx` of `store`, steps weighted by [`step_weight`].
pub fn batch_tensors(
    store: &FeatureStore,
    idx: &[usize],
    inflection: f32,
    device: &Device,
) -> Result<Batch> {
    let s = store.shape;
    let t = idx
        .iter()
        .map(|&i| store.trajectories[i].len())
        .max()
        .unwrap_or(0);
    let b = idx.len();
    let valid: usize = idx.iter().map(|&i| store.trajectories[i].len()).sum();
    let (k, f, g, dd) = (s.k, s.slot_dim, s.global_dim, s.demand_dim);
    let mut slots = Vec::with_capacity(valid * k * f);
    let mut boxes = Vec::with_capacity(valid * k * BOX_FEATURES);
    let mut global = Vec::with_capacity(valid * g);
    let mut demand = Vec::with_capacity(valid * dd);
    let mut prev = Vec::with_capacity(valid);
    let mut layout = vec![valid as u32; b * t];
    let mut targets = vec![0f32; b * t * ACTIONS];
    let mut onehot = vec![0f32; b * t * ACTIONS];
    let mut row = 0u32;
    let mut weight = 0f32;
    for (bi, &i) in idx.iter().enumerate() {
        let tr: &StoredTrajectory = &store.trajectories[i];
        tr.slots.extend_f32(&mut slots)?;
        boxes.extend_from_slice(&tr.boxes);
        global.extend_from_slice(&tr.global);
        for _ in 0..tr.len() {
            demand.extend_from_slice(&tr.demand);
        }
        prev.extend(tr.prev.iter().map(|&a| u32::from(a)));
        for (j, &a) in tr.labels.iter().enumerate() {
            let slot = bi * t + j;
            layout[slot] = row;
            row += 1;
            let w = step_weight(&tr.labels, j, inflection);
            targets[slot * ACTIONS + a as usize] = w;
            onehot[slot * ACTIONS + a as usize] = 1.0;
            weight += w;
        }
    }
    let mask = slot_mask(&boxes);
    let steps = StepBatch {
        slots: Tensor::from_vec(slots, (valid, k, f), device)?,
        boxes: Tensor::from_vec(boxes, (valid, k, BOX_FEATURES), device)?,
        mask: Tensor::from_vec(mask, (valid, k), device)?,
        global: Tensor::from_vec(global, (valid, g), device)?,
        demand: Tensor::from_vec(demand, (valid, dd), device)?,
        prev_action: Tensor::from_vec(prev, valid, device)?,
    };
    Ok(Batch {
        steps,
        layout: Tensor::from_vec(layout, b * t, device)?,
        targets: Tensor::from_vec(targets, (b * t, ACTIONS), device)?,
        onehot: Tensor::from_vec(onehot, (b * t, ACTIONS), device)?,
        b,
        t,
        valid,
        weight,
    })
}

/// The weighted mean cross-entropy of a batch's logits, and (argmax, expert action) of
/// each real step.
fn loss_and_predictions(logits: &Tensor, batch: &Batch) -> Result<(Tensor, Vec<(u32, u32)>)> {
    let logits = logits.reshape((batch.b * batch.t, ACTIONS))?;
    let logp = candle_nn::ops::log_softmax(&logits, 1)?;
    let loss = ((logp * &batch.targets)?.sum_all()? / -(f64::from(batch.weight).max(1e-9)))?;
    let pred = logits.argmax(1)?.to_vec1::<u32>()?;
    let labels = batch.onehot.argmax(1)?.to_vec1::<u32>()?;
    let has = batch.onehot.sum(1)?.to_vec1::<f32>()?;
    let steps = pred
        .into_iter()
        .zip(labels)
        .zip(has)
        .filter(|(_, h)| *h > 0.0)
        .map(|(pl, _)| pl)
        .collect();
    Ok((loss, steps))
}

/// A count of in-view targets that does not match a trajectory's steps is an error.
fn check_in_view(store: &FeatureStore, labels: &[Vec<u8>]) -> Result<()> {
    if labels.len() != store.trajectories.len() {
        return Err(PolicyError::Model(format!(
            "{} trajectories of in-view targets for {} stored trajectories",
            labels.len(),
            store.trajectories.len()
        )));
    }
    for (t, l) in store.trajectories.iter().zip(labels) {
        if l.len() != t.len() {
            return Err(PolicyError::Model(format!(
                "trajectory {}: {} in-view targets for {} steps",
                t.id,
                l.len(),
                t.len()
            )));
        }
    }
    Ok(())
}

/// The in-view targets of trajectories `idx`, in the order of their real steps in a batch
/// ([`batch_tensors`]): (n,) of 0 and 1.
pub fn in_view_targets(labels: &[Vec<u8>], idx: &[usize], device: &Device) -> Result<Tensor> {
    let y: Vec<f32> = idx
        .iter()
        .flat_map(|&i| labels[i].iter().map(|&v| f32::from(v)))
        .collect();
    let n = y.len();
    Ok(Tensor::from_vec(y, n, device)?)
}

/// Mean binary cross-entropy of `logits` against `targets` (both (n,)), in the stable form
/// max(x, 0) − x·y + ln(1 + e^−|x|), from ops that all pass gradients in candle.
pub fn in_view_loss(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let soft = (logits.relu()? + logits.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
    Ok((soft - (logits * targets)?)?.mean_all()?)
}

/// How well the in-view head of a policy tells steps with a satisfying object in view
/// from the others, on stored trajectories.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct InViewScores {
    /// Mean binary cross-entropy per step.
    pub loss: f32,
    /// Share of steps whose logit's sign is the target.
    pub accuracy: f32,
    /// Share of the steps whose target is 1 (the accuracy of always answering the
    /// majority is the larger of it and its complement).
    pub positives: f32,
    /// Recall of the steps whose target is 1.
    pub recall: f32,
}

/// Trains a [`DdnPolicy`] on a feature store.
pub struct PolicyTrainer {
    policy: DdnPolicy,
    params: Params,
    opt: AdamW,
    cfg: PolicyTrainConfig,
    /// Shared, not owned: DAgger's rounds hand one aggregate from trainer to trainer, and a
    /// copy of it per trainer was most of the policy stage's peak memory.
    data: Arc<FeatureStore>,
    fingerprint: String,
    inflection: f32,
    /// Per trajectory of `data`, the in-view target of each step (an aux_in_view policy).
    in_view: Option<Vec<Vec<u8>>>,
    step: usize,
    log: Vec<PolicyLogEntry>,
    validation: Vec<ValidationEntry>,
}

impl PolicyTrainer {
    /// A trainer of a policy of `model` on `data` (whose identity is `fingerprint`). The
    /// store may be shared (`Arc<FeatureStore>`): the trainer only reads it.
    pub fn new(
        model: &PolicyConfig,
        cfg: PolicyTrainConfig,
        data: impl Into<Arc<FeatureStore>>,
        fingerprint: String,
        device: &Device,
    ) -> Result<Self> {
        let data = data.into();
        cfg.validate()?;
        if data.trajectories.is_empty() {
            return Err(PolicyError::Model("no training trajectories".into()));
        }
        let s = data.shape;
        if (s.k, s.slot_dim, s.global_dim, s.demand_dim)
            != (
                model.k,
                model.slot_dim,
                model.global_dim,
                model.demand_input(),
            )
        {
            return Err(PolicyError::Model(format!(
                "the feature store has k {}, slots {}, global {}, demand {}; the policy wants {}, {}, {}, {}",
                s.k,
                s.slot_dim,
                s.global_dim,
                s.demand_dim,
                model.k,
                model.slot_dim,
                model.global_dim,
                model.demand_input()
            )));
        }
        // A previous action the policy has no input for (a noisy collection's blocked move,
        // for a policy without the collision bit).
        let values = model.previous_actions();
        if let Some((t, j)) = data.trajectories.iter().find_map(|t| {
            t.prev
                .iter()
                .position(|&p| usize::from(p) >= values)
                .map(|j| (t, j))
        }) {
            return Err(PolicyError::Model(format!(
                "trajectory {} step {j}: previous action {} for a policy of {values} previous-action values (a blocked move needs PolicyConfig::blocked_move)",
                t.id, t.prev[j]
            )));
        }
        if model.aux_in_view != (cfg.aux_weight > 0.0) {
            return Err(PolicyError::Model(format!(
                "the in-view head and its loss go together: the policy {} one and the loss weight is {}",
                if model.aux_in_view { "has" } else { "has no" },
                cfg.aux_weight
            )));
        }
        let (policy, params) =
            DdnPolicy::init(model, device, &mut ChaCha8Rng::seed_from_u64(cfg.seed))?;
        let opt = AdamW::new(
            AdamWConfig {
                lr: cfg.lr,
                ..AdamWConfig::default()
            },
            &params,
        )?;
        let inflection = if cfg.inflection_weighting {
            inflection_weight(&data)
        } else {
            1.0
        };
        Ok(PolicyTrainer {
            policy,
            params,
            opt,
            cfg,
            data,
            fingerprint,
            inflection,
            in_view: None,
            step: 0,
            log: Vec::new(),
            validation: Vec::new(),
        })
    }

    /// Gives an [`aux_in_view`](PolicyConfig::aux_in_view) policy's trainer the in-view
    /// targets of its data, one per step of each trajectory in order
    /// ([`in_view_labels`](super::prepare::in_view_labels)); a count that does not match a
    /// trajectory's steps is an error naming it.
    pub fn with_in_view(mut self, labels: Vec<Vec<u8>>) -> Result<Self> {
        check_in_view(&self.data, &labels)?;
        if !self.policy.config().aux_in_view {
            return Err(PolicyError::Model(
                "in-view targets were given to a policy without the in-view head".into(),
            ));
        }
        self.in_view = Some(labels);
        Ok(self)
    }

    /// Starts from the weights in `from` (a policy of the same config) instead of the
    /// seeded initialisation; the optimiser starts fresh. Before the first step only.
    pub fn warm_start(&mut self, from: &Params) -> Result<()> {
        if self.step > 0 {
            return Err(PolicyError::Model("warm start after training began".into()));
        }
        self.params.import("", &from.export()?)?;
        Ok(())
    }

    /// The loss weight of an inflection step (1 without inflection weighting).
    pub fn inflection(&self) -> f32 {
        self.inflection
    }

    /// Optimiser steps an epoch.
    pub fn steps_per_epoch(&self) -> usize {
        self.data.trajectories.len().div_ceil(self.cfg.batch)
    }

    /// All optimiser steps.
    pub fn total_steps(&self) -> usize {
        self.steps_per_epoch() * self.cfg.epochs
    }

    /// Steps done.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// Epochs done.
    pub fn epochs_done(&self) -> usize {
        self.step / self.steps_per_epoch()
    }

    /// Whether every step is done.
    pub fn finished(&self) -> bool {
        self.step >= self.total_steps()
    }

    /// The policy.
    pub fn policy(&self) -> &DdnPolicy {
        &self.policy
    }

    /// Its parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The policy and its parameters, the trainer's hold on its data (and its optimiser)
    /// let go: a DAgger round extends the aggregate store in place once the trainer before it
    /// no longer shares it, and warm-starts the next trainer from these parameters.
    pub fn into_policy(self) -> (DdnPolicy, Params) {
        (self.policy, self.params)
    }

    /// The data it trains on.
    pub fn data(&self) -> &FeatureStore {
        &self.data
    }

    /// The training log.
    pub fn log(&self) -> &[PolicyLogEntry] {
        &self.log
    }

    /// The validation log.
    pub fn validation(&self) -> &[ValidationEntry] {
        &self.validation
    }

    /// Records a validation entry (kept in the checkpoint).
    pub fn push_validation(&mut self, v: ValidationEntry) {
        self.validation.push(v);
    }

    /// One optimiser step.
    pub fn step(&mut self) -> Result<PolicyLogEntry> {
        let (epoch, idx) = epoch_batch(
            self.cfg.seed,
            self.data.trajectories.len(),
            self.cfg.batch,
            self.step,
        );
        let device = self.params.device().clone();
        let batch = batch_tensors(&self.data, &idx, self.inflection, &device)?;
        let valid = batch.valid;
        let mut drop_rng = step_rng(self.cfg.seed, self.step);
        let (logits, aux) = self.policy.forward_with_aux(
            &batch.steps,
            &batch.layout,
            batch.b,
            batch.t,
            Some(&mut drop_rng),
        )?;
        let (mut loss, steps) = loss_and_predictions(&logits, &batch)?;
        // The action loss alone, comparable with a policy without the head.
        let action_loss: f32 = loss.to_scalar()?;
        let mut aux_loss = None;
        if let Some(aux) = aux {
            let labels = self.in_view.as_ref().ok_or_else(|| {
                PolicyError::Model(
                    "a policy with the in-view head trains with in-view targets (with_in_view)"
                        .into(),
                )
            })?;
            let a = in_view_loss(&aux, &in_view_targets(labels, &idx, &device)?)?;
            aux_loss = Some(a.to_scalar::<f32>()?);
            loss = (loss + (a * f64::from(self.cfg.aux_weight))?)?;
        }
        let hits = steps.iter().filter(|(p, l)| p == l).count();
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
        let e = PolicyLogEntry {
            step: self.step,
            epoch: epoch + 1,
            loss: action_loss,
            aux_loss,
            accuracy: hits as f32 / valid.max(1) as f32,
            lr: lr as f32,
        };
        self.log.push(e);
        Ok(e)
    }

    fn metadata(&self) -> Result<HashMap<String, String>> {
        Ok(HashMap::from([
            ("model_config".to_owned(), json(self.policy.config())?),
            ("train_config".to_owned(), json(&self.cfg)?),
            ("fingerprint".to_owned(), self.fingerprint.clone()),
        ]))
    }

    /// Writes the checkpoint (weights, moments, logs) atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut meta = self.metadata()?;
        meta.insert("log".into(), json(&self.log)?);
        meta.insert("validation".into(), json(&self.validation)?);
        Ok(checkpoint::save_training(
            path,
            POLICY_FORMAT,
            &self.params,
            &self.opt,
            self.step,
            meta,
        )?)
    }

    /// Resumes from a checkpoint of the same model, training and data.
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let (step, meta) = checkpoint::resume_training(
            path,
            POLICY_FORMAT,
            &self.metadata()?,
            &self.params,
            &mut self.opt,
        )?;
        self.log = checkpoint::metadata_value(path, &meta, "log")?;
        self.validation = checkpoint::metadata_value(path, &meta, "validation")?;
        self.step = step;
        Ok(())
    }

    /// Writes the policy's weights alone (what `ddn eval --agent ddn` loads).
    pub fn save_policy(&self, path: &Path) -> Result<()> {
        save_policy(path, self.policy.config(), &self.params)
    }
}

/// Offline scores of a policy on stored trajectories (teacher-forced: each step sees the
/// expert's previous action).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OfflineScores {
    /// Mean cross-entropy per step (unweighted).
    pub loss: f32,
    /// Share of steps whose argmax is the expert's action.
    pub accuracy: f32,
    /// Per action (in `Action::index` order): the share of the expert's steps with that
    /// action that the policy predicts (NaN where the expert never takes it).
    pub recall: [f32; ACTIONS],
}

/// [`OfflineScores`] of `policy` on every step of `store`.
pub fn offline_scores(
    policy: &DdnPolicy,
    store: &FeatureStore,
    device: &Device,
) -> Result<OfflineScores> {
    Ok(offline_scores_and_in_view(policy, store, None, device)?.0)
}

/// [`OfflineScores`] of `policy` on every step of `store` and, for an
/// [`aux_in_view`](PolicyConfig::aux_in_view) policy given the store's in-view targets
/// `in_view`, the head's [`InViewScores`] from the same forward pass (None otherwise).
pub fn offline_scores_and_in_view(
    policy: &DdnPolicy,
    store: &FeatureStore,
    in_view: Option<&[Vec<u8>]>,
    device: &Device,
) -> Result<(OfflineScores, Option<InViewScores>)> {
    let in_view = in_view.filter(|_| policy.config().aux_in_view);
    if let Some(labels) = in_view {
        check_in_view(store, labels)?;
    }
    let (mut loss, mut total) = (0f64, 0usize);
    let (mut seen, mut right) = ([0usize; ACTIONS], [0usize; ACTIONS]);
    // In view: loss sum, steps right, positive steps, positives said.
    let (mut v_loss, mut v_right, mut v_pos, mut v_hit) = (0f64, 0usize, 0usize, 0usize);
    let idx: Vec<usize> = (0..store.trajectories.len()).collect();
    for chunk in idx.chunks(32) {
        let batch = batch_tensors(store, chunk, 1.0, device)?;
        let (logits, aux) = policy.forward_with_aux::<ChaCha8Rng>(
            &batch.steps,
            &batch.layout,
            batch.b,
            batch.t,
            None,
        )?;
        let (l, steps) = loss_and_predictions(&logits, &batch)?;
        loss += f64::from(l.to_scalar::<f32>()?) * batch.valid as f64;
        total += batch.valid;
        for (p, l) in steps {
            seen[l as usize] += 1;
            right[l as usize] += usize::from(p == l);
        }
        if let (Some(labels), Some(aux)) = (in_view, aux) {
            let y = in_view_targets(labels, chunk, device)?;
            v_loss += f64::from(in_view_loss(&aux, &y)?.to_scalar::<f32>()?) * batch.valid as f64;
            for (x, t) in aux.to_vec1::<f32>()?.into_iter().zip(y.to_vec1::<f32>()?) {
                let (said, truth) = (x > 0.0, t > 0.5);
                v_right += usize::from(said == truth);
                v_pos += usize::from(truth);
                v_hit += usize::from(said && truth);
            }
        }
    }
    let mut recall = [f32::NAN; ACTIONS];
    for a in 0..ACTIONS {
        if seen[a] > 0 {
            recall[a] = right[a] as f32 / seen[a] as f32;
        }
    }
    let share = |a: usize, b: usize| a as f32 / b.max(1) as f32;
    let scores = OfflineScores {
        loss: (loss / total.max(1) as f64) as f32,
        accuracy: share(right.iter().sum::<usize>(), total),
        recall,
    };
    let in_view = in_view.map(|_| InViewScores {
        loss: (v_loss / total.max(1) as f64) as f32,
        accuracy: share(v_right, total),
        positives: share(v_pos, total),
        recall: share(v_hit, v_pos),
    });
    Ok((scores, in_view))
}

/// The file format of a policy's weights alone.
pub const WEIGHTS_FORMAT: &str = "ddn-policy-weights/1";

/// Writes a policy's weights and config atomically.
pub fn save_policy(path: &Path, cfg: &PolicyConfig, params: &Params) -> Result<()> {
    let mut tensors = BTreeMap::new();
    for (k, v) in params.export()? {
        tensors.insert(k, v);
    }
    let meta = HashMap::from([("model_config".to_owned(), json(cfg)?)]);
    Ok(checkpoint::save(path, WEIGHTS_FORMAT, &tensors, meta)?)
}

/// Loads a policy written by [`save_policy`].
pub fn load_policy(path: &Path, device: &Device) -> Result<DdnPolicy> {
    let ck = checkpoint::load(path, WEIGHTS_FORMAT)?;
    let text = ck.metadata.get("model_config").ok_or_else(|| {
        PolicyError::Model(format!("{}: no model_config metadata", path.display()))
    })?;
    // A configuration this release cannot read names the field, not a missing entry.
    let cfg: PolicyConfig = serde_json::from_str(text).map_err(|e| {
        PolicyError::Model(format!(
            "{}: its model_config is not a policy configuration of this release: {e}",
            path.display()
        ))
    })?;
    let (policy, params) = DdnPolicy::init(&cfg, device, &mut ChaCha8Rng::seed_from_u64(0))?;
    params.import("", &ck.tensors)?;
    Ok(policy)
}

fn json<T: Serialize + ?Sized>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| PolicyError::Model(e.to_string()))
}
