//! Training the attribute module: seeded batches, AdamW with warm-up and cosine decay,
//! validation, and checkpoints that let a killed run resume bit for bit.
//!
//! Step `s` draws its batch and its dropout masks from ChaCha8 seeded by the run's seed on
//! stream `s + 1`, so a run resumed from the checkpoint of step `s` takes exactly the steps
//! the uninterrupted run would have taken.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::contrastive::{Batch, PairSet, info_nce};
use crate::error::{AttributeError, Result};
use crate::module::{AttributeConfig, AttributeModule};
use crate::nn::{AdamW, AdamWConfig, Params, checkpoint, warmup_cosine};

/// The file of the latest checkpoint in a run folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// The file of the best-validation weights in a run folder.
pub const BEST_FILE: &str = "best.safetensors";
/// The training log in a run folder: one JSON [`LogEntry`] per step, rewritten with each
/// checkpoint (so it never runs ahead of the checkpoint a resume starts from).
pub const LOG_FILE: &str = "log.jsonl";
/// The checkpoint format: `/2` added the checksum and exact floats in the stored state.
const FORMAT: &str = "ddn-attribute/2";

/// How to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Seeds the initial weights, every batch and every dropout mask.
    pub seed: u64,
    /// Optimiser steps in all (the cosine schedule ends here).
    pub steps: usize,
    /// Anchor demands per batch.
    pub batch_demands: usize,
    /// Kind-1 negatives (same demand, an object that does not satisfy it) per anchor.
    pub neg_same_demand: usize,
    /// Kind-2 negatives (same object, a demand it does not satisfy) per anchor.
    pub neg_same_object: usize,
    /// InfoNCE temperature.
    pub temperature: f64,
    /// Linear warm-up steps.
    pub warmup_steps: usize,
    /// The learning rate at the end of the cosine decay, as a fraction of the peak.
    pub min_lr_ratio: f64,
    /// The optimiser.
    pub optimizer: AdamWConfig,
    /// Validate and checkpoint every this many steps (and at the last step).
    pub val_every: usize,
    /// Fixed validation batches (drawn once from the seed).
    pub val_batches: usize,
}

impl Default for TrainConfig {
    fn default() -> TrainConfig {
        TrainConfig {
            seed: 2023,
            steps: 400,
            batch_demands: 64,
            neg_same_demand: 4,
            neg_same_object: 4,
            temperature: 0.1,
            warmup_steps: 20,
            min_lr_ratio: 0.05,
            optimizer: AdamWConfig::default(),
            val_every: 20,
            val_batches: 8,
        }
    }
}

impl TrainConfig {
    /// Checks every value once, up front.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, value: String, expected| {
            Err(AttributeError::InvalidConfig {
                field,
                value,
                expected,
            })
        };
        if self.steps == 0 {
            return bad("steps", "0".into(), "a positive number of steps");
        }
        if self.batch_demands < 2 {
            return bad(
                "batch_demands",
                self.batch_demands.to_string(),
                "at least 2",
            );
        }
        if !self.temperature.is_finite() || self.temperature <= 0.0 {
            return bad(
                "temperature",
                self.temperature.to_string(),
                "a positive number",
            );
        }
        if !self.optimizer.lr.is_finite() || self.optimizer.lr <= 0.0 {
            return bad(
                "optimizer.lr",
                self.optimizer.lr.to_string(),
                "a positive number",
            );
        }
        if self.warmup_steps >= self.steps {
            return bad(
                "warmup_steps",
                self.warmup_steps.to_string(),
                "fewer warm-up steps than steps",
            );
        }
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return bad(
                "min_lr_ratio",
                self.min_lr_ratio.to_string(),
                "a fraction in [0, 1]",
            );
        }
        if self.val_every == 0 || self.val_batches == 0 {
            return bad(
                "val_every / val_batches",
                format!("{} / {}", self.val_every, self.val_batches),
                "positive numbers",
            );
        }
        Ok(())
    }
}

