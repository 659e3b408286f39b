//! `ddn train policy`: the DDN agent's policy, trained by behaviour cloning on A* expert
//! trajectories over features precomputed once (perception front end, then the frozen
//! attribute module), validated offline and closed-loop on validation houses, resumable.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use clap::builder::RangedU64ValueParser;
use ddn_attribute::{AttributeConfig, AttributeModule, BEST_FILE, TextEncoder};
use ddn_dataset::hash::{FNV_OFFSET, fnv64_words};
use ddn_dataset::io::{DirLock, check_identity};
use ddn_grounding::Perception;
use ddn_grounding::clip::ClipEncoder;
use ddn_policy::eval::HouseSet;
use ddn_policy::learned::prepare::{
    Behaviour, IN_VIEW_PIXELS, closed_loop, closed_loop_rollouts, dagger_trajectories, featurize,
    in_view_labels, navigation_successes, validation_episodes,
};
use ddn_policy::learned::store::{
    FeatureStore, SlotStorage, StoreShape, build_store, build_store_shard,
};
use ddn_policy::learned::train::{
    PolicyTrainConfig, PolicyTrainer, ValidationEntry, offline_scores_and_in_view,
};
use ddn_policy::learned::{
    Acting, DdnAgent, DdnModels, DemandTable, ExploreAgent, ExploreModels, PolicyConfig, Proposals,
    StepEncoder, Vocabulary, WordsConfig,
};
use ddn_policy::trajectory::{TRAJECTORIES_FILE, Trajectory, read_trajectories};
use ddn_sim_bridge::{CameraConfig, GeneratorConfig, HouseRef, HouseSplit};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::args::{DatasetArg, bar, holder, write_atomic};

/// The weights `ddn eval --agent ddn` loads: the best by closed-loop validation NSR.
pub const POLICY_BEST: &str = "best.safetensors";
/// What `ddn eval --agent ddn` needs besides the weights.
pub const AGENT_FILE: &str = "agent.json";

/// The policy's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyPreset {
    /// Tokens of 64, one fusion layer, LSTM of 128; 400 trajectories, 12 epochs.
    Quick,
    /// Tokens of 128, two fusion layers, LSTM of 256; 4000 trajectories, 5 epochs (sized
    /// from the bench's 0.5 s per behaviour-cloning step to train in under 20 minutes).
    Paper,
}

/// Which part of the method is taken away.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// The full method.
    None,
    /// The attribute module randomly initialised (seed of the run), not contrastively
    /// pretrained.
    NoAttrPretrain,
    /// The `mlp` attribute preset (pretrained) instead of the transformer.
    NoAttrTransformer,
    /// No attribute module: the proposals' embeddings go straight into the policy.
    NoAttributeModule,
    /// The paper's "w/o BERT": the policy's instruction input is a learned MLP over a bag
    /// of the words of the training (seen) instructions instead of the text encoder's
    /// feature; the attribute module still reads the demand's text feature (the paper's
    /// CLIP-text path), so the method's feature stores are shared.
    NoTextEncoder,
}

impl Ablation {
    /// The row name in tables.
    pub fn agent_name(self) -> &'static str {
        match self {
            Ablation::None => "ddn",
            Ablation::NoAttrPretrain => "ddn w/o attr pretrain",
            Ablation::NoAttrTransformer => "ddn w/o attr transformer",
            Ablation::NoAttributeModule => "no attribute module",
            Ablation::NoTextEncoder => "ddn w/o text encoder",
        }
    }
}

#[derive(Debug, Args)]
pub struct PolicyArgs {
    /// The run folder. Rerunning with the same settings resumes.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The policy's size and the training length.
    #[arg(long, value_enum, default_value_t = PolicyPreset::Quick)]
    preset: PolicyPreset,
    /// A `ddn collect --split train` folder of expert trajectories; without it, the
    /// preset's number (or --episodes) is collected into OUT/trajectories and reused.
    #[arg(long, value_name = "DIR")]
    trajectories: Option<PathBuf>,
    /// Trajectories to collect when --trajectories is not given (1..=200000).
    #[arg(long, value_parser = RangedU64ValueParser::<usize>::new().range(1..=200_000))]
    episodes: Option<usize>,
    /// Train on the first N trajectories of the training set only (1..=200000, at most
    /// the set's size): the points of a learning curve, nested subsets that share one
    /// feature store (`ddn learning-curve` plots their evaluations).
    #[arg(long, value_name = "N", conflicts_with = "features_only", value_parser = RangedU64ValueParser::<usize>::new().range(1..=200_000))]
    first: Option<usize>,
    /// Training houses the collected trajectories are spread over (1..=5000).
    #[arg(long, default_value_t = 1000, value_parser = RangedU64ValueParser::<u64>::new().range(1..=5000))]
    houses: u64,
    /// The attribute run (`ddn train attribute`); without it, the quick one is trained into
    /// OUT/attribute (OUT/attribute-mlp for no-attr-transformer) and reused.
    #[arg(long, value_name = "DIR")]
    attribute: Option<PathBuf>,
    /// The perception run (`ddn train perception`); without it, one is trained with its
    /// defaults into OUT/perception and reused.
    #[arg(long, value_name = "DIR")]
    perception: Option<PathBuf>,
    /// The ablation.
    #[arg(long, value_enum, default_value_t = Ablation::None)]
    ablation: Ablation,
    /// Where the proposals come from, in training and in evaluation: the perception run's
    /// learned boxes (the method), or the true boxes of each frame's instance ids embedded
    /// by the same crop head (`segmentation`: privileged, a starred row; the bound that
    /// tells what the learned boxes cost).
    #[arg(long, value_enum, default_value_t = BoxesArg::Learned)]
    boxes: BoxesArg,
    /// What embeds the proposals: the perception run's learned crop head, or CLIP's image
    /// tower on their crops (`clip`: --model must be a CLIP folder, which then also gives
    /// every text feature; the attribute and perception runs must use the same --model).
    #[arg(long, value_enum, default_value_t = CropsArg::Learned)]
    crops: CropsArg,
    /// Epochs (1..=1000; default: the preset's).
    #[arg(long, value_parser = RangedU64ValueParser::<usize>::new().range(1..=1000))]
    epochs: Option<usize>,
    /// Trajectories per batch (1..=512).
    #[arg(long, default_value_t = 16, value_parser = RangedU64ValueParser::<usize>::new().range(1..=512))]
    batch: usize,
    /// Peak learning rate, a number in (0, 1].
    #[arg(long, default_value_t = 1e-3, value_parser = crate::train_cmd::parse_lr)]
    lr: f64,
    /// Seed of the weights, the batches and the validation episodes.
    #[arg(long, default_value_t = 2023)]
    seed: u64,
    /// Validation-house episodes for the closed-loop NSR that picks the best checkpoint
    /// (1..=2000).
    #[arg(long, default_value_t = 40, value_parser = RangedU64ValueParser::<usize>::new().range(1..=2000))]
    val_episodes: usize,
    /// Validation-house trajectories for the offline action accuracy (1..=20000).
    #[arg(long, default_value_t = 100, value_parser = RangedU64ValueParser::<usize>::new().range(1..=20_000))]
    val_trajectories: usize,
    /// Closed-loop validation every N epochs (and after the last) (1..=1000).
    #[arg(long, default_value_t = 3, value_parser = RangedU64ValueParser::<usize>::new().range(1..=1000))]
    eval_every: usize,
    /// DAgger rounds after behaviour cloning (0..=20): the policy drives fresh training
    /// episodes, the expert labels each pose visited, training goes on over all the data.
    /// Rerunning a run with more rounds continues it from its last round.
    #[arg(long, default_value_t = 0, value_parser = RangedU64ValueParser::<usize>::new().range(0..=20))]
    dagger: usize,
    /// Episodes a DAgger round (1..=100000).
    #[arg(long, default_value_t = 400, value_parser = RangedU64ValueParser::<usize>::new().range(1..=100_000))]
    dagger_episodes: usize,
    /// Epochs of training after each DAgger round (1..=1000).
    #[arg(long, default_value_t = 4, value_parser = RangedU64ValueParser::<usize>::new().range(1..=1000))]
    dagger_epochs: usize,
    /// Where the feature stores live (shared by runs with the same perception, attribute
    /// module and trajectories; default OUT/features).
    #[arg(long, value_name = "DIR")]
    features: Option<PathBuf>,
    /// How the agent acts in closed-loop validation and, by default, in `ddn eval`
    /// (greedy: chosen with `ddn validate` on validation houses for the reported run,
    /// where it tied sampled moves and beat sampling).
    #[arg(long, value_enum, default_value_t = ActingArg::Greedy)]
    acting: ActingArg,
    /// Pause after this many optimiser steps; the run resumes when the command is run again.
    #[arg(long, value_name = "STEP", value_parser = RangedU64ValueParser::<usize>::new().range(1..=10_000_000))]
    stop_at: Option<usize>,
    /// The text encoder's folder.
    /// A sentence-transformers BERT folder (the default all-MiniLM-L6-v2) or a Hugging
    /// Face CLIP folder (config.json with text_config, model.safetensors, tokenizer.json).
    #[arg(long, value_name = "DIR", default_value = ddn_attribute::DEFAULT_MODEL_DIR)]
    model: PathBuf,
    /// Frame size of the camera, square (16..=1024).
    #[arg(long, default_value_t = 300, value_parser = RangedU64ValueParser::<u32>::new().range(crate::eval_cmd::SIZES))]
    size: u32,
    /// Compute the feature stores (training and validation trajectories) into --features
    /// and stop: the `features` stage of `ddn run`, shared by every policy row.
    #[arg(long)]
    features_only: bool,
    /// Where the feature stores keep their slot features, nearly all of a store (16 KiB a
    /// step): `disk` leaves them in the store's shard files and reads each batch's from
    /// there (the page cache serves them after the first epoch), so the stage's memory does
    /// not grow with the trajectories; `memory` holds them. The same bits either way: the
    /// same weights and logs.
    #[arg(long, value_name = "disk|memory", default_value = "disk")]
    slots: SlotStorage,
    /// Each proposal's token also reads the front end's predicted log-depth of its box
    /// (`PolicyConfig::proposal_depth`; the perception run needs the depth head). Off by
    /// default: on the reported run it did not lower the Done calls made too far from the
    /// object (README, the DDN agent).
    #[arg(long)]
    proposal_depth: bool,
    /// Beyond the paper: an auxiliary head on each step's fused output predicts whether an
    /// object that satisfies the demand is in view (at least 50 pixels, any distance), its
    /// binary cross-entropy added to the action loss with this weight, a number in (0, 100]
    /// (`PolicyConfig::aux_in_view`). The targets come from the simulator's instance ids
    /// at the trajectories' poses, for training only; acting never reads the head. DAgger
    /// rounds record them at every pose their rollouts visit.
    #[arg(long, value_name = "WEIGHT", value_parser = parse_aux_weight)]
    aux_in_view: Option<f32>,
    /// With --features-only: compute only shard I of N of the stores' files (file i when
    /// i is I modulo N) into the shared --features folder, from OUT/shards/shard-I-of-N;
    /// a run without --shard then finds every file there and computes nothing.
    #[arg(long, value_name = "I/N", requires = "features_only")]
    shard: Option<ddn_policy::shard::Shard>,
    /// The instructions of the trajectories it collects, its closed-loop validation and
    /// DAgger's rollouts: `seen` (the paper's), or `wide` (beyond the paper): the seen and
    /// attribute-train instructions less every unseen and attribute-val one, as `ddn
    /// collect --instructions` takes them. Given trajectories keep their own.
    #[arg(long, value_enum, default_value_t = InstructionsArg::Seen)]
    instructions: InstructionsArg,
    #[command(flatten)]
    dataset: DatasetArg,
}

