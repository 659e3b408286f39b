//! `ddn train attribute`: the demand-conditioned attribute module, trained, evaluated and
//! drawn, in one resumable run folder.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::builder::RangedU64ValueParser;
use clap::{Args, Subcommand};
use ddn_attribute::eval::{self, RankingScore, Space};
use ddn_attribute::{
    AttributeConfig, AttributeData, AttributeModule, BEST_FILE, CHECKPOINT_FILE, CachedTextEncoder,
    EmbeddingCache, LogEntry, ObjectEncoder, TextEncoder, TextObjectEncoder, TrainConfig, Trainer,
    contrastive::object_key, rows_tensor,
};
use ddn_dataset::io::DirLock;
use ddn_dataset::{Dataset, Split};
use serde::Serialize;

use crate::args::{DatasetArg, bar, holder, write_atomic};

#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Train the attribute module by demand-conditioned contrastive learning on the LG
    /// mappings of the attribute-train split, validate on attribute-val, then score the space
    /// on held-out demands (mAP and recall@5 of satisfying types) against the raw text space
    /// and the untrained module. Writes config.json, checkpoint.safetensors, best.safetensors,
    /// log.jsonl, eval.json / eval.md, loss.png and attributes.png to --out. Rerunning with the
    /// same --out resumes from the last checkpoint.
    Attribute(AttributeArgs),
    /// Train the perception front end (boxes and text-space embeddings from one CNN pass)
    /// on labelled frames of training houses, then score it on test houses: box recall and
    /// precision among the top 16 proposals, type top-1/top-5 of matched proposals by
    /// object size, the segmentation upper bound (true boxes, learned embeddings), and how
    /// well the attribute module ranks what the camera sees for a demand (--attribute).
    /// Writes run.json, checkpoint.safetensors, log.jsonl, loss.png, eval.json and
    /// examples/ to --out; rerunning with the same --out resumes.
    Perception(crate::perception_cmd::PerceptionArgs),
    /// Train the DDN policy by behaviour cloning on A* expert trajectories: frames
    /// re-rendered at the stored poses go once through the perception front end and the
    /// frozen attribute module into a feature store (OUT/features), then the policy
    /// (proposal tokens, fusion transformer, demand query, LSTM, action head) is trained
    /// with per-step cross-entropy, validated offline and closed-loop on validation houses
    /// (the best closed-loop NSR is kept as best.safetensors). Earlier stages not given are
    /// built with their defaults inside OUT. Rerunning with the same --out resumes.
    Policy(crate::policy_cmd::PolicyArgs),
    /// Train the visual-grounding selector that names the box at Done: frames where Done
    /// succeeds (the expert's final frames in training houses, poses jittered around them,
    /// and with --policy the policy's own Done poses) go through the front end and the
    /// attribute module; a transformer over CLS, demand, global and proposal tokens learns
    /// to point at a proposal matching a satisfying object (IoU > 0.5). Validated on
    /// validation houses (the best is kept as best.safetensors), scored on the test
    /// houses' episode lists against the attribute argmax, a random proposal and the
    /// oracle. Writes run.json, grounding.json, examples/, checkpoint.safetensors,
    /// log.jsonl, validation.jsonl, curves.png, examples.png and eval.json / eval.md.
    /// Earlier stages not given are built with their defaults inside OUT. Rerunning with
    /// the same --out resumes.
    Grounding(crate::grounding_cmd::GroundingArgs),
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum Preset {
    /// The paper's module: a 6-layer transformer encoder over the (demand, object) tokens,
    /// then a 2-layer MLP to a 512-d attribute feature.
    Paper,
    /// The paper's ablation: the transformer replaced by an MLP.
    Mlp,
}