/// Frozen input features: one table of demand features and one of object features; the
/// pair sets index their rows.
#[derive(Clone, Debug)]
pub struct Features {
    /// (demands, demand_dim).
    pub demands: Tensor,
    /// (objects, object_dim).
    pub objects: Tensor,
}

impl Features {
    /// The input rows of a batch.
    pub fn gather(&self, batch: &Batch) -> Result<(Tensor, Tensor)> {
        let device = self.demands.device();
        let di = Tensor::from_slice(&batch.demand_rows, batch.demand_rows.len(), device)?;
        let oi = Tensor::from_slice(&batch.object_rows, batch.object_rows.len(), device)?;
        Ok((
            self.demands.index_select(&di, 0)?,
            self.objects.index_select(&oi, 0)?,
        ))
    }
}

/// One line of the training log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogEntry {
    /// Steps done, this one included.
    pub step: usize,
    /// Training loss of this step's batch.
    pub train_loss: f32,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Validation loss, on validation steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_loss: Option<f32>,
    /// Training wall time so far, in seconds, summed over resumed sessions.
    pub elapsed_s: f64,
}

/// Where a run stands.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Steps done.
    pub step: usize,
    /// Every step's log line.
    pub history: Vec<LogEntry>,
    /// (step, validation loss, elapsed seconds) of the best validation so far.
    pub best: Option<(usize, f32, f64)>,
    /// Training wall time so far, in seconds.
    pub elapsed_s: f64,
}

/// A training run of the attribute module.
#[derive(Debug)]
pub struct Trainer {
    module: AttributeModule,
    params: Params,
    opt: AdamW,
    model_cfg: AttributeConfig,
    cfg: TrainConfig,
    features: Features,
    train: PairSet,
    val_batches: Vec<Batch>,
    fingerprint: String,
    state: TrainState,
}

fn step_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// The module a run of seed `seed` starts from (the untrained reference of the evaluation),
/// on `device`.
pub fn initial_module(
    cfg: &AttributeConfig,
    seed: u64,
    device: &Device,
) -> Result<AttributeModule> {
    Ok(AttributeModule::init(cfg, device, &mut step_rng(seed, 0))?.0)
}

