//! `ddn train perception`: the learned front end, trained on labelled frames of training
//! houses, checkpointed and resumable, then scored on test houses.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use clap::builder::RangedU64ValueParser;
use ddn_attribute::eval::EvalDemand;
use ddn_attribute::{
    AttributeData, AttributeModule, BEST_FILE, CachedTextEncoder, EmbeddingCache, TextEncoder,
    TextObjectEncoder,
};
use ddn_dataset::ObjectType;
use ddn_dataset::hash::{FNV_OFFSET, fnv64_words};
use ddn_dataset::io::{DirLock, check_identity};
use ddn_grounding::depth::depth_scores;
use ddn_grounding::eval::{GroundTruth, PerceptionScores, miss_reasons, nearest_type, score};
use ddn_grounding::loss::Target;
use ddn_grounding::refine::{
    REFINER_FILE, RefinerConfig, RefinerFrame, RefinerSet, RefinerTrainConfig, RefinerTrainer,
};
use ddn_grounding::train::{PerceptionTrainConfig, PerceptionTrainer, TrainingSet};
use ddn_grounding::transfer::{TransferScore, score_transfer, transfer_queries};
use ddn_grounding::{DepthGrid, FrontEndConfig, Perception, RgbImage};
use ddn_policy::eval::HouseSet;
use ddn_policy::frames::{FrameConfig, LabelledFrame, sample_frames};
use ddn_sim_bridge::{CameraConfig, GeneratorConfig, HouseSplit};
use rand::SeedableRng;
use serde_json::json;

use crate::args::{DatasetArg, bar, holder, write_atomic};

/// The checkpoint of a perception run folder.
const CHECKPOINT: &str = "checkpoint.safetensors";

#[derive(Debug, Args)]
pub struct PerceptionArgs {
    /// The run folder (run.json, checkpoint.safetensors, log.jsonl, eval.json, loss.png,
    /// examples/). Rerunning with the same settings resumes.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Training frames, drawn at random reachable poses of training houses (1..=50000).
    #[arg(long, default_value_t = 3000, value_parser = RangedU64ValueParser::<usize>::new().range(1..=50_000))]
    frames: usize,
    /// Optimiser steps (1..=1000000).
    #[arg(long, default_value_t = PerceptionTrainConfig::default().steps, value_parser = RangedU64ValueParser::<usize>::new().range(1..=1_000_000))]
    steps: usize,
    /// Frames per batch (1..=1024).
    #[arg(long, default_value_t = PerceptionTrainConfig::default().batch, value_parser = RangedU64ValueParser::<usize>::new().range(1..=1024))]
    batch: usize,
    /// Seed of the frames, the weights and the batches.
    #[arg(long, default_value_t = 2023)]
    seed: u64,
    /// Peak learning rate (AdamW, warm-up then cosine decay), a number in (0, 1].
    #[arg(long, default_value_t = PerceptionTrainConfig::default().lr, value_parser = crate::train_cmd::parse_lr)]
    lr: f64,
    /// Training houses to draw frames from (1..=5000).
    #[arg(long, default_value_t = 200, value_parser = RangedU64ValueParser::<u64>::new().range(1..=5000))]
    houses: u64,
    /// Which houses the scores come from: `test` for reported figures, `val` (validation
    /// houses, seeds 1000000+) for making choices.
    #[arg(long, value_enum, default_value_t = EvalSplit::Test)]
    eval_split: EvalSplit,
    /// Frames to score (1..=20000).
    #[arg(long, default_value_t = 500, value_parser = RangedU64ValueParser::<usize>::new().range(1..=20_000))]
    eval_frames: usize,
    /// Frame size of the camera, square (16..=1024); frames are resized to the network's
    /// `--input` × `--input`.
    #[arg(long, default_value_t = 300, value_parser = RangedU64ValueParser::<u32>::new().range(crate::eval_cmd::SIZES))]
    size: u32,
    /// The network's square input, pixels (a multiple of 16 in 16..=1024). A finer input
    /// localises small boxes better and costs about its area in compute.
    #[arg(long, default_value_t = 128, value_parser = parse_input)]
    input: usize,
    /// A skip from the stem (stride 2) to the box heads through a 2 × 2 convolution of
    /// stride 2 (`FrontEndConfig::stem_skip`): on validation houses, over two seeds, it raised box
    /// recall@16 of objects under 400 px by 0.021 and 0.027 (large objects +0.006 and
    /// −0.007) at 8–11% more training time. `--stem-skip false` trains the front end
    /// without it.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    stem_skip: bool,
    /// Steps of the box refiner trained after the front end (`ddn_grounding::refine`: each
    /// proposal cropped out of the full frame at twice its size and its box regressed
    /// again); 0 trains none. The run folder keeps it as refiner.safetensors, and every
    /// consumer of the front end loads it with the checkpoint.
    #[arg(long, default_value_t = RefinerTrainConfig::default().steps, value_parser = RangedU64ValueParser::<usize>::new().range(0..=1_000_000))]
    refine_steps: usize,
    /// The text encoder's folder, for the type phrases the embeddings are trained against.
    /// A sentence-transformers BERT folder (the default all-MiniLM-L6-v2) or a Hugging
    /// Face CLIP folder (config.json with text_config, model.safetensors, tokenizer.json).
    #[arg(long, value_name = "DIR", default_value = ddn_attribute::DEFAULT_MODEL_DIR)]
    model: PathBuf,
    /// Pause after this many steps; the run resumes when the command is run again.
    #[arg(long, value_name = "STEP", value_parser = RangedU64ValueParser::<usize>::new().range(1..=1_000_000))]
    stop_at: Option<usize>,
    /// The attribute run (from `ddn train attribute`, on the same dataset) whose module
    /// ranks proposals for the language → vision transfer measurement; without it, one is
    /// trained with the quick defaults into OUT/attribute and reused on a rerun.
    #[arg(long, value_name = "DIR")]
    attribute: Option<PathBuf>,
    #[command(flatten)]
    dataset: DatasetArg,
}