impl PolicyArgs {
    /// These arguments drawing `instructions` (`--instructions`).
    pub fn with_instructions(mut self, instructions: InstructionsArg) -> PolicyArgs {
        self.instructions = instructions;
        self
    }

    /// The dataset with the seen split replaced by `--instructions`.
    fn dataset(&self) -> Result<ddn_dataset::Dataset> {
        self.instructions.apply(self.dataset.load()?)
    }

    /// The quick preset's defaults into `out` on the given earlier stages (what
    /// `ddn train grounding --policy DIR` trains when DIR holds no policy run).
    pub fn defaults(
        out: PathBuf,
        dataset: DatasetArg,
        model: PathBuf,
        perception: PathBuf,
        attribute: PathBuf,
    ) -> PolicyArgs {
        PolicyArgs {
            out,
            preset: PolicyPreset::Quick,
            trajectories: None,
            episodes: None,
            first: None,
            houses: 1000,
            attribute: Some(attribute),
            perception: Some(perception),
            ablation: Ablation::None,
            boxes: BoxesArg::Learned,
            crops: CropsArg::Learned,
            epochs: None,
            batch: 16,
            lr: 1e-3,
            seed: 2023,
            val_episodes: 40,
            val_trajectories: 100,
            eval_every: 3,
            dagger: 0,
            dagger_episodes: 400,
            dagger_epochs: 4,
            features: None,
            acting: ActingArg::Greedy,
            stop_at: None,
            model,
            size: 300,
            features_only: false,
            slots: SlotStorage::Disk,
            proposal_depth: false,
            aux_in_view: None,
            shard: None,
            instructions: InstructionsArg::Seen,
            dataset,
        }
    }
}

fn parse_aux_weight(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 100.0 => Ok(v),
        _ => Err(format!("{s:?} is not a loss weight in (0, 100]")),
    }
}

/// How the learned agent picks actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActingArg {
    /// The most likely action.
    Greedy,
    /// A draw from the policy's distribution, seeded per (seed, episode).
    Sample,
    /// Done when it is the most likely action, else a draw among the five moves.
    SampleMoves,
}

impl ActingArg {
    /// The library's enum.
    pub fn acting(self) -> Acting {
        match self {
            ActingArg::Greedy => Acting::Greedy,
            ActingArg::Sample => Acting::Sample,
            ActingArg::SampleMoves => Acting::SampleMoves,
        }
    }
}

/// Where the proposals of `ddn train policy` come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BoxesArg {
    /// The perception run's learned boxes.
    Learned,
    /// The true boxes of the frame's instance ids (privileged).
    Segmentation,
}

impl BoxesArg {
    /// The library's enum.
    pub fn proposals(self) -> Proposals {
        match self {
            BoxesArg::Learned => Proposals::Learned,
            BoxesArg::Segmentation => Proposals::Segmentation,
        }
    }
}

/// What embeds the proposals of `ddn train policy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CropsArg {
    /// The perception run's crop head (trained against the text encoder).
    Learned,
    /// CLIP's image tower on each proposal's crop (the paper's CLIP features).
    Clip,
}

/// What `ddn eval --agent ddn` reads from a policy run (agent.json).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentSpec {
    /// The table's row name.
    pub name: String,
    /// The ablation.
    pub ablation: Ablation,
    /// The perception checkpoint.
    pub perception: PathBuf,
    /// The attribute module's weights (None: untrained of `attribute_seed`, or no module).
    pub attribute: Option<PathBuf>,
    /// Seed of the untrained attribute module (no-attr-pretrain).
    pub attribute_seed: Option<u64>,
    /// Whether the slots are attribute features.
    pub uses_attribute_module: bool,
    /// The text encoder's id.
    pub text_encoder: String,
    /// The text encoder's dimension (runs written before it was recorded used MiniLM's 384).
    #[serde(default = "minilm_dim")]
    pub text_dim: usize,
    /// Whether the proposals' embeddings are CLIP's of their crops (`--crops clip`; the text
    /// encoder is then that CLIP model) rather than the front end's crop head.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clip_crops: bool,
    /// Where the proposals come from (runs written before it was recorded used the learned
    /// boxes); on segmentation boxes the agent is privileged.
    #[serde(default = "learned_boxes", skip_serializing_if = "is_learned")]
    pub boxes: Proposals,
    /// The vocabulary of the training instructions whose bag of words the policy reads
    /// (`--ablation no-text-encoder`; None for every other run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub words: Option<Vocabulary>,
    /// The dataset the run was trained on.
    pub dataset: String,
    /// The instructions its collected trajectories, validation and DAgger rollouts drew
    /// (runs written before it was recorded drew the seen ones).
    #[serde(default, skip_serializing_if = "is_seen")]
    pub instructions: InstructionsArg,
    /// How it acts unless `ddn eval --acting` says otherwise.
    pub acting: ActingArg,
}

fn minilm_dim() -> usize {
    384
}

fn learned_boxes() -> Proposals {
    Proposals::Learned
}

fn is_learned(p: &Proposals) -> bool {
    *p == Proposals::Learned
}

/// The perception run `given`, or one trained with its defaults into OUT/perception (once;
/// reused after) when none is given.
pub fn ensure_perception(
    out: &Path,
    given: Option<&Path>,
    dataset: &DatasetArg,
    model: &Path,
    attribute: Option<&Path>,
) -> Result<PathBuf> {
    if let Some(d) = given {
        return Ok(d.to_owned());
    }
    let d = out.join("perception");
    if !d.join("eval.json").exists() {
        note!("training the perception front end into {}", d.display());
        crate::perception_cmd::perception(crate::perception_cmd::PerceptionArgs::defaults(
            d.clone(),
            dataset.clone(),
            model.to_owned(),
            attribute.map(Path::to_owned),
        ))?;
    }
    Ok(d)
}

/// The attribute run `given`, or the quick one (the `mlp` preset when `mlp`) trained into
/// OUT/attribute (OUT/attribute-mlp) once and reused after.
pub fn ensure_attribute(
    out: &Path,
    given: Option<&Path>,
    mlp: bool,
    dataset: &DatasetArg,
    model: &Path,
) -> Result<PathBuf> {
    if let Some(d) = given {
        return Ok(d.to_owned());
    }
    let d = out.join(if mlp { "attribute-mlp" } else { "attribute" });
    if !d.join("eval.json").exists() {
        note!("training the attribute module into {}", d.display());
        let mut a =
            crate::train_cmd::AttributeArgs::quick(dataset.clone(), d.clone(), model.to_owned());
        if mlp {
            a = a.mlp();
        }
        crate::train_cmd::attribute(a)?;
    }
    Ok(d)
}

/// The step encoder of a perception checkpoint and, when given, an attribute module's
/// weights (attribute slots) — what the selector and the agent read.
pub fn load_step_encoder(
    perception: &Path,
    attribute: Option<&Path>,
    text_dim: usize,
    device: &candle_core::Device,
) -> Result<StepEncoder> {
    let fe = ddn_grounding::train::load_front_end_for(
        perception,
        device,
        text_dim,
        ddn_grounding::DEFAULT_K,
    )
    .with_context(|| format!("cannot load the front end {}", perception.display()))?;
    let module = attribute
        .map(|p| {
            AttributeModule::load(p, device)
                .with_context(|| format!("cannot load the attribute module {}", p.display()))
        })
        .transpose()?;
    Ok(StepEncoder::new(fe, module, device)?)
}

/// A fingerprint of variables by their names, shapes and values (the same in every
/// process, unlike the bytes of a safetensors file written from them).
pub fn fingerprint_params(params: &ddn_attribute::nn::Params) -> Result<String> {
    let mut h = FNV_OFFSET;
    for (name, (shape, values)) in params.export()? {
        h = fnv64_words(h, name.as_bytes());
        for d in shape {
            h = fnv64_words(h, &(d as u64).to_le_bytes());
        }
        let bytes: Vec<u8> = values
            .iter()
            .flat_map(|v| v.to_bits().to_le_bytes())
            .collect();
        h = fnv64_words(h, &bytes);
    }
    Ok(format!("{h:016x}"))
}

/// The fingerprint of a trained front end: its checkpoint's ([`fingerprint_file`]), and
/// with a box refiner beside it (`ddn_grounding::train::front_end_files`) the refiner's
/// after it, so a feature store or selector made before the refiner was trained is not
/// taken for one made with it.
pub fn fingerprint_front_end(path: &Path) -> Result<String> {
    let parts = ddn_grounding::train::front_end_files(path)
        .iter()
        .map(|p| fingerprint_file(p))
        .collect::<Result<Vec<_>>>()?;
    Ok(parts.join("+"))
}

/// FNV-64 of a file's bytes, in hex (run identities name their inputs by it).
pub fn fingerprint_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(format!("{:016x}", fnv64_words(FNV_OFFSET, &bytes)))
}

/// The step encoder an agent spec describes; `clip` is the CLIP model of a `--crops clip`
/// run (its text encoder), which the spec's `text_encoder` id must name.
pub fn step_encoder(
    spec: &AgentSpec,
    clip: Option<&Arc<ClipEncoder>>,
    device: &candle_core::Device,
) -> Result<StepEncoder> {
    let d = spec.text_dim;
    let enc = match (&spec.attribute, spec.uses_attribute_module) {
        (Some(p), true) => load_step_encoder(&spec.perception, Some(p), d, device)?,
        (_, false) => load_step_encoder(&spec.perception, None, d, device)?,
        (None, true) => {
            let enc = load_step_encoder(&spec.perception, None, d, device)?;
            let seed = spec.attribute_seed.unwrap_or(0);
            let (m, _) = AttributeModule::init(
                &AttributeConfig::paper(d, enc.front_end().dim()),
                device,
                &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            )?;
            StepEncoder::new(enc.front_end().clone(), Some(m), device)?
        }
    };
    if !spec.clip_crops {
        return Ok(enc);
    }
    match clip {
        Some(c) if c.id() == spec.text_encoder => Ok(enc.with_clip_crops(c.clone())?),
        Some(c) => bail!(
            "the run embeds crops with CLIP {}, --model gives {}",
            spec.text_encoder,
            c.id()
        ),
        None => bail!(
            "the run embeds crops with CLIP {}: name that CLIP folder with --model",
            spec.text_encoder
        ),
    }
}

/// Every distinct demand of `demands`, encoded once, as one set (sorted, in batches of
/// 64), kept in the text cache ([`crate::text_model::cache_dir`]) for the next command
/// that asks for the same set: the same bits, encoded or read.
pub fn demand_table<'a>(
    encoder: &crate::text_model::TextModel,
    demands: impl IntoIterator<Item = &'a str>,
) -> Result<DemandTable> {
    let texts: Vec<&str> = demands.into_iter().collect();
    let dir = crate::text_model::cache_dir();
    let set = ddn_attribute::embed_set(encoder, encoder.id(), &texts, dir.as_deref())?;
    if let Some(w) = &set.warning {
        eprintln!("warning: text cache: {w}");
    }
    Ok(DemandTable(set.vectors))
}