impl Trainer {
    /// A fresh run: weights from `cfg.seed`, validation batches drawn once from `val`.
    /// `fingerprint` names the data and encoder (dataset, splits, model), so that a run
    /// folder is never resumed with other inputs. The module lives on the device of the
    /// feature tables.
    pub fn new(
        model_cfg: AttributeConfig,
        cfg: TrainConfig,
        features: Features,
        train: PairSet,
        val: &PairSet,
        fingerprint: String,
    ) -> Result<Trainer> {
        cfg.validate()?;
        let (module, params) = AttributeModule::init(
            &model_cfg,
            features.demands.device(),
            &mut step_rng(cfg.seed, 0),
        )?;
        let opt = AdamW::new(cfg.optimizer.clone(), &params)?;
        let mut vrng = step_rng(cfg.seed, u64::MAX);
        let val_batches = (0..cfg.val_batches)
            .map(|_| {
                val.sample(
                    cfg.batch_demands,
                    cfg.neg_same_demand,
                    cfg.neg_same_object,
                    &mut vrng,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Trainer {
            module,
            params,
            opt,
            model_cfg,
            cfg,
            features,
            train,
            val_batches,
            fingerprint,
            state: TrainState::default(),
        })
    }

    /// The module (its weights are the current ones).
    pub fn module(&self) -> &AttributeModule {
        &self.module
    }

    /// Its variables.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Where the run stands.
    pub fn state(&self) -> &TrainState {
        &self.state
    }

    /// The training configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Whether every step is done.
    pub fn finished(&self) -> bool {
        self.state.step >= self.cfg.steps
    }

    /// One optimiser step; returns its log line (without validation).
    pub fn step(&mut self) -> Result<LogEntry> {
        let t0 = Instant::now();
        let s = self.state.step;
        let mut rng = step_rng(self.cfg.seed, s as u64 + 1);
        let batch = self.train.sample(
            self.cfg.batch_demands,
            self.cfg.neg_same_demand,
            self.cfg.neg_same_object,
            &mut rng,
        )?;
        let (d, o) = self.features.gather(&batch)?;
        let y = self.module.forward_train(&d, &o, &mut rng)?;
        let loss = info_nce(&y, &batch, self.cfg.temperature)?;
        let grads = loss.backward()?;
        let lr = warmup_cosine(
            s,
            self.cfg.warmup_steps,
            self.cfg.steps,
            self.cfg.optimizer.lr,
            self.cfg.min_lr_ratio,
        );
        let grad_norm = self.opt.step(&self.params, &grads, lr)?;
        self.state.step += 1;
        self.state.elapsed_s += t0.elapsed().as_secs_f64();
        Ok(LogEntry {
            step: self.state.step,
            train_loss: loss.to_scalar::<f32>()?,
            lr,
            grad_norm,
            val_loss: None,
            elapsed_s: self.state.elapsed_s,
        })
    }

    /// Mean loss over the fixed validation batches, without dropout.
    pub fn validate(&self) -> Result<f32> {
        let mut total = 0.0;
        for b in &self.val_batches {
            let (d, o) = self.features.gather(b)?;
            let y = self.module.forward(&d, &o)?;
            total += info_nce(&y, b, self.cfg.temperature)?.to_scalar::<f32>()?;
        }
        Ok(total / self.val_batches.len() as f32)
    }

    /// Trains in `dir` until the last step, or until `stop_at` steps are done (a pause: the
    /// checkpoint is written and a later call resumes). Validates and checkpoints every
    /// `val_every` steps and at the end; the best validation weights go to `best.safetensors`.
    /// `on_step` sees each log line.
    pub fn run(
        &mut self,
        dir: &Path,
        stop_at: Option<usize>,
        on_step: &mut dyn FnMut(&LogEntry, &TrainState),
    ) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| AttributeError::Checkpoint {
            path: dir.to_owned(),
            message: e.to_string(),
        })?;
        while !self.finished() && stop_at.is_none_or(|s| self.state.step < s) {
            let mut entry = self.step()?;
            let last = self.finished();
            let checkpoint = last || entry.step % self.cfg.val_every == 0;
            if checkpoint {
                let t0 = Instant::now();
                let v = self.validate()?;
                self.state.elapsed_s += t0.elapsed().as_secs_f64();
                entry.elapsed_s = self.state.elapsed_s;
                entry.val_loss = Some(v);
                if self.state.best.is_none_or(|(_, b, _)| v < b) {
                    self.state.best = Some((entry.step, v, entry.elapsed_s));
                    self.save_best(&dir.join(BEST_FILE))?;
                }
            }
            self.state.history.push(entry.clone());
            if checkpoint {
                self.save_checkpoint(&dir.join(CHECKPOINT_FILE))?;
                self.write_log(&dir.join(LOG_FILE))?;
            }
            on_step(&entry, &self.state);
        }
        if !self.finished() {
            self.save_checkpoint(&dir.join(CHECKPOINT_FILE))?;
            self.write_log(&dir.join(LOG_FILE))?;
        }
        Ok(())
    }

    fn write_log(&self, path: &Path) -> Result<()> {
        let mut text = String::new();
        for e in &self.state.history {
            text += &to_json(e)?;
            text.push('\n');
        }
        ddn_dataset::io::write_atomic(path, text.as_bytes()).map_err(|e| {
            AttributeError::Checkpoint {
                path: path.to_owned(),
                message: e.to_string(),
            }
        })
    }

    fn metadata(&self) -> Result<HashMap<String, String>> {
        Ok(HashMap::from([
            ("model_config".to_owned(), to_json(&self.model_cfg)?),
            ("train_config".to_owned(), to_json(&self.cfg)?),
            ("fingerprint".to_owned(), self.fingerprint.clone()),
        ]))
    }