impl PerceptionArgs {
    /// The command's defaults into `out` (what `ddn train policy` builds when it is given
    /// no perception run).
    pub fn defaults(
        out: PathBuf,
        dataset: DatasetArg,
        model: PathBuf,
        attribute: Option<PathBuf>,
    ) -> PerceptionArgs {
        PerceptionArgs {
            out,
            frames: 3000,
            steps: PerceptionTrainConfig::default().steps,
            batch: PerceptionTrainConfig::default().batch,
            seed: 2023,
            lr: PerceptionTrainConfig::default().lr,
            houses: 200,
            eval_split: EvalSplit::Test,
            eval_frames: 500,
            size: 300,
            input: 128,
            stem_skip: true,
            refine_steps: RefinerTrainConfig::default().steps,
            model,
            stop_at: None,
            attribute,
            dataset,
        }
    }
}

/// Which houses a perception run is scored on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalSplit {
    /// Validation houses: for choices.
    Val,
    /// Test houses: for the reported figures.
    Test,
}

/// A frame with its training targets.
type TrainFrame = (RgbImage, Vec<Target>);

/// Frames with their objects as training targets.
fn training_frames(frames: &[LabelledFrame]) -> Vec<TrainFrame> {
    frames
        .iter()
        .map(|f| {
            let targets = f
                .objects
                .iter()
                .map(|o| Target {
                    bbox: o.bbox,
                    type_index: o.object_type.index(),
                })
                .collect();
            (f.image.clone(), targets)
        })
        .collect()
}

/// The objects of each frame as the scorer wants them.
fn ground_truth(frames: &[LabelledFrame]) -> Vec<Vec<GroundTruth>> {
    frames
        .iter()
        .map(|f| {
            f.objects
                .iter()
                .map(|o| GroundTruth {
                    bbox: o.bbox,
                    type_index: o.object_type.index(),
                    pixels: o.pixels,
                })
                .collect()
        })
        .collect()
}

