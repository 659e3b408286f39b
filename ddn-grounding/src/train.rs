//! Training the front end: AdamW with warm-up and cosine decay over frames resized once to
//! the network's input, batches drawn from a seeded stream per step, atomic checkpoints with
//! the optimiser's moments and the log, and bit-exact resume.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;
use ddn_attribute::nn::{AdamW, AdamWConfig, Params, checkpoint, warmup_cosine};
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::depth::DepthGrid;
use crate::error::{GroundingError, Result};
use crate::front_end::{FrontEnd, FrontEndConfig};
use crate::image::RgbImage;
use crate::loss::{GridTargets, LossWeights, Target, grid_targets, losses};
use crate::refine::{REFINER_FILE, load_refiner};

/// The checkpoint format of a perception run.
pub const FORMAT: &str = "ddn-perception/2";

/// How the front end is trained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerceptionTrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Frames per batch.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup: usize,
    /// Seed of the weights and the batches.
    pub seed: u64,
}

impl Default for PerceptionTrainConfig {
    fn default() -> Self {
        PerceptionTrainConfig {
            steps: 1700,
            batch: 32,
            lr: 4e-3,
            warmup: 50,
            seed: 2023,
        }
    }
}

impl PerceptionTrainConfig {
    /// Checks every setting, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = GroundingError::invalid;
        check_schedule(
            ["steps", "batch", "lr"],
            self.steps,
            (self.batch, 1024, "1..=1024 frames"),
            self.lr,
        )?;
        if self.warmup >= self.steps {
            return bad(
                "warmup",
                self.warmup.to_string(),
                "fewer warm-up steps than steps",
            );
        }
        Ok(())
    }
}