#[derive(Debug, Args)]
pub struct AttributeArgs {
    #[command(flatten)]
    dataset: DatasetArg,
    /// The run folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The text encoder's folder (config.json, tokenizer.json, model.safetensors).
    /// A sentence-transformers BERT folder (the default all-MiniLM-L6-v2) or a Hugging
    /// Face CLIP folder (config.json with text_config, model.safetensors, tokenizer.json).
    #[arg(long, value_name = "DIR", default_value = ddn_attribute::DEFAULT_MODEL_DIR)]
    model: PathBuf,
    /// Architecture.
    #[arg(long, value_enum, default_value_t = Preset::Paper)]
    preset: Preset,
    /// Optimiser steps, 1..=1000000 (default: 400 for the official data, 200 for the bundled
    /// dataset: a fifth of the size, its validation loss bottoms out near step 200).
    #[arg(long, value_parser = RangedU64ValueParser::<usize>::new().range(1..=1_000_000))]
    steps: Option<usize>,
    /// Anchor demands per batch, 2..=4096 (default: 64).
    #[arg(long, value_parser = RangedU64ValueParser::<usize>::new().range(2..=4096))]
    batch: Option<usize>,
    /// Peak learning rate, a number in (0, 1] (default: 1e-3).
    #[arg(long, value_parser = parse_lr)]
    lr: Option<f64>,
    /// Seed of weights, batches and dropout (default: 2023).
    #[arg(long)]
    seed: Option<u64>,
    /// The embedding cache (default: OUT/embeddings.safetensors).
    #[arg(long, value_name = "FILE")]
    cache: Option<PathBuf>,
    /// Pause after this many steps; the run resumes when the command is run again.
    #[arg(long, value_name = "STEP", value_parser = RangedU64ValueParser::<usize>::new().range(1..=1_000_000))]
    stop_at: Option<usize>,
}

pub fn parse_lr(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 1.0 => Ok(v),
        _ => Err(format!("{s:?} is not a learning rate in (0, 1]")),
    }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    write_atomic(path, &(serde_json::to_string_pretty(value)? + "\n"))
}

#[derive(Serialize)]
struct RunConfig<'a> {
    dataset: String,
    model_dir: String,
    fingerprint: &'a str,
    module: &'a AttributeConfig,
    parameters: usize,
    training: &'a TrainConfig,
}

#[derive(Serialize)]
struct EvalRow {
    space: &'static str,
    attribute_test: RankingScore,
    unseen_instructions: RankingScore,
}

pub fn run(cmd: TrainCommand) -> Result<()> {
    match cmd {
        TrainCommand::Attribute(args) => attribute(args),
        TrainCommand::Perception(args) => crate::perception_cmd::perception(args),
        TrainCommand::Policy(args) => crate::policy_cmd::policy(args),
        TrainCommand::Grounding(args) => crate::grounding_cmd::grounding(args),
    }
}

impl AttributeArgs {
    /// The quick defaults (the README's main command) into `out`: what `train perception`
    /// trains for its transfer measurement when no attribute run is named.
    pub fn quick(dataset: DatasetArg, out: PathBuf, model: PathBuf) -> AttributeArgs {
        AttributeArgs {
            dataset,
            out,
            model,
            preset: Preset::Paper,
            steps: None,
            batch: None,
            lr: None,
            seed: None,
            cache: None,
            stop_at: None,
        }
    }

    /// The same run with the `mlp` preset (the w/o-attr-transformer ablation).
    pub fn mlp(mut self) -> AttributeArgs {
        self.preset = Preset::Mlp;
        self
    }
}