fn houses(split: HouseSplit, n: u64) -> Result<HouseSet> {
    HouseSet::generate((0..n).map(|i| split.seed(i)), &GeneratorConfig::default())
        .context("cannot build the houses")
}

pub fn perception(args: PerceptionArgs) -> Result<()> {
    let t0 = Instant::now();
    let device = candle_core::Device::Cpu;
    let encoder = crate::text_model::TextModel::load(&args.model, &device)
        .context("cannot load the text encoder")?;
    // The crop head embeds in the text encoder's space (384 for MiniLM, 512 for CLIP).
    let model = FrontEndConfig {
        input: args.input,
        stem_skip: args.stem_skip,
        ..FrontEndConfig::new(ddn_attribute::TextEncoder::dim(&encoder))
    };
    let train_cfg = PerceptionTrainConfig {
        steps: args.steps,
        batch: args.batch,
        seed: args.seed,
        lr: args.lr,
        warmup: PerceptionTrainConfig::default().warmup.min(args.steps / 10),
    };
    train_cfg.validate()?;
    // The refiner's sizes and training, when one is trained.
    let refine = (args.refine_steps > 0).then(|| {
        let training = RefinerTrainConfig {
            steps: args.refine_steps,
            seed: args.seed,
            ..RefinerTrainConfig::default()
        };
        (RefinerConfig::default(), training)
    });
    if let Some((_, r)) = &refine {
        r.validate()?;
    }
    let camera = CameraConfig::with_size(args.size, args.size);
    let mut frame_cfg = FrameConfig::new(HouseSplit::Train);
    frame_cfg.camera = camera;
    frame_cfg.houses = args.houses;
    frame_cfg.seed = args.seed;
    // The depth targets pool onto the front end's stride-8 grid (32 cells for the
    // default 128-pixel input's 16).
    frame_cfg.depth_cells = ddn_policy::frames::depth_cells_for(model.coarse_grid());
    if let Some(d) = &args.attribute {
        attribute_config(d, &args.dataset)?;
    }
    let out = &args.out;
    let _lock = DirLock::acquire(out, &holder())?;
    // The dataset and the attribute run only feed the transfer measurement, which a rerun
    // of a finished run recomputes (eval.json names both): they are not part of the
    // identity, so one trained front end can be measured against several attribute runs.
    let mut identity = json!({
        "command": "train perception",
        "ddn_version": env!("CARGO_PKG_VERSION"),
        "frames": args.frames,
        "frame_config": frame_cfg,
        "model": model,
        "training": train_cfg,
        "text_encoder": encoder.id(),
        "eval_frames": args.eval_frames,
        "eval_split": args.eval_split,
    });
    // A run without a refiner has no key for it, as before the refiner existed.
    if let (Some((model, training)), Some(m)) = (&refine, identity.as_object_mut()) {
        m.insert(
            "refiner".into(),
            json!({"model": model, "training": training}),
        );
    }
    check_identity(out, &identity)?;
    // The 109 type phrases ("arm chair"), embedded once by the frozen text encoder.
    let phrases: Vec<String> = ObjectType::ALL.iter().map(|t| t.phrase()).collect();
    let refs: Vec<&str> = phrases.iter().map(String::as_str).collect();
    let table = encoder.encode(&refs)?;
    let flat: Vec<f32> = table.iter().flatten().copied().collect();
    let phrase_tensor = candle_core::Tensor::from_vec(flat, (table.len(), encoder.dim()), &device)?;

    let pb = bar(args.frames as u64, "frames");
    let train_houses = houses(HouseSplit::Train, args.houses)?;
    let frames = sample_frames(&train_houses, &frame_cfg, args.frames)?;
    pb.finish_and_clear();
    drop(train_houses);
    let train = training_frames(&frames);
    let objects: usize = train.iter().map(|t| t.1.len()).sum();
    let fingerprint = {
        let mut h = FNV_OFFSET;
        for f in &frames {
            h = fnv64_words(h, f.image.as_bytes());
        }
        format!("{h:016x}/{}", encoder.id())
    };
    let depth: Vec<DepthGrid> = frames.iter().map(|f| f.depth.clone()).collect();
    drop(frames);
    let data = TrainingSet::new(&model, &train, fingerprint.clone())?.with_depth(&model, &depth)?;
    drop(depth);
    // The refiner crops the frames at their own resolution after the front end is trained.
    let train = if refine.is_some() { train } else { Vec::new() };
    note!(
        "{} training frames ({objects} objects of >= {} px) ready in {:.1} s",
        data.len(),
        frame_cfg.min_pixels,
        t0.elapsed().as_secs_f64()
    );
    let mut trainer = PerceptionTrainer::new(&model, train_cfg.clone(), data, phrase_tensor)?;
    let ckpt = out.join(CHECKPOINT);
    if ckpt.exists() {
        trainer.resume(&ckpt)?;
        note!(
            "resuming {} at step {}",
            out.display(),
            trainer.steps_done()
        );
    }
    let pb = bar(train_cfg.steps as u64, "training");
    pb.set_position(trainer.steps_done() as u64);
    let t_train = Instant::now();
    let first = trainer.steps_done();
    while !trainer.finished() && args.stop_at.is_none_or(|s| trainer.steps_done() < s) {
        let e = trainer.step()?;
        pb.set_position(e.step as u64);
        pb.set_message(format!("loss {:.3}", e.total));
        if e.step % 100 == 0 {
            save(&trainer, out)?;
        }
    }
    save(&trainer, out)?;
    pb.finish_and_clear();
    let trained = trainer.steps_done() - first;
    if trained > 0 {
        let s = t_train.elapsed().as_secs_f64();
        note!(
            "trained {trained} steps in {s:.1} s ({:.1} frames/s)",
            (trained * train_cfg.batch) as f64 / s
        );
    }
    if !trainer.finished() {
        note!(
            "paused at step {} of {}; run the same command to resume",
            trainer.steps_done(),
            train_cfg.steps
        );
        return Ok(());
    }
    crate::plots::perception_curves(&out.join("loss.png"), trainer.log())?;
    let refiner = match &refine {
        Some(r) => {
            let done = train_refiner(&trainer, &train, &fingerprint, r, args.stop_at, out)?;
            match done {
                Some(refiner) => Some(refiner),
                None => return Ok(()),
            }
        }
        None => None,
    };
    drop(train);

    // Scores on 50 houses of the chosen split (test figures are never used for a choice).
    let t_eval = Instant::now();
    let mut test_cfg = frame_cfg;
    test_cfg.split = match args.eval_split {
        EvalSplit::Val => HouseSplit::Val,
        EvalSplit::Test => HouseSplit::Test,
    };
    test_cfg.houses = 50;
    let test_houses = houses(test_cfg.split, test_cfg.houses)?;
    let test = sample_frames(&test_houses, &test_cfg, args.eval_frames)?;
    let plain = trainer.front_end().clone();
    let fe = &plain.clone().with_refiner(refiner);
    // The same heads decoded with no limit on the proposals' number (`kept`), and with no
    // score floor or suppression either (`open`): where the misses are lost.
    let decoding = |min_score: f32, nms_iou: f32| FrontEndConfig {
        k: MISS_K,
        min_score,
        nms_iou,
        ..fe.config().clone()
    };
    let unlimited = fe
        .clone()
        .with_decoding(decoding(fe.config().min_score, fe.config().nms_iou));
    let open = fe.clone().with_decoding(decoding(0.0, 1.0));
    let (mut kept, mut peaks) = (Vec::new(), Vec::new());
    // One forward pass a chunk gives the learned proposals and the segmentation-proposal
    // upper bound (privileged: the true boxes, embedded by the same head).
    let mut percepts = Vec::with_capacity(test.len());
    let mut seg = Vec::with_capacity(test.len());
    let mut depth_pred = Vec::with_capacity(test.len());
    let mut unrefined = Vec::new();
    for chunk in test.chunks(32) {
        let images: Vec<RgbImage> = chunk.iter().map(|f| f.image.clone()).collect();
        let boxes: Vec<Vec<ddn_metrics::BBox>> = chunk
            .iter()
            .map(|f| f.objects.iter().map(|o| o.bbox).collect())
            .collect();
        let heads = fe.infer(&fe.input_tensor(&images)?)?;
        percepts.extend(fe.percepts(&heads, &images)?);
        kept.extend(unlimited.percepts(&heads, &images)?);
        peaks.extend(open.percepts(&heads, &images)?);
        seg.extend(fe.box_percepts(&heads, &images, &boxes)?);
        if fe.refiner().is_some() {
            unrefined.extend(plain.percepts(&heads, &images)?);
        }
        depth_pred.extend(fe.depth_grids(&heads)?.unwrap_or_default());
    }
    // The depth head against the renderer's depth on the same grid.
    let depth = if depth_pred.is_empty() {
        None
    } else {
        let truth = test
            .iter()
            .map(|f| f.depth.pooled(model.coarse_grid()))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Some(depth_scores(&depth_pred, &truth)?)
    };
    let truths = ground_truth(&test);
    let scores = score(&percepts, &truths, &table, fe.k());
    let misses = miss_reasons(
        &percepts,
        &kept,
        &peaks,
        &truths,
        fe.k(),
        fe.config().min_score,
    );
    // Every true box is a proposal: k is the most objects a frame has.
    let most = truths.iter().map(Vec::len).max().unwrap_or(0).max(1);
    let seg_scores = score(&seg, &truths, &table, most);
    let perceive_s = t_eval.elapsed().as_secs_f64();
    print_scores(&scores, &seg_scores, split_name(args.eval_split));
    // The same front end's boxes before the refiner: what it adds.
    let before = (!unrefined.is_empty()).then(|| score(&unrefined, &truths, &table, fe.k()));
    if let Some(b) = &before {
        let f = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.3}"));
        let bins: Vec<String> = b
            .bins
            .iter()
            .zip(&scores.bins)
            .map(|(b, a)| {
                format!(
                    "{} {} -> {}",
                    b.bin,
                    f(b.box_recall_at_k),
                    f(a.box_recall_at_k)
                )
            })
            .collect();
        out!(
            "box refiner: box recall@{} before -> after: {}; precision {} -> {}",
            fe.k(),
            bins.join(", "),
            f(b.box_precision_at_k),
            f(scores.box_precision_at_k)
        );
    }
    let m = &misses;
    out!(
        "objects of >= {} px missed by the top {}: {} of {}; no peak {}, a loose box (IoU 0.3-0.5) {}, under the score floor {}, suppressed {}, beyond the top {} {}",
        ddn_grounding::eval::LARGE_PX,
        fe.k(),
        m.missed,
        m.objects,
        m.no_peak,
        m.loose_box,
        m.below_min_score,
        m.suppressed,
        fe.k(),
        m.beyond_k
    );
    if let Some(d) = &depth {
        out!(
            "depth on the {0} × {0} grid: mean |log error| {1:.3} (a factor {2:.2}), within 25% in {3:.1}% of {4} cells",
            model.coarse_grid(),
            d.log_l1,
            d.log_l1.exp(),
            100.0 * d.delta1,
            d.cells
        );
    }

    // Language → vision: the attribute module ranks the proposals of frames in view of a
    // satisfying object.
    let t_transfer = Instant::now();
    let attribute_dir = match &args.attribute {
        Some(d) => d.clone(),
        None => {
            let d = out.join("attribute");
            if !d.join("eval.json").exists() {
                note!(
                    "training the attribute module for the transfer measurement into {}",
                    d.display()
                );
                crate::train_cmd::attribute(crate::train_cmd::AttributeArgs::quick(
                    args.dataset.clone(),
                    d.clone(),
                    args.model.clone(),
                ))?;
            }
            d
        }
    };
    let (module, demands) = attribute_run(&attribute_dir, &args.dataset, &encoder, &device)?;
    // Validation houses pair with attribute-val demands (for choices); test houses with
    // the attribute-test demands and the unseen instructions (for the reported figures).
    let sets: Vec<(&str, &Vec<EvalDemand>)> = match args.eval_split {
        EvalSplit::Val => vec![("attribute_val", &demands.validation)],
        EvalSplit::Test => vec![
            ("attribute_test", &demands.test),
            ("unseen_instructions", &demands.unseen),
        ],
    };
    let mut all = Vec::new();
    let mut per_set = serde_json::Map::new();
    for (i, (name, set)) in sets.iter().enumerate() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
        rng.set_stream(1000 + i as u64);
        let q = transfer_queries(&percepts, &truths, set, fe.k(), &mut rng);
        let t = score_transfer(&module, encoder.dim(), &q, &device)?;
        per_set.insert((*name).to_owned(), serde_json::to_value(&t)?);
        all.extend(q);
    }
    let pooled = score_transfer(&module, encoder.dim(), &all, &device)?;
    let transfer_s = t_transfer.elapsed().as_secs_f64();
    print_transfer(&pooled, &per_set);
    let mut transfer = serde_json::to_value(&pooled)?;
    if let Some(m) = transfer.as_object_mut() {
        m.extend(per_set);
        m.insert(
            "attribute_run".into(),
            json!(attribute_dir.display().to_string()),
        );
    }
    let mut doc = serde_json::to_value(&scores)?;
    if let Some(m) = doc.as_object_mut() {
        m.insert("split".into(), json!(split_name(args.eval_split)));
        m.insert("dataset".into(), json!(args.dataset.describe()));
        m.insert(
            "segmentation_upper_bound*".into(),
            serde_json::to_value(&seg_scores)?,
        );
        m.insert("transfer".into(), transfer);
        m.insert("large_misses".into(), serde_json::to_value(&misses)?);
        if let Some(b) = &before {
            m.insert("without_refiner".into(), serde_json::to_value(b)?);
        }
        if let Some(d) = &depth {
            m.insert("depth".into(), serde_json::to_value(d)?);
        }
    }
    write_atomic(&out.join("eval.json"), &serde_json::to_string_pretty(&doc)?)?;
    examples(&out.join("examples"), &test, &percepts, &table)?;
    note!(
        "perceived and scored {} frames in {perceive_s:.1} s, transfer in {transfer_s:.1} s; whole command {:.1} s; wrote {}",
        test.len(),
        t0.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

/// Trains (or resumes) the box refiner on the front end's proposals over the training
/// frames; `None` when paused at `stop_at` (the refiner's steps count after the front
/// end's), the trained refiner otherwise.
fn train_refiner(
    trainer: &PerceptionTrainer,
    frames: &[TrainFrame],
    fingerprint: &str,
    (model, cfg): &(RefinerConfig, RefinerTrainConfig),
    stop_at: Option<usize>,
    out: &Path,
) -> Result<Option<ddn_grounding::refine::BoxRefiner>> {
    let t0 = Instant::now();
    // The examples depend on the frames and the trained front end's weights.
    let weights = crate::policy_cmd::fingerprint_params(trainer.params())?;
    let examples = format!("{fingerprint}/front-end {weights}");
    let path = out.join(REFINER_FILE);
    if path.exists() {
        let device = candle_core::Device::Cpu;
        if let Some((refiner, log)) =
            ddn_grounding::refine::load_finished(&path, model, cfg, &examples, &device)?
        {
            note!(
                "the box refiner is trained ({} steps; {})",
                cfg.steps,
                path.display()
            );
            crate::plots::refiner_curve(&out.join("refiner.png"), &log)?;
            return Ok(Some(refiner));
        }
    }
    let fe = trainer.front_end().frozen()?;
    let mut proposals = Vec::with_capacity(frames.len());
    for chunk in frames.chunks(32) {
        let images: Vec<RgbImage> = chunk.iter().map(|f| f.0.clone()).collect();
        for p in fe.perceive_batch(&images)? {
            proposals.push(p.proposals.into_iter().map(|q| q.bbox).collect::<Vec<_>>());
        }
    }
    let refiner_frames: Vec<RefinerFrame<'_>> = frames
        .iter()
        .zip(proposals)
        .map(|((image, targets), proposals)| RefinerFrame {
            image,
            truth: targets.iter().map(|t| t.bbox).collect(),
            proposals,
        })
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(7);
    let data = RefinerSet::build(model, &refiner_frames, cfg.jitters, &mut rng, examples)?;
    drop(refiner_frames);
    note!(
        "{} box-refiner examples ready in {:.1} s",
        data.len(),
        t0.elapsed().as_secs_f64()
    );
    let mut rt = RefinerTrainer::new(model, cfg.clone(), data, &candle_core::Device::Cpu)?;
    if path.exists() {
        rt.resume(&path)?;
        note!("resuming the box refiner at step {}", rt.steps_done());
    }
    let base = trainer.steps_done();
    let pb = bar(cfg.steps as u64, "refiner");
    pb.set_position(rt.steps_done() as u64);
    let (t_train, first) = (Instant::now(), rt.steps_done());
    while !rt.finished() && stop_at.is_none_or(|s| base + rt.steps_done() < s) {
        let l = rt.step()?;
        pb.set_position(rt.steps_done() as u64);
        pb.set_message(format!("loss {l:.3}"));
        if rt.steps_done() % 250 == 0 {
            rt.save_checkpoint(&path)?;
        }
    }
    rt.save_checkpoint(&path)?;
    pb.finish_and_clear();
    let trained = rt.steps_done() - first;
    if trained > 0 {
        let s = t_train.elapsed().as_secs_f64();
        note!(
            "trained the box refiner {trained} steps in {s:.1} s ({:.0} crops/s)",
            (trained * cfg.batch) as f64 / s
        );
    }
    crate::plots::refiner_curve(&out.join("refiner.png"), rt.log())?;
    if !rt.finished() {
        note!(
            "paused the box refiner at step {} of {}; run the same command to resume",
            rt.steps_done(),
            cfg.steps
        );
        return Ok(None);
    }
    Ok(Some(rt.refiner().frozen()?))
}

/// `--input`: a multiple of 16 in 16..=1024.
fn parse_input(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(v) if (16..=1024).contains(&v) && v % 16 == 0 => Ok(v),
        _ => Err(format!("{s:?} is not a multiple of 16 in 16..=1024")),
    }
}