/// The text encoder of `--model` and the features of a fixed list of demands, each loaded
/// once, when something first asks for it: `ddn eval` hands one to the policy and the
/// selector, which read the same table.
pub struct SharedTexts<'a> {
    model: &'a Path,
    demands: &'a [&'a str],
    device: &'a candle_core::Device,
    encoder: std::cell::OnceCell<crate::text_model::TextModel>,
    table: std::cell::OnceCell<Arc<DemandTable>>,
}

impl<'a> SharedTexts<'a> {
    /// Nothing loaded yet: the encoder in `model`, the features of `demands`.
    pub fn new(
        model: &'a Path,
        demands: &'a [&'a str],
        device: &'a candle_core::Device,
    ) -> SharedTexts<'a> {
        SharedTexts {
            model,
            demands,
            device,
            encoder: std::cell::OnceCell::new(),
            table: std::cell::OnceCell::new(),
        }
    }

    /// [`SharedTexts::new`] with the encoder already loaded.
    pub fn loaded(
        encoder: crate::text_model::TextModel,
        model: &'a Path,
        demands: &'a [&'a str],
        device: &'a candle_core::Device,
    ) -> SharedTexts<'a> {
        let texts = SharedTexts::new(model, demands, device);
        texts.encoder.get_or_init(|| encoder);
        texts
    }

    /// The text encoder, loaded on the first call.
    pub fn encoder(&self) -> Result<&crate::text_model::TextModel> {
        if let Some(e) = self.encoder.get() {
            return Ok(e);
        }
        let e = crate::text_model::TextModel::load(self.model, self.device)
            .context("cannot load the text encoder")?;
        Ok(self.encoder.get_or_init(|| e))
    }

    /// The demands' features ([`demand_table`]), encoded (or read from the text cache) on
    /// the first call.
    pub fn table(&self) -> Result<Arc<DemandTable>> {
        if let Some(t) = self.table.get() {
            return Ok(t.clone());
        }
        let t = Arc::new(demand_table(self.encoder()?, self.demands.iter().copied())?);
        Ok(self.table.get_or_init(|| t).clone())
    }
}

fn houses_of(ts: &[Trajectory]) -> Result<HouseSet> {
    let mut seeds: Vec<u64> = ts.iter().filter_map(|t| t.house.seed()).collect();
    seeds.sort_unstable();
    seeds.dedup();
    if ts.iter().any(|t| !matches!(t.house, HouseRef::Seed(_))) {
        bail!("the policy trains on generated houses (seed:N); a trajectory names another house");
    }
    HouseSet::generate(seeds, &GeneratorConfig::default()).context("cannot build the houses")
}

/// Trajectories from `dir`, or collected into it first.
fn trajectories(
    dir: &Path,
    split: &str,
    n: usize,
    houses: u64,
    seed: u64,
    args: &PolicyArgs,
) -> Result<Vec<Trajectory>> {
    let file = dir.join(TRAJECTORIES_FILE);
    if !file.exists() {
        note!("collecting {n} {split} trajectories into {}", dir.display());
        let mut c = crate::eval_cmd::CollectArgs::new(
            split == "train",
            n,
            houses,
            seed,
            args.dataset.clone(),
            dir.to_owned(),
            args.size,
        );
        c.instructions = args.instructions;
        crate::eval_cmd::collect(c)?;
    }
    Ok(read_trajectories(&file)?)
}