/// Checks a trainer's steps (1..=1000000), batch (1..=`batch.1`, described by `batch.2`)
/// and peak learning rate (in (0, 1]), naming the first bad one by its name in `names`.
pub(crate) fn check_schedule(
    names: [&'static str; 3],
    steps: usize,
    batch: (usize, usize, &'static str),
    lr: f64,
) -> Result<()> {
    let bad = GroundingError::invalid;
    if !(1..=1_000_000).contains(&steps) {
        return bad(names[0], steps.to_string(), "1..=1000000");
    }
    if !(1..=batch.1).contains(&batch.0) {
        return bad(names[1], batch.0.to_string(), batch.2);
    }
    if !(lr.is_finite() && lr > 0.0 && lr <= 1.0) {
        return bad(names[2], lr.to_string(), "a learning rate in (0, 1]");
    }
    Ok(())
}

/// One logged step: the loss parts and the learning rate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerceptionLogEntry {
    /// 1-based step.
    pub step: usize,
    /// The weighted total.
    pub total: f32,
    /// Focal heatmap loss.
    pub heat: f32,
    /// GIoU box loss.
    pub boxes: f32,
    /// Embedding InfoNCE.
    pub embedding: f32,
    /// Learning rate.
    pub lr: f32,
    /// Depth loss (0 without the depth head; absent from older logs).
    #[serde(default)]
    pub depth: f32,
}

impl PerceptionLogEntry {
    fn bits(&self) -> (usize, Vec<u32>) {
        (
            self.step,
            [
                self.total,
                self.heat,
                self.boxes,
                self.embedding,
                self.lr,
                self.depth,
            ]
            .map(f32::to_bits)
            .to_vec(),
        )
    }

    /// From [`PerceptionLogEntry::bits`]: five values in logs written before the depth
    /// head, six since.
    fn from_bits((step, b): (usize, Vec<u32>)) -> PerceptionLogEntry {
        let v = |i: usize| b.get(i).copied().map_or(0.0, f32::from_bits);
        PerceptionLogEntry {
            step,
            total: v(0),
            heat: v(1),
            boxes: v(2),
            embedding: v(3),
            lr: v(4),
            depth: v(5),
        }
    }
}

/// Training frames: images resized to the input once, and their grid targets.
#[derive(Clone, Debug)]
pub struct TrainingSet {
    images: Vec<RgbImage>,
    targets: Vec<GridTargets>,
    fingerprint: String,
}

impl TrainingSet {
    /// Builds the set from frames and their objects (boxes in each frame's own pixels).
    /// `fingerprint` names the data (which frames, which phrases) for resume checks.
    pub fn new(
        cfg: &FrontEndConfig,
        frames: &[(RgbImage, Vec<Target>)],
        fingerprint: String,
    ) -> Result<TrainingSet> {
        if frames.is_empty() {
            return Err(GroundingError::Image(
                "a training set needs at least one frame".into(),
            ));
        }
        let s = cfg.input as u32;
        let mut images = Vec::with_capacity(frames.len());
        let mut targets = Vec::with_capacity(frames.len());
        for (img, objects) in frames {
            targets.push(grid_targets(
                cfg,
                img.width() as f32,
                img.height() as f32,
                objects,
            ));
            images.push(img.resize(s, s)?);
        }
        Ok(TrainingSet {
            images,
            targets,
            fingerprint,
        })
    }

    /// The same set with each frame's depth (in frame order) as the depth head's target,
    /// pooled to the coarse grid of `cfg`; the fingerprint notes it. A count or a grid that
    /// does not fit is an error naming it.
    pub fn with_depth(mut self, cfg: &FrontEndConfig, depth: &[DepthGrid]) -> Result<Self> {
        if depth.len() != self.images.len() {
            return Err(GroundingError::Image(format!(
                "{} depth grids for {} training frames",
                depth.len(),
                self.images.len()
            )));
        }
        let g = cfg.coarse_grid();
        for (t, d) in self.targets.iter_mut().zip(depth) {
            t.depth = Some(d.pooled(g)?.log_depth);
        }
        self.fingerprint.push_str("+depth");
        Ok(self)
    }

    /// Frames in the set.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// Whether it has none (never: [`TrainingSet::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }
}

/// The trainer of a front end.
pub struct PerceptionTrainer {
    fe: FrontEnd,
    params: Params,
    opt: AdamW,
    cfg: PerceptionTrainConfig,
    weights: LossWeights,
    data: TrainingSet,
    phrases: Tensor,
    step: usize,
    log: Vec<PerceptionLogEntry>,
}

impl PerceptionTrainer {
    /// A trainer of a new front end (weights from `ChaCha8Rng::seed_from_u64(seed)`) on
    /// `data`, against `phrases`, the (types, dim) L2-normalised type-phrase embeddings.
    pub fn new(
        model: &FrontEndConfig,
        cfg: PerceptionTrainConfig,
        data: TrainingSet,
        phrases: Tensor,
    ) -> Result<PerceptionTrainer> {
        cfg.validate()?;
        let device = phrases.device().clone();
        let (fe, params) =
            FrontEnd::init(model, &device, &mut ChaCha8Rng::seed_from_u64(cfg.seed))?;
        let opt = AdamW::new(
            AdamWConfig {
                lr: cfg.lr,
                ..AdamWConfig::default()
            },
            &params,
        )?;
        Ok(PerceptionTrainer {
            fe,
            params,
            opt,
            cfg,
            weights: LossWeights::default(),
            data,
            phrases,
            step: 0,
            log: Vec::new(),
        })
    }

    /// The front end being trained.
    pub fn front_end(&self) -> &FrontEnd {
        &self.fe
    }

    /// Its variables.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Steps taken.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// Whether every step is taken.
    pub fn finished(&self) -> bool {
        self.step >= self.cfg.steps
    }

    /// The log so far.
    pub fn log(&self) -> &[PerceptionLogEntry] {
        &self.log
    }

    /// One step. Step s draws its batch, and which of its frames are mirrored left to
    /// right (half of them, on average), from `ChaCha8Rng::seed_from_u64(seed)` on stream
    /// s + 1, so a resumed run takes the same steps as one never stopped.
    pub fn step(&mut self) -> Result<PerceptionLogEntry> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(self.step as u64 + 1);
        let mut order: Vec<usize> = (0..self.data.len()).collect();
        order.shuffle(&mut rng);
        order.truncate(self.cfg.batch.min(self.data.len()));
        let mut images = Vec::with_capacity(order.len());
        let mut targets = Vec::with_capacity(order.len());
        for &i in &order {
            if rng.random_bool(0.5) {
                images.push(self.data.images[i].mirrored());
                targets.push(self.data.targets[i].mirrored(self.fe.config()));
            } else {
                images.push(self.data.images[i].clone());
                targets.push(self.data.targets[i].clone());
            }
        }
        let heads = self.fe.forward(&self.fe.input_tensor(&images)?)?;
        let l = losses(&self.fe, &heads, &targets, &self.phrases, &self.weights)?;
        let lr = warmup_cosine(
            self.step,
            self.cfg.warmup,
            self.cfg.steps,
            self.cfg.lr,
            0.05,
        );
        let grads = l.total.backward()?;
        self.opt.step(&self.params, &grads, lr)?;
        self.step += 1;
        let e = PerceptionLogEntry {
            step: self.step,
            total: l.total.to_scalar()?,
            heat: l.heat,
            boxes: l.boxes,
            embedding: l.embedding,
            lr: lr as f32,
            depth: l.depth,
        };
        self.log.push(e);
        Ok(e)
    }

    fn metadata(&self) -> Result<HashMap<String, String>> {
        trainer_identity(self.fe.config(), &self.cfg, &self.data.fingerprint)
    }

    /// Writes weights, moments, settings and the log to `path`, atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let log: Vec<_> = self.log.iter().map(PerceptionLogEntry::bits).collect();
        let at = (&self.params, &self.opt, self.step);
        save_with_log(path, FORMAT, at, self.metadata()?, &log)
    }

    /// Resumes from a checkpoint written by [`PerceptionTrainer::save_checkpoint`] with the
    /// same settings and data; anything else is refused naming what differs.
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let id = self.metadata()?;
        let (step, log, _) = resume_with_log::<Vec<(usize, Vec<u32>)>>(
            path,
            FORMAT,
            &id,
            &self.params,
            &mut self.opt,
        )?;
        self.step = step;
        self.log = log.into_iter().map(PerceptionLogEntry::from_bits).collect();
        Ok(())
    }
}