pub fn attribute(args: AttributeArgs) -> Result<()> {
    // Every setting is checked before any work (the text encoding takes seconds).
    let mut cfg = TrainConfig::default();
    cfg.steps = match (args.steps, &args.dataset.official) {
        (Some(s), _) => s,
        (None, None) => 200,
        (None, Some(_)) => cfg.steps,
    };
    // Short runs (tests, smoke checks) get a proportionally short warm-up.
    cfg.warmup_steps = cfg.warmup_steps.min(cfg.steps / 10);
    if let Some(b) = args.batch {
        cfg.batch_demands = b;
    }
    if let Some(lr) = args.lr {
        cfg.optimizer.lr = lr;
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    cfg.validate()?;
    let ds = args.dataset.load()?;
    let out = &args.out;
    let _lock = DirLock::acquire(out, &holder())?;
    let device = candle_core::Device::Cpu;
    let encoder = crate::text_model::TextModel::load(&args.model, &device)
        .context("cannot load the text encoder")?;
    // Keyed by content, not folder name: another model in a folder of the same name gets
    // neither this cache nor this run.
    let model_name = encoder.id().to_owned();
    let cache_path = args
        .cache
        .clone()
        .unwrap_or_else(|| out.join("embeddings.safetensors"));
    let cache = EmbeddingCache::open(&cache_path, &model_name, encoder.dim())?;
    let cached = CachedTextEncoder::new(&encoder, cache);

    // Encode what is not cached yet, with a progress bar: what AttributeData::build encodes,
    // and the attribute-test LG names the projection draws.
    let t0 = Instant::now();
    let mut texts = AttributeData::texts(&ds);
    for d in ds.split(Split::AttributeTest) {
        texts.extend(d.lg.iter().map(|n| object_key(n)));
    }
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let pb = bar(0, "encoding");
    cached.warm(&refs, &mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })?;
    pb.finish_and_clear();
    cached.save()?;
    let encode_s = t0.elapsed().as_secs_f64();
    let objects = TextObjectEncoder::new(&cached);
    let data = AttributeData::build(&ds, &cached, &objects, &model_name, &device)?;
    note!(
        "{}: {} train demands ({} pairs), {} val demands, {} distinct object names; texts ready in {encode_s:.1} s",
        ds.name(),
        data.train.len(),
        data.train.num_pairs(),
        data.val.len(),
        data.object_names.texts().len()
    );

    let model_cfg = match args.preset {
        Preset::Paper => AttributeConfig::paper(encoder.dim(), objects.dim()),
        Preset::Mlp => AttributeConfig::mlp(encoder.dim(), objects.dim()),
    };
    model_cfg.validate()?;
    let mut trainer = Trainer::new(
        model_cfg.clone(),
        cfg.clone(),
        data.features.clone(),
        data.train.clone(),
        &data.val,
        data.fingerprint.clone(),
    )?;
    let ckpt = out.join(CHECKPOINT_FILE);
    if ckpt.exists() {
        trainer.resume(&ckpt)?;
        note!(
            "resuming {} at step {}",
            out.display(),
            trainer.state().step
        );
    }
    // Written once the folder is known to hold this run (a refused resume leaves it as is).
    write_json(
        &out.join("config.json"),
        &RunConfig {
            dataset: args.dataset.describe(),
            model_dir: args.model.display().to_string(),
            fingerprint: &data.fingerprint,
            module: &model_cfg,
            parameters: trainer.params().num_params(),
            training: &cfg,
        },
    )?;

    let pb = bar(cfg.steps as u64, "training");
    pb.set_position(trainer.state().step as u64);
    let session = Instant::now();
    let first = trainer.state().step;
    let mut last_val = None;
    trainer.run(out, args.stop_at, &mut |e: &LogEntry, _| {
        if e.val_loss.is_some() {
            last_val = e.val_loss;
        }
        pb.set_position(e.step as u64);
        pb.set_message(format!(
            "loss {:.3} val {}",
            e.train_loss,
            last_val.map_or("-".to_owned(), |v| format!("{v:.3}"))
        ));
    })?;
    pb.finish_and_clear();
    let steps_now = trainer.state().step - first;
    let session_s = session.elapsed().as_secs_f64();
    let history = &trainer.state().history;
    crate::plots::loss_curves(&out.join("loss.png"), history)?;
    if steps_now > 0 {
        let per_step = cfg.batch_demands.min(data.train.num_anchor_demands())
            * ddn_attribute::contrastive::pairs_per_anchor(
                cfg.neg_same_demand,
                cfg.neg_same_object,
            );
        let pairs = (steps_now * per_step) as f64;
        note!(
            "trained {steps_now} steps in {session_s:.1} s ({:.0} pairs/s)",
            pairs / session_s
        );
    }
    if !trainer.finished() {
        note!(
            "paused at step {} of {}; run the same command again to resume",
            trainer.state().step,
            cfg.steps
        );
        return Ok(());
    }
    let (best_step, best_val, best_s) = trainer.state().best.unwrap_or((0, f32::NAN, 0.0));
    note!(
        "best validation loss {best_val:.4} at step {best_step} after {best_s:.1} s of training ({:.1} s in all)",
        trainer.state().elapsed_s
    );

    // Score the space on demands the module never saw.
    let best = AttributeModule::load(out.join(BEST_FILE), &device)?;
    let untrained = ddn_attribute::initial_module(&model_cfg, cfg.seed, &device)?;
    let tf = &data.type_features;
    let score = |space: Space<'_>| -> Result<(RankingScore, RankingScore)> {
        Ok((
            eval::ranking(space, &data.test, tf)?,
            eval::ranking(space, &data.unseen, tf)?,
        ))
    };
    let n_types = ddn_dataset::ObjectType::ALL.len();
    let chance = (
        eval::chance(&data.test, n_types)?,
        eval::chance(&data.unseen, n_types)?,
    );
    let rows = [
        ("chance", chance),
        ("raw text embeddings", score(Space::Raw)?),
        ("untrained module", score(Space::Attribute(&untrained))?),
        ("trained module", score(Space::Attribute(&best))?),
    ];
    let rows: Vec<EvalRow> = rows
        .into_iter()
        .map(|(space, (t, u))| EvalRow {
            space,
            attribute_test: t,
            unseen_instructions: u,
        })
        .collect();
    write_json(&out.join("eval.json"), &rows)?;
    let mut md = format!(
        "Attribute space on held-out demands ({}): rank the other 108 types by similarity to a satisfying type; relevant = the demand's other satisfying types.\n\n\
         attribute-test: {} demands with two or more types, {} queries; unseen instructions: {} demands, {} queries ({} unseen instructions left out: the module trains or validates on them).\n\n\
         | space | test mAP | test R@5 | unseen mAP | unseen R@5 |\n|---|---|---|---|---|\n",
        ds.name(),
        rows[0].attribute_test.demands,
        rows[0].attribute_test.queries,
        rows[0].unseen_instructions.demands,
        rows[0].unseen_instructions.queries,
        data.unseen_overlap,
    );
    for r in &rows {
        md += &format!(
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            r.space,
            r.attribute_test.map,
            r.attribute_test.recall_at_5,
            r.unseen_instructions.map,
            r.unseen_instructions.recall_at_5
        );
    }
    write_atomic(&out.join("eval.md"), &md)?;
    out_raw!("{md}");

    projection(out, &ds, &objects, &data, &best)?;
    Ok(())
}