pub fn policy(args: PolicyArgs) -> Result<()> {
    let t0 = Instant::now();
    // A shard of the feature stores works (and takes its lock) in its own folder; the
    // stores themselves are shared.
    let shard = args.shard.filter(|s| !s.is_whole());
    let out = match shard {
        Some(s) => s.folder(&args.out),
        None => args.out.clone(),
    };
    let device = candle_core::Device::Cpu;
    let (episodes, epochs) = match args.preset {
        PolicyPreset::Quick => (400, 12),
        PolicyPreset::Paper => (4000, 5),
    };
    args.instructions.for_training()?;
    let episodes = args.episodes.unwrap_or(episodes);
    let epochs = args.epochs.unwrap_or(epochs);
    let camera = CameraConfig::with_size(args.size, args.size);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let _lock = DirLock::acquire(&out, &holder())?;
    let encoder = crate::text_model::TextModel::load(&args.model, &device)
        .context("cannot load the text encoder")?;

    // The earlier stages: given, or built with their quick defaults inside OUT.
    let perception_dir = ensure_perception(
        &out,
        args.perception.as_deref(),
        &args.dataset,
        &args.model,
        args.attribute.as_deref(),
    )?;
    let perception_ckpt = perception_dir.join("checkpoint.safetensors");
    let attribute_dir = match (&args.attribute, args.ablation) {
        (_, Ablation::NoAttributeModule | Ablation::NoAttrPretrain) => None,
        (given, a) => Some(ensure_attribute(
            &out,
            given.as_deref(),
            a == Ablation::NoAttrTransformer,
            &args.dataset,
            &args.model,
        )?),
    };
    // Without the text encoder the policy reads the words of the seen instructions (the
    // ones it trains on); only this ablation reads the dataset here, so feature shards and
    // --features-only runs still need it only to collect missing trajectories.
    let words = match args.ablation {
        Ablation::NoTextEncoder => {
            let dataset = args.dataset()?;
            let v = Vocabulary::from_texts(
                dataset
                    .split(ddn_dataset::Split::Seen)
                    .map(|d| d.text.as_str()),
            )?;
            // How much of the unseen instructions the bags can say (the rest is dropped).
            let (known, all) = dataset
                .split(ddn_dataset::Split::Unseen)
                .map(|d| v.coverage(&d.text))
                .fold((0, 0), |(k, a), (dk, da)| (k + dk, a + da));
            note!(
                "the policy reads bags over {} words of the seen instructions; they know {known} of the {all} words of the unseen instructions ({:.1}%)",
                v.len(),
                100.0 * known as f64 / all.max(1) as f64
            );
            Some(v)
        }
        _ => None,
    };
    let proposals = args.boxes.proposals();
    // What the identities of a segmentation-box run add (runs on the learned boxes add
    // nothing, so they keep the identities and store names they had).
    let boxes_tag = (proposals == Proposals::Segmentation).then_some("segmentation");
    let spec = AgentSpec {
        // The row says what was added to the method: the in-view head (a training-only
        // loss, so not starred), the segmentation boxes (privileged, starred).
        name: format!(
            "{}{}{}{}",
            args.ablation.agent_name(),
            if proposals == Proposals::Segmentation {
                ", segmentation boxes*"
            } else {
                ""
            },
            if args.aux_in_view.is_some() {
                " + in-view head"
            } else {
                ""
            },
            if args.instructions == InstructionsArg::Wide {
                " + wide instructions"
            } else {
                ""
            }
        ),
        ablation: args.ablation,
        perception: std::path::absolute(&perception_ckpt)?,
        attribute: attribute_dir
            .as_ref()
            .map(|d| std::path::absolute(d.join(BEST_FILE)))
            .transpose()?,
        attribute_seed: (args.ablation == Ablation::NoAttrPretrain).then_some(args.seed),
        uses_attribute_module: args.ablation != Ablation::NoAttributeModule,
        text_encoder: encoder.id().to_owned(),
        text_dim: encoder.dim(),
        clip_crops: args.crops == CropsArg::Clip,
        boxes: proposals,
        words,
        dataset: args.dataset.describe(),
        instructions: args.instructions,
        acting: args.acting,
    };
    if spec.clip_crops && encoder.clip().is_none() {
        bail!(
            "--crops clip embeds the proposals with CLIP's image tower: --model must name a CLIP folder (config.json with text_config, model.safetensors, tokenizer.json), not {}",
            encoder.id()
        );
    }
    if let Some(p) = &spec.attribute {
        let cfg = AttributeModule::load(p, &device)
            .with_context(|| format!("cannot load {}", p.display()))?;
        let is_mlp = matches!(cfg.config().backbone, ddn_attribute::Backbone::Mlp { .. });
        if is_mlp != (args.ablation == Ablation::NoAttrTransformer) {
            bail!(
                "{}: an attribute module of the {} preset, but --ablation {} wants the {} preset",
                p.display(),
                if is_mlp { "mlp" } else { "paper" },
                serde_json::to_value(args.ablation)?.as_str().unwrap_or("?"),
                if is_mlp { "paper" } else { "mlp" }
            );
        }
    }
    let step_enc = step_encoder(&spec, encoder.clip(), &device)?;
    let shape = StoreShape {
        k: step_enc.k(),
        slot_dim: step_enc.slot_dim(),
        global_dim: step_enc.global_dim(),
        demand_dim: encoder.dim(),
    };

    let train_dir = args
        .trajectories
        .clone()
        .unwrap_or_else(|| out.join("trajectories"));
    let train = trajectories(&train_dir, "train", episodes, args.houses, args.seed, &args)?;
    let val_dir = out.join("val-trajectories");
    let val = trajectories(
        &val_dir,
        "val",
        args.val_trajectories,
        200,
        args.seed,
        &args,
    )?;
    if let Some(n) = args.first
        && n > train.len()
    {
        bail!(
            "--first {n}: {} holds {} training trajectories; give at most {}",
            train_dir.join(TRAJECTORIES_FILE).display(),
            train.len(),
            train.len()
        );
    }
    let train_fp = fingerprint_file(&train_dir.join(TRAJECTORIES_FILE))?;
    let val_fp = fingerprint_file(&val_dir.join(TRAJECTORIES_FILE))?;
    let perception_fp = fingerprint_front_end(&perception_ckpt)?;
    let attribute_fp = match &spec.attribute {
        Some(p) => fingerprint_file(p)?,
        None if spec.uses_attribute_module => format!("untrained paper module, seed {}", args.seed),
        None => "none".to_owned(),
    };
    // The proposals' depth is an input only when asked for, and the front end predicts it.
    let front_end_depth = step_enc.front_end().config().depth;
    if args.proposal_depth && !front_end_depth {
        bail!(
            "--proposal-depth needs a front end with the depth head, and {} has none: train one with this release's `ddn train perception`",
            perception_ckpt.display()
        );
    }
    let model = PolicyConfig {
        proposal_depth: args.proposal_depth,
        words: spec.words.as_ref().map(|v| v.config(WordsConfig::HIDDEN)),
        aux_in_view: args.aux_in_view.is_some(),
        ..PolicyConfig::preset(
            match args.preset {
                PolicyPreset::Quick => "quick",
                PolicyPreset::Paper => "paper",
            },
            shape.slot_dim,
            shape.demand_dim,
            shape.global_dim,
            shape.k,
        )?
    };
    let train_cfg = PolicyTrainConfig {
        epochs,
        batch: args.batch,
        lr: args.lr,
        warmup: 20,
        seed: args.seed,
        inflection_weighting: true,
        aux_weight: args.aux_in_view.unwrap_or(0.0),
    };
    train_cfg.validate()?;
    // The feature stores carry their own identity; a features-only run has no other state.
    if !args.features_only {
        let mut identity = json!({
                "command": "train policy",
                "ddn_version": env!("CARGO_PKG_VERSION"),
                "preset": args.preset,
                "ablation": args.ablation,
                "model": model,
                "training": train_cfg,
                "trajectories": train_fp,
                "val_trajectories": val_fp,
                "perception": perception_fp,
                "attribute": attribute_fp,
                "text_encoder": encoder.id(),
                "crops": spec.clip_crops.then_some("clip"),
                "camera": args.size,
                "val_episodes": args.val_episodes,
                "eval_every": args.eval_every,
                "acting": args.acting,
                // Not the number of rounds: a rerun with more rounds continues the run
                // (rounds are sequential and each is checkpointed).
                "dagger": {"episodes": args.dagger_episodes, "epochs": args.dagger_epochs},
                "dataset": args.dataset.describe(),
        });
        // Only a learning-curve point says so, so full-set runs keep their identity.
        if let Some(n) = args.first {
            identity["first"] = json!(n);
        }
        if let Some(b) = boxes_tag {
            identity["boxes"] = json!(b);
        }
        if let Some(v) = &spec.words {
            identity["words"] = json!(v.fingerprint());
        }
        if args.instructions != InstructionsArg::Seen {
            identity["instructions"] = json!(args.instructions);
        }
        check_identity(&out, &identity)?;
        write_atomic(&out.join(AGENT_FILE), &serde_json::to_string_pretty(&spec)?)?;
    }

    // The feature stores (computed once, resumable shard by shard).
    let t_feat = Instant::now();
    let store_id = |fp: &str| {
        let mut id = json!({"trajectories": fp, "perception": perception_fp, "attribute": attribute_fp,
               "slots": step_enc.kind(), "text_encoder": encoder.id(), "camera": args.size});
        // Only CLIP-crop stores say so, so the stores of earlier runs keep their names.
        if spec.clip_crops {
            id["crops"] = json!("clip");
        }
        // Stores of a depth-headed front end hold the proposals' depth since
        // ddn-features/3; named apart from the older ones, which hold none.
        if front_end_depth {
            id["proposal_depth"] = json!(true);
        }
        if let Some(b) = boxes_tag {
            id["boxes"] = json!(b);
        }
        // Each store's demand features are its own trajectories' demands, encoded as one
        // set. A text's vector depends on its batch mates (padding changes its last bits),
        // so a validation store encoded beside one run's training demands held other bits
        // than the same store (same name) encoded beside another run's.
        id["demands"] = json!("own set");
        id.to_string()
    };
    let features_dir = args
        .features
        .clone()
        .unwrap_or_else(|| args.out.join("features"));
    // Named by its inputs, so runs that share a --features folder share the stores they have
    // in common and keep apart the ones they do not.
    let store_dir = |name: &str, id: &str| {
        let key = format!("{:016x}", fnv64_words(FNV_OFFSET, id.as_bytes()));
        features_dir.join(format!("{name}-{}", &key[..12]))
    };
    // A store of `ts`: built whole, or only `part`'s files (how many trajectories they hold).
    enum Built {
        Whole(FeatureStore),
        Part(usize),
    }
    // The houses of the trajectories, generated once for the stores and the in-view targets.
    let (train_traj_houses, val_traj_houses) = (houses_of(&train)?, houses_of(&val)?);
    let make = |name: &str,
                ts: &[Trajectory],
                houses: &HouseSet,
                fp: &str,
                part: Option<ddn_policy::shard::Shard>|
     -> Result<Built> {
        let pb = bar(
            part.map_or(ts.len(), |s| ts.len().div_ceil(s.count)) as u64,
            name,
        );
        let id = store_id(fp);
        let dir = store_dir(name, &id);
        // The store's own set (read from the text cache once encoded).
        let own = demand_table(&encoder, ts.iter().map(|t| t.demand.as_str()))?;
        let compute = |r: std::ops::Range<usize>| {
            featurize(&ts[r], houses, camera, &step_enc, proposals, &own)
        };
        let progress = |done: usize| pb.set_position(done as u64);
        let built = match part {
            Some(s) => Built::Part(build_store_shard(
                &dir,
                &id,
                shape,
                ts.len(),
                s,
                &compute,
                &progress,
            )?),
            None => Built::Whole(build_store(
                &dir,
                &id,
                shape,
                ts.len(),
                args.slots,
                &compute,
                &progress,
            )?),
        };
        pb.finish_and_clear();
        Ok(built)
    };
    if let Some(s) = shard {
        let mut held = Vec::new();
        for (name, ts, houses, fp) in [
            ("train", &train, &train_traj_houses, &train_fp),
            ("val", &val, &val_traj_houses, &val_fp),
        ] {
            let n = match make(name, ts, houses, fp, Some(s))? {
                Built::Part(n) => n,
                Built::Whole(store) => store.trajectories.len(),
            };
            held.push(format!("{name} {n}/{}", ts.len()));
        }
        let doc = json!({"shard": s.to_string(), "stores": held, "features_s": t_feat.elapsed().as_secs_f64()});
        write_atomic(&out.join("done.json"), &serde_json::to_string_pretty(&doc)?)?;
        note!(
            "features shard {s}: trajectories {} in {:.1} s into {}; a run without --shard reads every shard's files",
            held.join(", "),
            t_feat.elapsed().as_secs_f64(),
            features_dir.display()
        );
        return Ok(());
    }
    let make_store =
        |name: &str, ts: &[Trajectory], houses: &HouseSet, fp: &str| -> Result<FeatureStore> {
            match make(name, ts, houses, fp, None)? {
                Built::Whole(store) => Ok(store),
                Built::Part(_) => {
                    bail!("{name}: part of a store was built where the whole was asked for")
                }
            }
        };
    let mut train_store = make_store("train", &train, &train_traj_houses, &train_fp)?;
    let mut val_store = make_store("val", &val, &val_traj_houses, &val_fp)?;
    let feat_s = t_feat.elapsed().as_secs_f64();
    note!(
        "features: {} training trajectories ({} steps), {} validation ({} steps) in {feat_s:.1} s",
        train_store.trajectories.len(),
        train_store.steps(),
        val_store.trajectories.len(),
        val_store.steps()
    );
    if args.features_only {
        let doc = json!({
            "training_trajectories": train_store.trajectories.len(),
            "training_steps": train_store.steps(),
            "validation_trajectories": val_store.trajectories.len(),
            "validation_steps": val_store.steps(),
            "features_s": feat_s,
            "store": features_dir,
        });
        write_atomic(
            &out.join("features.json"),
            &serde_json::to_string_pretty(&doc)?,
        )?;
        return Ok(());
    }

    // Without the text encoder the stores' demand inputs become the bags of the words.
    let mut train_store_id = store_id(&train_fp);
    if let Some(v) = &spec.words {
        let bag = |store: &mut FeatureStore, ts: &[Trajectory]| -> Result<()> {
            let pairs: Vec<(&str, &str)> = ts
                .iter()
                .map(|t| (t.id.as_str(), t.demand.as_str()))
                .collect();
            Ok(v.bag_store(store, &pairs)?)
        };
        bag(&mut train_store, &train)?;
        bag(&mut val_store, &val)?;
        train_store_id = format!("{train_store_id} words {}", v.fingerprint());
    }

    // Closed-loop validation episodes in validation houses.
    let val_houses = HouseSet::lazy(
        (0..200).map(|i| HouseSplit::Val.seed(i)),
        &GeneratorConfig::default(),
    );
    let dataset = args.dataset()?;
    // The in-view head's targets, from the instance ids at the stored poses (privileged,
    // so training data only; the acting agent never reads the head).
    let (mut train_in_view, val_in_view) = match args.aux_in_view {
        None => (None, None),
        Some(_) => {
            let t = Instant::now();
            let label = |ts: &[Trajectory], houses: &HouseSet| -> Result<Vec<Vec<u8>>> {
                Ok(in_view_labels(
                    ts,
                    houses,
                    &dataset,
                    camera,
                    IN_VIEW_PIXELS,
                )?)
            };
            let (tr, va) = (
                label(&train, &train_traj_houses)?,
                label(&val, &val_traj_houses)?,
            );
            let share = |l: &[Vec<u8>]| {
                let (p, n) = l
                    .iter()
                    .flatten()
                    .fold((0usize, 0usize), |(p, n), &v| (p + usize::from(v), n + 1));
                100.0 * p as f64 / n.max(1) as f64
            };
            note!(
                "in-view targets: a satisfying object shows {IN_VIEW_PIXELS}+ pixels in {:.1}% of the training steps and {:.1}% of the validation steps ({:.1} s)",
                share(&tr),
                share(&va),
                t.elapsed().as_secs_f64()
            );
            (Some(tr), Some(va))
        }
    };
    let val_eps = validation_episodes(
        &dataset,
        &val_houses,
        HouseSplit::Val,
        200,
        args.val_episodes,
        args.seed,
    )?;
    // The demands of closed-loop validation and DAgger's rollouts: the trajectories', then
    // the validation episodes'.
    let mut all_demands = demand_table(
        &encoder,
        train.iter().chain(&val).map(|t| t.demand.as_str()),
    )?
    .0;
    all_demands.extend(demand_table(&encoder, val_eps.iter().map(|e| e.demand.as_str()))?.0);
    let demand_feats: Arc<dyn ddn_policy::learned::DemandFeatures> =
        Arc::new(DemandTable(all_demands));

    let words = spec.words.clone().map(Arc::new);
    let ctx = Phase {
        out: &out,
        device: &device,
        val_store: &val_store,
        val_in_view: val_in_view.as_deref(),
        val_eps: &val_eps,
        val_houses: &val_houses,
        camera,
        step_enc: &step_enc,
        proposals,
        demands: demand_feats.clone(),
        words: words.clone(),
        name: &spec.name,
        acting: args.acting.acting(),
        eval_every: args.eval_every,
        stop_at: args.stop_at,
    };
    // A learning-curve point trains on a prefix of the whole set's store.
    if let Some(n) = args.first {
        train_store.trajectories.truncate(n);
        if let Some(tr) = &mut train_in_view {
            tr.truncate(n);
        }
        train_store_id = format!("{train_store_id} first {n}");
        note!(
            "training on the first {n} trajectories ({} steps)",
            train_store.steps()
        );
    }
    let t_train = Instant::now();
    let mut timings = Timings::default();
    // One copy of the training data, shared by each phase's trainer and the DAgger aggregate.
    let train_store = Arc::new(train_store);
    let mut trainer = PolicyTrainer::new(
        &model,
        train_cfg.clone(),
        Arc::clone(&train_store),
        train_store_id.clone(),
        &device,
    )?;
    if let Some(tr) = &train_in_view {
        trainer = trainer.with_in_view(tr.clone())?;
    }
    let Some(bc) = ctx.run(&mut trainer, "bc", &mut timings)? else {
        return Ok(());
    };
    let mut phases = vec![
        json!({"phase": "behaviour cloning", "trajectories": train_store.trajectories.len(), "best": bc}),
    ];
    let mut current = trainer;
    let mut best_nsr = bc.nsr;
    std::fs::copy(out.join("bc-best.safetensors"), out.join(POLICY_BEST))
        .with_context(|| format!("cannot write {}", out.join(POLICY_BEST).display()))?;

    // DAgger rounds: the current policy drives fresh training episodes, the expert labels
    // every pose it visits, and training continues on everything gathered so far.
    let mut aggregate = train_store;
    if args.dagger > 0 {
        let train_houses = HouseSet::lazy(
            (0..args.houses).map(|i| HouseSplit::Train.seed(i)),
            &GeneratorConfig::default(),
        );
        for round in 1..=args.dagger {
            let t_round = Instant::now();
            let eps = validation_episodes(
                &dataset,
                &train_houses,
                HouseSplit::Train,
                args.houses,
                args.dagger_episodes,
                args.seed ^ (round as u64) << 32,
            )?;
            let table = demand_feats_map(&demand_feats, &encoder, &eps)?;
            let models = Arc::new(DdnModels::new(
                step_enc.clone(),
                proposals,
                current.policy().clone(),
                Arc::new(DemandTable(table)),
                words.clone(),
                device.clone(),
            )?);
            // The policy's weights by content: the file's bytes are not a fingerprint, as
            // safetensors writes its metadata in a hash map's order, which changes from one
            // process to the next (a resumed run would not find its own rounds).
            current.save_policy(&out.join(format!("dagger-{round}-policy.safetensors")))?;
            let weights_fp = fingerprint_params(current.params())?;
            let mut id = json!({"dagger_round": round, "policy": weights_fp, "episodes": args.dagger_episodes,
                            "perception": perception_fp, "attribute": attribute_fp, "slots": step_enc.kind()});
            if let Some(b) = boxes_tag {
                id["boxes"] = json!(b);
            }
            // A words run's rounds are told apart by the weights' fingerprint, which covers
            // the words MLP's variables (a text policy has none).
            let id = id.to_string();
            let round_dir = features_dir.join(format!("dagger-{round}-{}", &weights_fp[..8]));
            let pb = bar(eps.len() as u64, "DAgger rollouts");
            let gathered = {
                let eps = &eps;
                let houses = &train_houses;
                let models = &models;
                build_store(
                    &round_dir,
                    &id,
                    // What the policy reads of the demand: the bag of words of a policy
                    // without the text encoder.
                    StoreShape {
                        demand_dim: model.demand_input(),
                        ..shape
                    },
                    eps.len(),
                    args.slots,
                    &|r| Ok(dagger_trajectories(&eps[r], houses, camera, models)?.0),
                    &|done| pb.set_position(done as u64),
                )?
            };
            pb.finish_and_clear();
            let steps = gathered.steps();
            // The in-view head trains on the targets the rollouts recorded; a store of
            // rollouts that did not record them (an older build's) is refused by name.
            if let Some(tr) = &mut train_in_view {
                for t in &gathered.trajectories {
                    tr.push(t.in_view.clone().with_context(|| {
                        format!(
                            "{}: trajectory {} has no in-view targets (a store written before DAgger recorded them); delete the folder to recompute it",
                            round_dir.display(),
                            t.id
                        )
                    })?);
                }
            }
            // The trainer before lets go of the aggregate, so it grows in place instead of
            // being copied (a copy per trainer was most of the stage's peak memory).
            let (_, warm) = current.into_policy();
            let mut grown = Arc::unwrap_or_clone(aggregate);
            grown.trajectories.extend(gathered.trajectories);
            aggregate = Arc::new(grown);
            let rollout_s = t_round.elapsed().as_secs_f64();
            timings.dagger_rollouts_s += rollout_s;
            note!(
                "DAgger round {round}: {} episodes, {steps} labelled steps in {rollout_s:.1} s; training on {} trajectories",
                eps.len(),
                aggregate.trajectories.len()
            );
            let cfg = PolicyTrainConfig {
                epochs: args.dagger_epochs,
                ..train_cfg.clone()
            };
            let mut next = PolicyTrainer::new(
                &model,
                cfg,
                Arc::clone(&aggregate),
                format!("{train_store_id}+{id}"),
                &device,
            )?;
            next.warm_start(&warm)?;
            if let Some(tr) = &train_in_view {
                next = next.with_in_view(tr.clone())?;
            }
            let Some(b) = ctx.run(&mut next, &format!("dagger-{round}"), &mut timings)? else {
                return Ok(());
            };
            phases.push(json!({"phase": format!("DAgger round {round}"), "trajectories": aggregate.trajectories.len(), "rollout_s": rollout_s, "best": b}));
            if b.nsr > best_nsr {
                best_nsr = b.nsr;
                std::fs::copy(
                    out.join(format!("dagger-{round}-best.safetensors")),
                    out.join(POLICY_BEST),
                )?;
            }
            current = next;
        }
    }
    let train_s =
        t_train.elapsed().as_secs_f64() - timings.validation_s - timings.dagger_rollouts_s;
    let doc = json!({
        "agent": spec.name,
        "best_validation_nsr": best_nsr,
        "validation_episodes": val_eps.len(),
        "training_trajectories": train.len(),
        "dagger_rounds": args.dagger,
        "phases": phases,
        "features_s": feat_s,
        "training_s": train_s,
        "validation_s": timings.validation_s,
        "dagger_rollouts_s": timings.dagger_rollouts_s,
    });
    write_atomic(&out.join("eval.json"), &serde_json::to_string_pretty(&doc)?)?;
    out!(
        "{}: best closed-loop validation NSR {best_nsr:.3} ({} episodes); features {feat_s:.1} s, training {train_s:.1} s, validation {:.1} s, DAgger rollouts {:.1} s; whole command {:.1} s; wrote {}",
        spec.name,
        val_eps.len(),
        timings.validation_s,
        timings.dagger_rollouts_s,
        t0.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

/// Demand features for `eps` added to those already encoded.
fn demand_feats_map(
    known: &Arc<dyn ddn_policy::learned::DemandFeatures>,
    encoder: &crate::text_model::TextModel,
    eps: &[ddn_sim_bridge::Episode],
) -> Result<HashMap<String, Vec<f32>>> {
    let mut map = HashMap::new();
    let mut missing = Vec::new();
    for e in eps {
        match known.feature(&e.demand) {
            Ok(v) => {
                map.insert(e.demand.clone(), v);
            }
            Err(_) => missing.push(e.demand.as_str()),
        }
    }
    map.extend(demand_table(encoder, missing)?.0);
    Ok(map)
}

/// Seconds spent outside the optimiser.
#[derive(Default)]
struct Timings {
    validation_s: f64,
    dagger_rollouts_s: f64,
}

/// The best validated epoch of a phase.
#[derive(Clone, Copy, Debug, Serialize)]
struct PhaseBest {
    epoch: usize,
    nsr: f32,
    accuracy: f32,
}

/// What a training phase (behaviour cloning, a DAgger round) validates against.
struct Phase<'a> {
    out: &'a Path,
    device: &'a candle_core::Device,
    val_store: &'a FeatureStore,
    /// The validation trajectories' in-view targets, for a policy with the in-view head.
    val_in_view: Option<&'a [Vec<u8>]>,
    val_eps: &'a [ddn_sim_bridge::Episode],
    val_houses: &'a HouseSet,
    camera: CameraConfig,
    step_enc: &'a StepEncoder,
    proposals: Proposals,
    demands: Arc<dyn ddn_policy::learned::DemandFeatures>,
    words: Option<Arc<Vocabulary>>,
    name: &'a str,
    acting: Acting,
    eval_every: usize,
    stop_at: Option<usize>,
}

impl Phase<'_> {
    /// Trains `trainer` to its end (resuming from `{tag}-checkpoint.safetensors`), validating
    /// after each epoch (closed loop every `eval_every` epochs and after the last), keeping
    /// the best closed-loop weights as `{tag}-best.safetensors`, the logs as
    /// `{tag}-log.jsonl` / `{tag}-validation.jsonl` and the curves as `{tag}-curves.png`.
    /// None when paused by --stop-at.
    fn run(
        &self,
        trainer: &mut PolicyTrainer,
        tag: &str,
        timings: &mut Timings,
    ) -> Result<Option<PhaseBest>> {
        let out = self.out;
        let ckpt = out.join(format!("{tag}-checkpoint.safetensors"));
        if ckpt.exists() {
            trainer.resume(&ckpt)?;
            note!("{tag}: resuming at step {}", trainer.steps_done());
        }
        let pb = bar(trainer.total_steps() as u64, tag);
        pb.set_position(trainer.steps_done() as u64);
        let first = trainer.steps_done();
        let t = Instant::now();
        let mut val_s = 0.0;
        let per = trainer.steps_per_epoch();
        while !trainer.finished() && self.stop_at.is_none_or(|s| trainer.steps_done() < s) {
            let e = trainer.step()?;
            pb.set_position(e.step as u64);
            pb.set_message(format!("loss {:.3} acc {:.2}", e.loss, e.accuracy));
            if !e.step.is_multiple_of(per) {
                continue;
            }
            let epoch = e.step / per;
            let tv = Instant::now();
            let (off, in_view) = offline_scores_and_in_view(
                trainer.policy(),
                self.val_store,
                self.val_in_view,
                self.device,
            )?;
            let (loss, accuracy, done_recall) = (off.loss, off.accuracy, off.recall[5]);
            let (nsr, nsr_other) = if epoch.is_multiple_of(self.eval_every) || trainer.finished() {
                let models = Arc::new(DdnModels::new(
                    self.step_enc.clone(),
                    self.proposals,
                    trainer.policy().clone(),
                    self.demands.clone(),
                    self.words.clone(),
                    self.device.clone(),
                )?);
                let other = match self.acting {
                    Acting::Greedy => Acting::Sample,
                    Acting::Sample | Acting::SampleMoves => Acting::Greedy,
                };
                let mut nsr = [0f32; 2];
                for (n, acting) in nsr.iter_mut().zip([self.acting, other]) {
                    let (v, records) =
                        closed_loop(self.val_eps, self.val_houses, self.camera, |e| {
                            DdnAgent::with_acting(
                                self.name.to_owned(),
                                models.clone(),
                                acting,
                                ddn_dataset::hash::keyed_seed(0, &e.id),
                            )
                        })?;
                    *n = v;
                    let done = records.iter().filter(|r| r.called_done).count();
                    let steps: u32 = records.iter().map(|r| r.steps).sum();
                    tracing::info!(
                        "{tag} epoch {epoch}, {acting:?}: NSR {v:.3}, Done called in {done} of {} episodes, {:.1} steps on average",
                        records.len(),
                        f64::from(steps) / records.len().max(1) as f64
                    );
                }
                (Some(nsr[0]), Some(nsr[1]))
            } else {
                (None, None)
            };
            val_s += tv.elapsed().as_secs_f64();
            let best = best_of(trainer.validation());
            trainer.push_validation(ValidationEntry {
                epoch,
                loss,
                accuracy,
                done_recall,
                nsr,
                nsr_other,
                in_view,
            });
            let closed = nsr.zip(nsr_other).map_or(String::new(), |(n, o)| {
                format!(
                    ", closed-loop NSR {n:.3} ({:?}; {o:.3} the other way; {} episodes)",
                    self.acting,
                    self.val_eps.len()
                )
            });
            crate::args::note_above(
                &pb,
                format_args!(
                    "{tag} epoch {epoch}: train loss {:.3}, validation loss {loss:.3}, action accuracy {accuracy:.3}, Done recall {done_recall:.3}{}{closed}",
                    e.loss,
                    in_view.map_or(String::new(), |v| format!(
                        ", in view: accuracy {:.3} (positives {:.3}), recall {:.3}",
                        v.accuracy, v.positives, v.recall
                    ))
                ),
            );
            if let Some(n) = nsr
                && best.is_none_or(|b| (n, accuracy) > (b.nsr, b.accuracy))
            {
                trainer.save_policy(&out.join(format!("{tag}-best.safetensors")))?;
            }
            save(trainer, out, tag)?;
        }
        save(trainer, out, tag)?;
        pb.finish_and_clear();
        timings.validation_s += val_s;
        let trained = trainer.steps_done() - first;
        if trained > 0 {
            let s = t.elapsed().as_secs_f64() - val_s;
            note!(
                "{tag}: trained {trained} steps in {s:.1} s ({:.2} steps/s) plus {val_s:.1} s of validation",
                trained as f64 / s.max(1e-9)
            );
        }
        if !trainer.finished() {
            note!(
                "paused at {tag} step {} of {}; run the same command to resume",
                trainer.steps_done(),
                trainer.total_steps()
            );
            return Ok(None);
        }
        crate::plots::policy_curves(
            &out.join(format!("{tag}-curves.png")),
            trainer.log(),
            trainer.validation(),
            per,
        )?;
        Ok(best_of(trainer.validation()))
    }
}