    /// Writes weights, optimiser moments and the run state to `path` (atomically).
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut tensors = BTreeMap::new();
        for (k, v) in self.params.export()? {
            tensors.insert(format!("model.{k}"), v);
        }
        for (k, v) in self.opt.export()? {
            tensors.insert(format!("opt.{k}"), v);
        }
        let mut meta = self.metadata()?;
        meta.insert(
            "state".to_owned(),
            to_json(&StoredState::from(&self.state))?,
        );
        checkpoint::save(path, FORMAT, &tensors, meta)
    }

    /// Writes the current weights alone to `path` (atomically), loadable with
    /// [`AttributeModule::load`].
    pub fn save_best(&self, path: &Path) -> Result<()> {
        let tensors = self
            .params
            .export()?
            .into_iter()
            .map(|(k, v)| (format!("model.{k}"), v))
            .collect();
        let mut meta = self.metadata()?;
        meta.insert("step".to_owned(), self.state.step.to_string());
        checkpoint::save(path, FORMAT, &tensors, meta)
    }

    /// Continues from the checkpoint at `path`. The checkpoint must come from the same model
    /// configuration, training configuration and data; otherwise the error says which differs.
    /// A damaged file (its checksum does not match) is refused.
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let checkpoint::Checkpoint {
            tensors,
            metadata: meta,
        } = checkpoint::load(path, FORMAT)?;
        let bad = |message: String| AttributeError::Checkpoint {
            path: path.to_owned(),
            message,
        };
        let ours = self.metadata()?;
        for key in ["fingerprint", "model_config", "train_config"] {
            let theirs = meta.get(key).map_or("(missing)", String::as_str);
            if theirs != ours[key] {
                return Err(bad(format!(
                    "this run folder was made with another {key}: {theirs} (now {}); resume with the same settings or use a new --out folder",
                    ours[key]
                )));
            }
        }
        let state: StoredState = serde_json::from_str(meta.get("state").map_or("", String::as_str))
            .map_err(|e| bad(format!("state metadata: {e}")))?;
        let state = TrainState::from(state);
        self.params.import("model.", &tensors)?;
        self.opt.import("opt.", &tensors, state.step)?;
        self.state = state;
        Ok(())
    }
}

impl AttributeModule {
    /// Loads a module onto `device` from a checkpoint or best-weights file written by a
    /// [`Trainer`]; a damaged file (its checksum does not match) is refused.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<AttributeModule> {
        let path = path.as_ref();
        let checkpoint::Checkpoint {
            tensors,
            metadata: meta,
        } = checkpoint::load(path, FORMAT)?;
        let cfg: AttributeConfig = serde_json::from_str(
            meta.get("model_config").map_or("", String::as_str),
        )
        .map_err(|e| AttributeError::Checkpoint {
            path: path.to_owned(),
            message: format!("model_config metadata: {e}"),
        })?;
        // The initial values are overwritten; any seed will do.
        let (module, params) =
            AttributeModule::init(&cfg, device, &mut ChaCha8Rng::seed_from_u64(0))?;
        params.import("model.", &tensors)?;
        Ok(module)
    }
}

fn to_json<T: Serialize>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| AttributeError::Mismatch(e.to_string()))
}

/// A float kept exactly in the checkpoint's JSON state: as the text of Rust's shortest
/// round-trip form (`{:?}`), parsed back with `str::parse`, which rounds correctly.
/// serde_json's default float parser does not always: it read `lr` 0.0009970132996992903
/// back as …905, so the log of a resumed run differed in the last digits from that of an
/// uninterrupted one (issue 10). Text also keeps infinities and NaN (as the one `NaN`),
/// which JSON numbers cannot hold.
#[derive(Clone, Copy, Debug)]
struct Exact<T>(T);

impl<T: std::fmt::Debug> Serialize for Exact<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&format!("{:?}", self.0))
    }
}

impl<'de, T: std::str::FromStr> Deserialize<'de> for Exact<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        text.parse()
            .map(Exact)
            .map_err(|_| serde::de::Error::custom(format!("not a number: {text:?}")))
    }
}