/// Proposals a frame of the miss analysis' unlimited decodings (more than the 32 × 32
/// cells of the default heatmap can hold as local maxima).
const MISS_K: usize = 1024;

fn save(trainer: &PerceptionTrainer, out: &Path) -> Result<()> {
    trainer.save_checkpoint(&out.join(CHECKPOINT))?;
    let mut text = String::new();
    for e in trainer.log() {
        text.push_str(&serde_json::to_string(e)?);
        text.push('\n');
    }
    write_atomic(&out.join("log.jsonl"), &text)
}

fn split_name(s: EvalSplit) -> &'static str {
    match s {
        EvalSplit::Val => "validation",
        EvalSplit::Test => "test",
    }
}

fn print_scores(s: &PerceptionScores, seg: &PerceptionScores, split: &str) {
    let pct = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{:.3}", v));
    out!(
        "{} houses, {} frames, top {}: box precision {}",
        split,
        s.frames,
        s.k,
        pct(s.box_precision_at_k)
    );
    out!(
        "| objects | n | box recall@{} | type top-1 | type top-5 | segmentation* top-1 | top-5 |",
        s.k
    );
    out!("|---|---:|---:|---:|---:|---:|---:|");
    for (b, g) in s.bins.iter().zip(&seg.bins) {
        out!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            b.bin,
            b.objects,
            pct(b.box_recall_at_k),
            pct(b.type_top1),
            pct(b.type_top5),
            pct(g.type_top1),
            pct(g.type_top5)
        );
    }
    out!("* privileged: the true boxes (instance ids), embedded by the same head");
}