/// The best closed-loop validated epoch (ties: higher accuracy, then the earlier).
fn best_of(v: &[ValidationEntry]) -> Option<PhaseBest> {
    v.iter()
        .filter_map(|e| {
            e.nsr.map(|nsr| PhaseBest {
                epoch: e.epoch,
                nsr,
                accuracy: e.accuracy,
            })
        })
        .fold(None, |b: Option<PhaseBest>, x| match b {
            Some(b) if (b.nsr, b.accuracy) >= (x.nsr, x.accuracy) => Some(b),
            _ => Some(x),
        })
}

fn save(trainer: &PolicyTrainer, out: &Path, tag: &str) -> Result<()> {
    trainer.save_checkpoint(&out.join(format!("{tag}-checkpoint.safetensors")))?;
    let mut text = String::new();
    for e in trainer.log() {
        text.push_str(&serde_json::to_string(e)?);
        text.push('\n');
    }
    write_atomic(&out.join(format!("{tag}-log.jsonl")), &text)?;
    let mut text = String::new();
    for e in trainer.validation() {
        text.push_str(&serde_json::to_string(e)?);
        text.push('\n');
    }
    write_atomic(&out.join(format!("{tag}-validation.jsonl")), &text)
}

/// The models of a policy run folder, for evaluation; `text` is the text encoder the caller
/// loaded (its CLIP model embeds the crops of a `--crops clip` run).
pub fn load_agent(
    dir: &Path,
    weights: &str,
    text_model: &crate::text_model::TextModel,
    device: &candle_core::Device,
) -> Result<(AgentSpec, StepEncoder, ddn_policy::learned::DdnPolicy)> {
    let spec_path = dir.join(AGENT_FILE);
    let text = std::fs::read_to_string(&spec_path).with_context(|| {
        format!(
            "cannot read {}; --checkpoint names a folder written by `ddn train policy`",
            spec_path.display()
        )
    })?;
    let spec: AgentSpec = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an agent spec", spec_path.display()))?;
    let best = dir.join(format!("{weights}.safetensors"));
    let policy = ddn_policy::learned::train::load_policy(&best, device).with_context(|| {
        format!(
            "cannot load the policy {}; has the run finished a validated epoch?",
            best.display()
        )
    })?;
    let enc = step_encoder(&spec, text_model.clip(), device)?;
    let c = policy.config();
    // The words the bags stand for must be the weights' own, not only as many: the config
    // the run's vocabulary gives must be the weights' one.
    let wants = c.words.as_ref();
    let given = spec
        .words
        .as_ref()
        .map(|v| v.config(wants.map_or(WordsConfig::HIDDEN, |w| w.hidden)));
    if wants != given.as_ref() {
        let reads = |w: &WordsConfig| {
            format!(
                "bags of {} words (vocabulary {})",
                w.vocabulary, w.fingerprint
            )
        };
        bail!(
            "{}: a policy reading {}, but {} gives {}",
            best.display(),
            wants.map_or_else(|| "the text feature".to_owned(), reads),
            spec_path.display(),
            given
                .as_ref()
                .map_or_else(|| "no vocabulary".to_owned(), reads)
        );
    }
    if (c.k, c.slot_dim, c.global_dim) != (enc.k(), enc.slot_dim(), enc.global_dim()) {
        bail!(
            "{}: a policy for k {}, slots {}, global {}, but its front end and attribute module give {}, {}, {}",
            best.display(),
            c.k,
            c.slot_dim,
            c.global_dim,
            enc.k(),
            enc.slot_dim(),
            enc.global_dim()
        );
    }
    Ok((spec, enc, policy))
}