/// A [`LogEntry`] as the checkpoint stores it.
#[derive(Serialize, Deserialize)]
struct StoredEntry {
    step: usize,
    train_loss: Exact<f32>,
    lr: Exact<f64>,
    grad_norm: Exact<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    val_loss: Option<Exact<f32>>,
    elapsed_s: Exact<f64>,
}

/// A [`TrainState`] as the checkpoint stores it (`state` metadata).
#[derive(Serialize, Deserialize)]
struct StoredState {
    step: usize,
    history: Vec<StoredEntry>,
    best: Option<(usize, Exact<f32>, Exact<f64>)>,
    elapsed_s: Exact<f64>,
}

impl From<&TrainState> for StoredState {
    fn from(s: &TrainState) -> StoredState {
        StoredState {
            step: s.step,
            history: s
                .history
                .iter()
                .map(|e| StoredEntry {
                    step: e.step,
                    train_loss: Exact(e.train_loss),
                    lr: Exact(e.lr),
                    grad_norm: Exact(e.grad_norm),
                    val_loss: e.val_loss.map(Exact),
                    elapsed_s: Exact(e.elapsed_s),
                })
                .collect(),
            best: s.best.map(|(step, v, t)| (step, Exact(v), Exact(t))),
            elapsed_s: Exact(s.elapsed_s),
        }
    }
}

impl From<StoredState> for TrainState {
    fn from(s: StoredState) -> TrainState {
        TrainState {
            step: s.step,
            history: s
                .history
                .into_iter()
                .map(|e| LogEntry {
                    step: e.step,
                    train_loss: e.train_loss.0,
                    lr: e.lr.0,
                    grad_norm: e.grad_norm.0,
                    val_loss: e.val_loss.map(|v| v.0),
                    elapsed_s: e.elapsed_s.0,
                })
                .collect(),
            best: s.best.map(|(step, v, t)| (step, v.0, t.0)),
            elapsed_s: s.elapsed_s.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_states_keep_every_bit() {
        // Values serde_json's default parser reads back a unit in the last place off, and
        // the ones JSON numbers cannot hold.
        let odd = [
            0.0009970132996992903,
            0.0009529602122536491,
            1e-300,
            5e-5,
            f64::NAN,
            f64::INFINITY,
            -0.0,
        ];
        let state = TrainState {
            step: odd.len(),
            history: odd
                .iter()
                .enumerate()
                .map(|(i, &x)| LogEntry {
                    step: i + 1,
                    train_loss: x as f32,
                    lr: x,
                    grad_norm: if x.is_nan() { x } else { -2.0 * x },
                    val_loss: (i % 2 == 0).then_some(x as f32 * 3.0),
                    elapsed_s: x * 7.0,
                })
                .collect(),
            best: Some((3, 0.1 + 0.2, 1.0 / 3.0)),
            elapsed_s: 2.0f64.sqrt(),
        };
        let text = to_json(&StoredState::from(&state)).unwrap();
        let back = TrainState::from(serde_json::from_str::<StoredState>(&text).unwrap());
        let bits = |s: &TrainState| -> Vec<u64> {
            let mut v: Vec<u64> = s
                .history
                .iter()
                .flat_map(|e| {
                    [
                        e.step as u64,
                        u64::from(e.train_loss.to_bits()),
                        e.lr.to_bits(),
                        e.grad_norm.to_bits(),
                        e.val_loss.map_or(u64::MAX, |x| u64::from(x.to_bits())),
                        e.elapsed_s.to_bits(),
                    ]
                })
                .collect();
            let (a, b, c) = s.best.unwrap();
            v.extend([
                a as u64,
                u64::from(b.to_bits()),
                c.to_bits(),
                s.elapsed_s.to_bits(),
                s.step as u64,
            ]);
            v
        };
        assert_eq!(bits(&state), bits(&back));
        let e = serde_json::from_str::<StoredState>(&text.replacen(
            "\"step\":1,\"train_loss\":\"",
            "\"step\":1,\"train_loss\":\"x",
            1,
        ))
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(e.contains("not a number"), "{e}");
    }
}