pub(crate) fn to_json<T: Serialize + ?Sized>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| GroundingError::Checkpoint(e.to_string()))
}

/// A trainer's identity entries: its model's and training's settings (as JSON) and its
/// data's fingerprint, which a resumed run must match.
pub(crate) fn trainer_identity(
    model: &impl Serialize,
    training: &impl Serialize,
    fingerprint: &str,
) -> Result<HashMap<String, String>> {
    Ok(HashMap::from([
        ("model_config".to_owned(), to_json(model)?),
        ("train_config".to_owned(), to_json(training)?),
        ("fingerprint".to_owned(), fingerprint.to_owned()),
    ]))
}

/// Writes a trainer's checkpoint atomically ([`checkpoint::save_training`]): its variables,
/// optimiser and step (`at`), its identity `meta`, and its `log` as JSON under `log`.
pub(crate) fn save_with_log<L: Serialize + ?Sized>(
    path: &Path,
    format: &str,
    at: (&Params, &AdamW, usize),
    mut meta: HashMap<String, String>,
    log: &L,
) -> Result<()> {
    meta.insert("log".into(), to_json(log)?);
    let (params, opt, step) = at;
    Ok(checkpoint::save_training(
        path, format, params, opt, step, meta,
    )?)
}

/// Reads back a checkpoint of [`save_with_log`] whose identity entries equal `identity`
/// ([`checkpoint::resume_training`]): the step, the log and all the metadata.
pub(crate) fn resume_with_log<L: serde::de::DeserializeOwned>(
    path: &Path,
    format: &str,
    identity: &HashMap<String, String>,
    params: &Params,
    opt: &mut AdamW,
) -> Result<(usize, L, HashMap<String, String>)> {
    let (step, meta) = checkpoint::resume_training(path, format, identity, params, opt)?;
    let log = checkpoint::metadata_value(path, &meta, "log")?;
    Ok((step, log, meta))
}

/// The box refiner's file beside a front end's checkpoint `path` ([`REFINER_FILE`] in
/// the same folder).
pub fn refiner_path(path: &Path) -> std::path::PathBuf {
    path.with_file_name(REFINER_FILE)
}

/// The files a trained front end is read from: its checkpoint, and the box refiner beside
/// it when the run trained one. What a consumer's fingerprint of the perception stage
/// must cover.
pub fn front_end_files(path: &Path) -> Vec<std::path::PathBuf> {
    let r = refiner_path(path);
    if r.exists() {
        vec![path.to_owned(), r]
    } else {
        vec![path.to_owned()]
    }
}

/// Loads the trained front end of a checkpoint written by
/// [`PerceptionTrainer::save_checkpoint`], with the box refiner of the same run folder
/// attached when there is one ([`refiner_path`]); a damaged file, another format, a
/// missing model configuration or a refiner whose training is unfinished is an error
/// naming the file.
pub fn load_front_end(path: &Path, device: &candle_core::Device) -> Result<FrontEnd> {
    let fe = load_front_end_alone(path, device)?;
    let r = refiner_path(path);
    Ok(if r.exists() {
        fe.with_refiner(Some(load_refiner(&r, device)?))
    } else {
        fe
    })
}

/// [`load_front_end`] without the refiner beside it, if any: the front end as its own
/// training left it.
pub fn load_front_end_alone(path: &Path, device: &candle_core::Device) -> Result<FrontEnd> {
    let ck = checkpoint::load(path, FORMAT)?;
    let cfg: FrontEndConfig = ck
        .metadata
        .get("model_config")
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| {
            GroundingError::Checkpoint(format!(
                "{}: no readable model_config metadata",
                path.display()
            ))
        })?;
    let (fe, params) = FrontEnd::init(&cfg, device, &mut ChaCha8Rng::seed_from_u64(0))?;
    params.import("model.", &ck.tensors)?;
    Ok(fe)
}

/// [`load_front_end`] for a consumer that needs embeddings of dimension `dim` (its text
/// encoder's) and `k` proposals a frame: a checkpoint for another D or k is refused, naming
/// the file, what it holds and what was expected.
pub fn load_front_end_for(
    path: &Path,
    device: &candle_core::Device,
    dim: usize,
    k: usize,
) -> Result<FrontEnd> {
    let fe = load_front_end(path, device)?;
    let c = fe.config();
    if c.dim != dim || c.k != k {
        return Err(GroundingError::Checkpoint(format!(
            "{}: a front end of {}-d embeddings and k = {}, but {dim}-d embeddings and k = {k} are expected; train one for this text encoder (ddn train perception)",
            path.display(),
            c.dim,
            c.k
        )));
    }
    Ok(fe)
}