/// Its checkpoint's fingerprint, for the evaluation run's identity.
pub fn checkpoint_fingerprint(dir: &Path, weights: &str) -> Result<String> {
    fingerprint_file(&dir.join(format!("{weights}.safetensors")))
}

/// `ddn validate`: the closed-loop NSR of a policy run's weights on the validation-house
/// episodes its training validated on, for each way of acting (for choosing one; test
/// houses are never used for that).
#[derive(Debug, Args)]
pub struct ValidateArgs {
    /// The policy run folder.
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
    /// Which weights (best, bc-best, dagger-N-best).
    #[arg(long, default_value = "best", value_parser = crate::eval_cmd::parse_weights)]
    weights: String,
    /// Validation-house episodes (1..=2000).
    #[arg(long, default_value_t = 40, value_parser = RangedU64ValueParser::<usize>::new().range(1..=2000))]
    episodes: usize,
    /// Seed of the episode draw (the training run's --seed draws the same episodes).
    #[arg(long, default_value_t = 2023)]
    seed: u64,
    /// The instructions of the episodes: the training ones (`seen`, as the training run's
    /// own validation), or `held-out`: those of the attribute-val split that are neither
    /// seen nor unseen, instructions the policy never trained on and the test lists never
    /// use, where a choice's hold on new instructions shows (or `wide`, those `--instructions
    /// wide` trains on). Repeatable: each set draws --episodes episodes, every row runs on
    /// all of them, and its NSR (and the choice) pools them; each set's NSR is reported
    /// too. Default: seen.
    #[arg(long, value_enum)]
    instructions: Vec<InstructionsArg>,
    /// The ways of acting to run (repeatable; default all three). The training run's own
    /// closed-loop validation acts by its --acting, greedy by default.
    #[arg(long, value_enum)]
    acting: Vec<ActingArg>,
    /// Gates on the Done to compare (repeatable): `none`, or `score=S[,depth=D][,p=P]` as
    /// `ddn eval --done-gate` takes it. Default: none. Each way of acting runs with each.
    #[arg(long, value_name = "GATE", value_parser = parse_gate)]
    done_gate: Vec<Option<ddn_policy::learned::DoneGate>>,
    /// The agent to validate: the run's policy, or the modular explorer on the run's front
    /// end and attribute module (beyond the paper), which runs once for each --explore.
    #[arg(long, value_enum, default_value_t = ValidateAgent::Ddn)]
    agent: ValidateAgent,
    /// The explorer's thresholds to compare (repeatable, with --agent explore):
    /// `score=S[,depth=D][,p=P][,vg=C][,approach=A][,floor=F][,map=M]`, as `ddn eval
    /// --explore` takes them.
    #[arg(long, value_name = "CONFIG")]
    explore: Vec<ddn_policy::learned::ExploreConfig>,
    /// A selector run (`ddn train grounding`) whose pick's confidence the explorer's `vg=`
    /// tests (with --agent explore), or whose confidence --learned-stop reads.
    #[arg(long, value_name = "DIR")]
    grounding: Option<PathBuf>,
    /// Learned stops to compare (repeatable, with --grounding DIR of an abstaining
    /// selector): `none`, or the confidence C in 0..=1 at which the selector calls Done,
    /// as `ddn eval --learned-stop` takes it. Each way of acting and gate runs with each
    /// (give the policy `--done-gate never` to leave the stop to the selector alone).
    #[arg(long, value_name = "C", value_parser = parse_stop)]
    learned_stop: Vec<Option<f32>>,
    /// Stop checks to compare (repeatable, with --grounding DIR of an abstaining
    /// selector): `none`, or the confidence C the selector needs for the policy's Done to
    /// stand, as `ddn eval --stop-check` takes it. Each row above runs with each.
    #[arg(long, value_name = "C", value_parser = parse_stop)]
    stop_check: Vec<Option<f32>>,
    /// Frame size of the camera, square (16..=1024).
    #[arg(long, default_value_t = 300, value_parser = RangedU64ValueParser::<u32>::new().range(crate::eval_cmd::SIZES))]
    size: u32,
    /// The text encoder's folder.
    /// A sentence-transformers BERT folder (the default all-MiniLM-L6-v2) or a Hugging
    /// Face CLIP folder (config.json with text_config, model.safetensors, tokenizer.json).
    #[arg(long, value_name = "DIR", default_value = ddn_attribute::DEFAULT_MODEL_DIR)]
    model: PathBuf,
    /// Also write the table as DIR/validation.json and the best row (the highest NSR; a
    /// tie goes to the row listed first) as DIR/choice.json, which `ddn eval --choice`
    /// reads: list `none` first to keep the ungated policy unless a gate beats it.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    #[command(flatten)]
    dataset: DatasetArg,
}

/// Which instructions a command draws where it would draw the seen (training) ones.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InstructionsArg {
    /// The training instructions.
    #[default]
    Seen,
    /// The attribute-val instructions that are neither seen nor unseen.
    HeldOut,
    /// The seen and attribute-train instructions, less every unseen and every
    /// attribute-val one (beyond the paper): the language the attribute module already
    /// learns from, for training.
    Wide,
}