/// attributes.png: held-out demands' LG objects, raw text features beside attribute features.
fn projection(
    out: &Path,
    ds: &Dataset,
    objects: &dyn ObjectEncoder<Object = str>,
    data: &AttributeData,
    module: &AttributeModule,
) -> Result<()> {
    const DEMANDS: usize = 8;
    let picked: Vec<_> = ds
        .splits()
        .get(Split::AttributeTest)
        .iter()
        .map(|&id| (id, ds.demand(id)))
        .filter(|(_, d)| d.lg.len() >= 6)
        .take(DEMANDS)
        .collect();
    if picked.len() < 2 {
        return Ok(());
    }
    let mut labels = Vec::new();
    let mut raw = Vec::new();
    let mut demand_rows = Vec::new();
    for (k, (id, d)) in picked.iter().enumerate() {
        let names: Vec<String> = d.lg.iter().map(|n| object_key(n)).collect();
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let feats = objects.encode_objects(&refs)?;
        for f in feats {
            raw.push(f);
            labels.push(k);
            // Demand-feature rows follow the dataset's demand order.
            demand_rows.push(id.index() as u32);
        }
    }
    let device = data.features.demands.device();
    let di = candle_core::Tensor::from_slice(&demand_rows, demand_rows.len(), device)?;
    let dem = data.features.demands.index_select(&di, 0)?;
    let obj = rows_tensor(&raw, objects.dim(), device)?;
    let attr = ddn_attribute::l2_normalize(&module.forward(&dem, &obj)?)?.to_vec2::<f32>()?;
    let (raw_xy, raw_share) = eval::pca_2d(&raw)?;
    let (attr_xy, attr_share) = eval::pca_2d(&attr)?;
    let names: Vec<String> = picked.iter().map(|(_, d)| d.text.clone()).collect();
    crate::plots::projection(
        &out.join("attributes.png"),
        &names,
        &labels,
        [
            (
                format!(
                    "raw object text features (PCA, {:.0}% var.)",
                    100.0 * (raw_share[0] + raw_share[1])
                ),
                raw_xy,
            ),
            (
                format!(
                    "attribute features under the demand (PCA, {:.0}% var.)",
                    100.0 * (attr_share[0] + attr_share[1])
                ),
                attr_xy,
            ),
        ],
    )
}