/// The transfer table: one row per demand set, then the pooled figure.
fn print_transfer(pooled: &TransferScore, per_set: &serde_json::Map<String, serde_json::Value>) {
    let f = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.3}"));
    out!(
        "| demands (language → vision) | queries | frames | top-1 attribute | raw | chance | mAP attribute | raw | chance |"
    );
    out!("|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let row = |name: &str, t: &TransferScore| {
        out!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} |",
            t.queries,
            t.frames,
            f(t.attribute_top1),
            f(t.raw_top1),
            f(t.chance_top1),
            f(t.attribute_map),
            f(t.raw_map),
            f(t.chance_map)
        );
    };
    for (name, v) in per_set {
        if let Ok(t) = serde_json::from_value::<TransferScore>(v.clone()) {
            row(name, &t);
        }
    }
    row("pooled", pooled);
}

/// The config.json of the attribute run in `dir`, refused if it is not one or was trained
/// on another dataset.
fn attribute_config(dir: &Path, dataset: &DatasetArg) -> Result<serde_json::Value> {
    let config = dir.join("config.json");
    let text = std::fs::read_to_string(&config).with_context(|| {
        format!(
            "cannot read {}; --attribute names a folder written by `ddn train attribute`",
            config.display()
        )
    })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", config.display()))?;
    let theirs = v
        .get("dataset")
        .and_then(|d| d.as_str())
        .unwrap_or("(missing)");
    if theirs != dataset.describe() {
        anyhow::bail!(
            "{}: the attribute run was trained on dataset {theirs}, this run uses {}; pass the same --official (or none) or another --attribute",
            config.display(),
            dataset.describe()
        );
    }
    Ok(v)
}