impl InstructionsArg {
    /// Its name on the command line (`seen`, `held-out`, `wide`).
    pub fn name(self) -> &'static str {
        match self {
            InstructionsArg::Seen => "seen",
            InstructionsArg::HeldOut => "held-out",
            InstructionsArg::Wide => "wide",
        }
    }

    /// Refuses `held-out` for a training command: those instructions are what `ddn
    /// validate --instructions held-out` holds out.
    pub fn for_training(self) -> Result<()> {
        if self == InstructionsArg::HeldOut {
            bail!(
                "--instructions held-out: those are the instructions `ddn validate --instructions held-out` holds out; train on seen or wide"
            );
        }
        Ok(())
    }

    /// `dataset` with its seen split replaced by these instructions, so that draws of seen
    /// instructions draw them; errors when there are none. An instruction whose text,
    /// trimmed and lowercased, is that of an excluded one is left out too.
    pub fn apply(self, dataset: ddn_dataset::Dataset) -> Result<ddn_dataset::Dataset> {
        use ddn_dataset::Split;
        let splits = dataset.splits();
        let (from, excluded): (Vec<Split>, Vec<Split>) = match self {
            InstructionsArg::Seen => return Ok(dataset),
            InstructionsArg::HeldOut => {
                (vec![Split::AttributeVal], vec![Split::Seen, Split::Unseen])
            }
            InstructionsArg::Wide => (
                vec![Split::Seen, Split::AttributeTrain],
                vec![Split::Unseen, Split::AttributeVal],
            ),
        };
        let text = |d: &ddn_dataset::DemandId| dataset.demand(*d).text.trim().to_lowercase();
        let out: std::collections::HashSet<String> = excluded
            .iter()
            .flat_map(|&s| splits.get(s))
            .map(text)
            .collect();
        let mut seen = std::collections::HashSet::new();
        let ids: Vec<_> = from
            .iter()
            .flat_map(|&s| splits.get(s))
            .copied()
            .filter(|d| !out.contains(&text(d)) && seen.insert(*d))
            .collect();
        let name = self.name();
        let join = |ss: &[Split], with: &str| {
            ss.iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(with)
        };
        let (from_names, excluded_names) = (join(&from, " and "), join(&excluded, " or "));
        if ids.is_empty() {
            bail!(
                "dataset {}: --instructions {name} has no instruction to draw (every one of {from_names} is also in {excluded_names})",
                dataset.name()
            );
        }
        note!(
            "{name} instructions: {} of the {} of {from_names} (less those also in {excluded_names})",
            ids.len(),
            from.iter().map(|&s| splits.get(s).len()).sum::<usize>()
        );
        let replaced = Split::ALL.iter().map(|&s| {
            let v = if s == Split::Seen {
                ids.clone()
            } else {
                splits.get(s).to_vec()
            };
            (s, v)
        });
        Ok(dataset.with_splits(ddn_dataset::Splits::new(replaced))?)
    }
}

/// Which agent `ddn validate` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ValidateAgent {
    /// The run's policy.
    Ddn,
    /// The modular explorer on the run's step encoder.
    Explore,
}

/// What `ddn validate --out DIR` writes as `DIR/choice.json`: the way of acting and the
/// Done gate with the best validation NSR, for the weights it was measured on.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Choice {
    /// The policy run folder, as given.
    pub checkpoint: String,
    /// Which weights of it.
    pub weights: String,
    /// Their fingerprint ([`checkpoint_fingerprint`]): `ddn eval --choice` refuses other
    /// weights.
    pub weights_fingerprint: String,
    pub acting: ActingArg,
    /// `score=S[,depth=D][,p=P]` or `never`, or None: no gate.
    pub done_gate: Option<String>,
    /// The learned stop's threshold (`ddn eval --learned-stop`), or None: no learned stop.
    /// Choices written before it existed have none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned_stop: Option<f32>,
    /// The stop check's threshold (`ddn eval --stop-check`), or None.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_check: Option<f32>,
    pub validation_nsr: f64,
    pub episodes: usize,
    pub seed: u64,
    /// The instructions it was measured on; choices written before the option, seen.
    #[serde(default, skip_serializing_if = "is_seen")]
    pub instructions: InstructionsArg,
    /// The other instruction sets its episodes pooled (`ddn validate --instructions` given
    /// more than once), each drawing `--episodes` of them; the NSR is the share of all.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pooled_with: Vec<InstructionsArg>,
}

fn is_seen(i: &InstructionsArg) -> bool {
    *i == InstructionsArg::Seen
}

impl Choice {
    /// Reads a `choice.json` and checks it was made for `dir`'s `weights`.
    pub fn read_for(
        path: &Path,
        dir: &Path,
        weights: &str,
    ) -> Result<(Choice, Option<ddn_policy::learned::DoneGate>)> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the choice {}", path.display()))?;
        let c: Choice = serde_json::from_str(&text).with_context(|| {
            format!(
                "{}: not a choice of `ddn validate --out` (acting, done_gate, weights_fingerprint, ...)",
                path.display()
            )
        })?;
        let gate = c
            .done_gate
            .as_deref()
            .map(|g| {
                g.parse()
                    .map_err(|e| anyhow::anyhow!("{}: done_gate {g:?}: {e}", path.display()))
            })
            .transpose()?;
        let fp = checkpoint_fingerprint(dir, weights)?;
        if fp != c.weights_fingerprint || weights != c.weights {
            bail!(
                "{}: chosen for the {} weights of {} (fingerprint {}), but this run uses the {weights} weights of {} (fingerprint {fp}); run `ddn validate --out` on them",
                path.display(),
                c.weights,
                c.checkpoint,
                c.weights_fingerprint,
                dir.display()
            );
        }
        Ok((c, gate))
    }
}

/// The values of a repeatable flag whose `none` is None, or just None when it is not
/// given (each row of `ddn validate` runs with each).
fn or_none<T: Clone>(given: &[Option<T>]) -> Vec<Option<T>> {
    if given.is_empty() {
        vec![None]
    } else {
        given.to_vec()
    }
}

/// `none` or a learned stop's threshold.
fn parse_stop(s: &str) -> std::result::Result<Option<f32>, String> {
    if s == "none" {
        Ok(None)
    } else {
        crate::eval_cmd::parse_probability(s).map(Some)
    }
}

/// `none` or a [`DoneGate`](ddn_policy::learned::DoneGate).
fn parse_gate(s: &str) -> std::result::Result<Option<ddn_policy::learned::DoneGate>, String> {
    if s == "none" {
        Ok(None)
    } else {
        s.parse().map(Some)
    }
}