/// The attribute module of the run in `dir` and the demands it is scored on, built from
/// the run's embedding cache; a run on another dataset is refused.
fn attribute_run(
    dir: &Path,
    dataset: &DatasetArg,
    encoder: &crate::text_model::TextModel,
    device: &candle_core::Device,
) -> Result<(AttributeModule, AttributeData)> {
    let v = attribute_config(dir, dataset)?;
    let config = dir.join("config.json");
    let module = AttributeModule::load(dir.join(BEST_FILE), device)
        .with_context(|| format!("cannot load the attribute module of {}", dir.display()))?;
    let ds = dataset.load()?;
    let cache = EmbeddingCache::open(
        dir.join("embeddings.safetensors"),
        encoder.id(),
        encoder.dim(),
    )?;
    let cached = CachedTextEncoder::new(encoder, cache);
    let objects = TextObjectEncoder::new(&cached);
    let data = AttributeData::build(&ds, &cached, &objects, encoder.id(), device)?;
    let theirs = v
        .get("fingerprint")
        .and_then(|d| d.as_str())
        .unwrap_or("(missing)");
    if theirs != data.fingerprint {
        anyhow::bail!(
            "{}: the attribute run's data fingerprint is {theirs}, this dataset and encoder give {}; retrain it or name another --attribute",
            config.display(),
            data.fingerprint
        );
    }
    Ok((module, data))
}

/// The first 12 test frames with their proposals drawn, each labelled by its nearest type
/// phrase.
fn examples(
    dir: &Path,
    frames: &[LabelledFrame],
    percepts: &[ddn_grounding::Percept],
    table: &[Vec<f32>],
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (i, (f, p)) in frames.iter().zip(percepts).take(12).enumerate() {
        let boxes: Vec<(ddn_metrics::BBox, String)> = p
            .proposals
            .iter()
            .take(8)
            .map(|q| {
                let t = nearest_type(&q.embedding, table)
                    .map_or(ObjectType::ALL[0], |t| ObjectType::ALL[t]);
                (q.bbox, format!("{} {:.2}", t.phrase(), q.objectness))
            })
            .collect();
        crate::images::boxes_png(&dir.join(format!("{i:02}.png")), &f.image, &boxes)?;
    }
    Ok(())
}