pub fn validate(args: ValidateArgs) -> Result<()> {
    let t0 = Instant::now();
    let device = candle_core::Device::Cpu;
    let text = crate::text_model::TextModel::load(&args.model, &device)
        .context("cannot load the text encoder")?;
    let (spec, enc, policy) = load_agent(&args.checkpoint, &args.weights, &text, &device)?;
    let dataset = args.dataset.load()?;
    let houses = HouseSet::lazy(
        (0..200).map(|i| HouseSplit::Val.seed(i)),
        &GeneratorConfig::default(),
    );
    // The episodes of each instruction set, one after another, with the ids (and so the
    // agents' seeds) they have when validated alone: a set's share of a pooled row is the
    // row it gets alone, whatever the acting.
    let mut sets: Vec<InstructionsArg> = Vec::new();
    for &i in &args.instructions {
        if !sets.contains(&i) {
            sets.push(i);
        }
    }
    if sets.is_empty() {
        sets.push(InstructionsArg::Seen);
    }
    let mut eps = Vec::new();
    let mut spans = Vec::new();
    for &set in &sets {
        let drawn = validation_episodes(
            &set.apply(dataset.clone())?,
            &houses,
            HouseSplit::Val,
            200,
            args.episodes,
            args.seed,
        )?;
        spans.push((set, eps.len()..eps.len() + drawn.len()));
        eps.extend(drawn);
    }
    // The episodes' demand features, and the text encoder kept for a selector's.
    let demands: Vec<&str> = eps.iter().map(|e| e.demand.as_str()).collect();
    let texts = SharedTexts::loaded(text, &args.model, &demands, &device);
    let models = DdnModels::new(
        enc,
        spec.boxes,
        policy,
        texts.table()?,
        spec.words.clone().map(Arc::new),
        device.clone(),
    )?;
    if args.agent == ValidateAgent::Explore {
        if sets.len() > 1 {
            bail!("--agent explore validates one --instructions set at a time");
        }
        return validate_explorer(
            &args,
            &spec.name,
            Arc::new(models),
            &texts,
            &eps,
            &houses,
            t0,
        );
    }
    if !args.explore.is_empty() {
        bail!("--explore is for --agent explore");
    }
    let (stops, checks) = (or_none(&args.learned_stop), or_none(&args.stop_check));
    let wants_selector = stops.iter().chain(&checks).any(Option::is_some);
    let grounder = match (&args.grounding, wants_selector) {
        (Some(dir), true) => Some(crate::grounding_cmd::load_grounder(dir, &texts, &device)?.0),
        (None, false) => None,
        (Some(_), false) => {
            bail!(
                "--grounding is for --agent explore, or for the policy with --learned-stop C or --stop-check C"
            )
        }
        (None, true) => {
            bail!(
                "--learned-stop C and --stop-check C need --grounding DIR, an abstaining selector"
            )
        }
    };
    let learned = |flag: &str, c: &Option<f32>| {
        crate::eval_cmd::selector_stop(flag, *c, grounder.as_ref(), args.grounding.as_deref())
    };
    let checks: Vec<Option<ddn_policy::learned::LearnedStop>> = checks
        .iter()
        .map(|c| learned("--stop-check", c))
        .collect::<Result<_>>()?;
    let stops: Vec<Option<ddn_policy::learned::LearnedStop>> = stops
        .iter()
        .map(|c| learned("--learned-stop", c))
        .collect::<Result<_>>()?;
    let gates = or_none(&args.done_gate);
    // One set of models per gate and check (they share the encoder's and policy's weights).
    let gated: Vec<(
        Option<ddn_policy::learned::DoneGate>,
        Option<f32>,
        Arc<DdnModels>,
    )> = gates
        .iter()
        .flat_map(|&g| checks.iter().map(move |c| (g, c)))
        .map(|(g, c)| {
            let m = models.clone().with_done_gate(g)?.with_stop_check(c.clone());
            Ok((g, c.as_ref().map(|c| c.threshold()), Arc::new(m)))
        })
        .collect::<Result<_>>()?;
    let camera = CameraConfig::with_size(args.size, args.size);
    out!(
        "| {} ({}) acting | Done gate | stop check | learned stop | validation NSR | Done called | mean steps | MoveAhead | turns | looks | blocked moves | repeated blocks | positions | longest stay |",
        spec.name,
        args.weights
    );
    out!("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let actings = if args.acting.is_empty() {
        vec![ActingArg::Greedy, ActingArg::Sample, ActingArg::SampleMoves]
    } else {
        args.acting.clone()
    };
    let mut rows = Vec::new();
    // NSR, acting, gate, learned stop and stop check of the best row so far.
    type Best = (f64, ActingArg, Option<String>, Option<f32>, Option<f32>);
    let mut best: Option<Best> = None;
    for ((acting, (gate, check, models)), stop) in actings
        .iter()
        .flat_map(|a| gated.iter().map(move |g| (a, g)))
        .flat_map(|ag| stops.iter().map(move |s| (ag, s)))
    {
        let agent = |e: &ddn_sim_bridge::Episode| {
            DdnAgent::with_acting(
                spec.name.clone(),
                models.clone(),
                acting.acting(),
                ddn_dataset::hash::keyed_seed(0, &e.id),
            )
        };
        let (nsr, rollouts) = match stop {
            Some(s) => closed_loop_rollouts(&eps, &houses, camera, |e| {
                ddn_policy::learned::Grounded::with_stop(agent(e), s)
            })?,
            None => closed_loop_rollouts(&eps, &houses, camera, agent)?,
        };
        let gate_str = gate.map(|g| g.to_string());
        let threshold = stop.as_ref().map(|s| s.threshold());
        // The f32 share as its shortest decimal (0.05, not 0.0500000007).
        let nsr: f64 = nsr.to_string().parse().unwrap_or(f64::from(nsr));
        if best.as_ref().is_none_or(|(b, ..)| nsr > *b) {
            best = Some((nsr, *acting, gate_str.clone(), threshold, *check));
        }
        let gate = gate_str.unwrap_or_else(|| "none".to_owned());
        let stop_str = threshold.map_or("none".to_owned(), |c| c.to_string());
        let check_str = check.map_or("none".to_owned(), |c| c.to_string());
        let (mut row, cells) = validation_row(nsr, &rollouts);
        if spans.len() > 1 {
            let by: serde_json::Map<String, serde_json::Value> = spans
                .iter()
                .map(|(set, r)| {
                    let ok = navigation_successes(&rollouts[r.clone()]);
                    let share = ok as f64 / r.len().max(1) as f64;
                    (set.name().to_owned(), json!(share))
                })
                .collect();
            note!(
                "  by instructions: {}",
                by.iter()
                    .map(|(k, v)| format!("{k} {:.3}", v.as_f64().unwrap_or(0.0)))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            row["by_instructions"] = serde_json::Value::Object(by);
        }
        row["acting"] = json!(acting);
        row["done_gate"] = json!(gate);
        if let Some(c) = threshold {
            row["learned_stop"] = json!(c);
        }
        if let Some(c) = check {
            row["stop_check"] = json!(c);
        }
        rows.push(row);
        out!("| {acting:?} | {gate} | {check_str} | {stop_str} | {cells}");
    }
    if let (Some(dir), Some((nsr, acting, gate, learned_stop, stop_check))) = (&args.out, best) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let choice = Choice {
            checkpoint: args.checkpoint.display().to_string(),
            weights: args.weights.clone(),
            weights_fingerprint: checkpoint_fingerprint(&args.checkpoint, &args.weights)?,
            acting,
            done_gate: gate,
            learned_stop,
            stop_check,
            validation_nsr: nsr,
            episodes: eps.len(),
            seed: args.seed,
            instructions: sets[0],
            pooled_with: sets[1..].to_vec(),
        };
        let table = json!({
            "checkpoint": choice.checkpoint,
            "weights": choice.weights,
            "episodes": eps.len(),
            "seed": args.seed,
            "instructions": if sets.len() == 1 { json!(sets[0]) } else { json!(sets) },
            "seconds": t0.elapsed().as_secs_f64(),
            "rows": rows,
        });
        write_atomic(
            &dir.join("validation.json"),
            &serde_json::to_string_pretty(&table)?,
        )?;
        write_atomic(
            &dir.join("choice.json"),
            &serde_json::to_string_pretty(&choice)?,
        )?;
        note!(
            "chose {:?} acting, Done gate {}, stop check {}, learned stop {} (validation NSR {nsr:.3}): {}",
            acting,
            choice.done_gate.as_deref().unwrap_or("none"),
            choice
                .stop_check
                .map_or("none".to_owned(), |c| c.to_string()),
            choice
                .learned_stop
                .map_or("none".to_owned(), |c| c.to_string()),
            dir.join("choice.json").display()
        );
    }
    note!(
        "{} validation episodes in {:.1} s",
        eps.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One row of `ddn validate`'s table for rollouts of validation NSR `nsr`: its JSON
/// (NSR, Done calls, episodes, mean steps) and its cells from the NSR on (how the agent
/// moves: [`Behaviour`]), each cell followed by ` |`.
fn validation_row(nsr: f64, rollouts: &[ddn_policy::Rollout]) -> (serde_json::Value, String) {
    let b = Behaviour::of(rollouts);
    let done = rollouts.iter().filter(|r| r.record.called_done).count();
    let steps: u32 = rollouts.iter().map(|r| r.record.steps).sum();
    let mean_steps = f64::from(steps) / rollouts.len().max(1) as f64;
    let s = b.action_share;
    let row = json!({
        "validation_nsr": nsr,
        "done_called": done,
        "episodes": rollouts.len(),
        "mean_steps": mean_steps,
    });
    let cells = format!(
        "{nsr:.3} | {done}/{} | {mean_steps:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {} | {:.1} | {:.1} |",
        rollouts.len(),
        s[0],
        s[1] + s[2],
        s[3] + s[4],
        b.blocked_moves,
        b.repeated_blocked,
        b.distinct_positions,
        b.longest_stay
    );
    (row, cells)
}

/// `ddn validate --agent explore`: the explorer once for each `--explore`, on the run's
/// step encoder, with the same columns as the policy's rows; `--out DIR` writes the table
/// as `DIR/validation.json` with the best row (the highest NSR, the first of a tie) named.
fn validate_explorer(
    args: &ValidateArgs,
    run: &str,
    ddn: Arc<DdnModels>,
    texts: &SharedTexts<'_>,
    eps: &[ddn_sim_bridge::Episode],
    houses: &HouseSet,
    t0: Instant,
) -> Result<()> {
    if args.explore.is_empty() {
        bail!(
            "--agent explore needs at least one --explore CONFIG (e.g. --explore score=0.7,depth=1.5,approach=0.6)"
        );
    }
    if !args.learned_stop.is_empty() || !args.stop_check.is_empty() {
        bail!(
            "--learned-stop and --stop-check are for the policy; the explorer's own selector test is --explore vg=C"
        );
    }
    if !args.acting.is_empty() || !args.done_gate.is_empty() {
        bail!(
            "--acting and --done-gate are the policy's; the explorer's Done is its --explore score and depth"
        );
    }
    let camera = CameraConfig::with_size(args.size, args.size);
    let grounder = match &args.grounding {
        Some(dir) => Some(crate::grounding_cmd::load_grounder(dir, texts, ddn.device())?.0),
        None => None,
    };
    out!(
        "| explorer on the stages of {run} | validation NSR | Done called | mean steps | MoveAhead | turns | looks | blocked moves | repeated blocks | positions | longest stay |"
    );
    out!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut rows = Vec::new();
    let mut best: Option<(f64, String)> = None;
    for config in &args.explore {
        let models = Arc::new(ExploreModels::new(
            ddn.clone(),
            grounder.clone(),
            camera,
            *config,
        )?);
        let t = Instant::now();
        let (nsr, rollouts) = closed_loop_rollouts(eps, houses, camera, |e| {
            ExploreAgent::new(
                "ddn-explore",
                models.clone(),
                ddn_dataset::hash::keyed_seed(0, &e.id),
            )
        })?;
        let nsr: f64 = nsr.to_string().parse().unwrap_or(f64::from(nsr));
        let name = config.to_string();
        if best.as_ref().is_none_or(|(b, _)| nsr > *b) {
            best = Some((nsr, name.clone()));
        }
        let (mut row, cells) = validation_row(nsr, &rollouts);
        row["explore"] = json!(name);
        row["seconds"] = json!(t.elapsed().as_secs_f64());
        rows.push(row);
        out!("| {name} | {cells}");
    }
    if let (Some(dir), Some((nsr, config))) = (&args.out, &best) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let doc = json!({
            "agent": "explore",
            "checkpoint": args.checkpoint.display().to_string(),
            "weights": args.weights,
            "episodes": eps.len(),
            "seed": args.seed,
            "seconds": t0.elapsed().as_secs_f64(),
            "rows": rows,
            "best": {"explore": config, "validation_nsr": nsr},
        });
        write_atomic(
            &dir.join("validation.json"),
            &serde_json::to_string_pretty(&doc)?,
        )?;
        note!(
            "best explorer {config} (validation NSR {nsr:.3}): {}",
            dir.join("validation.json").display()
        );
    }
    note!(
        "{} validation episodes in {:.1} s",
        eps.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use ddn_attribute::nn::{Init, Params};
    use rand::SeedableRng;

    #[test]
    fn instructions_replace_the_seen_split_and_never_draw_an_excluded_one() {
        use ddn_dataset::{Dataset, Demand, DemandId, ObjectType, Split, Splits};
        let texts = [
            "I am thirsty.",
            "I want to sleep.",
            "I need light.",
            "I am cold.",
            "I want to read.",
            "I AM COLD. ",
            "I am hungry.",
            "I need a seat.",
            "I want music.",
        ];
        let demands = texts
            .iter()
            .map(|t| Demand {
                text: (*t).into(),
                objects: vec![ObjectType::Cup],
                lg: vec![],
            })
            .collect();
        let ids = |v: &[u32]| v.iter().map(|&i| DemandId(i)).collect::<Vec<_>>();
        let splits = Splits::new([
            (Split::Seen, ids(&[0, 1, 2])),
            (Split::Unseen, ids(&[3, 4])),
            (Split::AttributeTrain, ids(&[1, 2, 3, 5, 6])),
            (Split::AttributeVal, ids(&[4, 7])),
            (Split::AttributeTest, ids(&[0, 8])),
        ]);
        let d = Dataset::new("t", demands, vec![], splits).unwrap();
        let seen = |d: &Dataset| d.splits().get(Split::Seen).to_vec();
        assert_eq!(
            seen(&InstructionsArg::Seen.apply(d.clone()).unwrap()),
            ids(&[0, 1, 2])
        );
        // Wide: seen and attribute-train, without the unseen 3, its case variant 5, or
        // anything of attribute-val, each once.
        let wide = InstructionsArg::Wide.apply(d.clone()).unwrap();
        assert_eq!(seen(&wide), ids(&[0, 1, 2, 6]));
        for s in [
            Split::Unseen,
            Split::AttributeTrain,
            Split::AttributeVal,
            Split::AttributeTest,
        ] {
            assert_eq!(wide.splits().get(s), d.splits().get(s), "{s}");
        }
        assert_eq!(
            seen(&InstructionsArg::HeldOut.apply(d.clone()).unwrap()),
            ids(&[7])
        );
        let none = d
            .with_splits(Splits::new([
                (Split::Seen, ids(&[0])),
                (Split::Unseen, ids(&[3])),
                (Split::AttributeVal, ids(&[0, 3])),
            ]))
            .unwrap();
        let e = InstructionsArg::HeldOut
            .apply(none)
            .unwrap_err()
            .to_string();
        assert!(e.contains("held-out has no instruction"), "{e}");
        // The names written in notes and tables are those of the command line and files.
        for i in [
            InstructionsArg::Seen,
            InstructionsArg::HeldOut,
            InstructionsArg::Wide,
        ] {
            assert_eq!(serde_json::to_value(i).unwrap(), i.name());
            assert_eq!(
                <InstructionsArg as clap::ValueEnum>::from_str(i.name(), false),
                Ok(i)
            );
        }
    }

    #[test]
    fn a_params_fingerprint_follows_the_values_not_the_file() {
        let dev = candle_core::Device::Cpu;
        let make = |seed: u64| {
            let mut p = Params::new(&dev);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            p.root()
                .var("w", &[2, 3], Init::Uniform(0.5), &mut rng)
                .unwrap();
            p
        };
        let (a, b, c) = (make(1), make(1), make(2));
        let fa = fingerprint_params(&a).unwrap();
        assert_eq!(fa, fingerprint_params(&b).unwrap());
        assert_ne!(fa, fingerprint_params(&c).unwrap());
        assert_eq!(fa.len(), 16);
    }
}
