//! `ddn train grounding`: the visual-grounding selector that names the box at Done, trained
//! on frames where Done succeeds, validated on validation houses and scored on the test
//! houses' episode lists against the training-free selectors.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use clap::builder::RangedU64ValueParser;
use ddn_attribute::{BEST_FILE, TextEncoder};
use ddn_dataset::hash::{FNV_OFFSET, fnv64_words};
use ddn_dataset::io::{DirLock, check_identity};
use ddn_grounding::vg::{
    ExampleSet, SelectionScores, VgConfig, VgTrainConfig, VgTrainer, load_vg, selection_scores,
};
use ddn_grounding::{AttributeArgmax, Perception, Selector};
use ddn_metrics::{Judge, Setting};
use ddn_policy::eval::{EpisodeListConfig, HouseSet, make_episode_lists};
use ddn_policy::learned::grounding::{
    ExampleSpec, FramePoint, GroundingFrame, done_points, example_shape, grounding_examples,
    policy_done_points, policy_walk_points,
};
use ddn_policy::learned::prepare::draw_episodes;
use ddn_policy::learned::{DdnModels, Grounder, Proposals, StepEncoder};
use ddn_sim_bridge::{CameraConfig, Episode, GeneratorConfig, HouseSplit, SimConfig, Simulator};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::args::{DatasetArg, bar, holder, write_atomic};
use crate::policy_cmd::{
    AGENT_FILE, demand_table, ensure_attribute, ensure_perception, fingerprint_file, load_agent,
    load_step_encoder,
};

/// What `ddn eval --grounding DIR` reads besides the weights.
pub const GROUNDING_FILE: &str = "grounding.json";
/// The selector's weights with the best validation accuracy.
pub const VG_BEST: &str = "best.safetensors";
/// Test frames drawn on the example sheet.
const SHEET_FRAMES: usize = 12;

#[derive(Debug, Args)]
pub struct GroundingArgs {
    /// The run folder. Rerunning with the same settings resumes.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The attribute run (`ddn train attribute`); without it, the quick one is trained into
    /// OUT/attribute and reused.
    #[arg(long, value_name = "DIR")]
    attribute: Option<PathBuf>,
    /// The perception run (`ddn train perception`); without it, one is trained with its
    /// defaults into OUT/perception and reused.
    #[arg(long, value_name = "DIR")]
    perception: Option<PathBuf>,
    /// A policy run (`ddn train policy`) whose own Done poses in training houses are added
    /// to the training frames (when DIR holds no run, the quick one is trained into it on
    /// the same perception and attribute runs). Without it, only the expert's frames and
    /// their jitters are used.
    #[arg(long, value_name = "DIR")]
    policy: Option<PathBuf>,
    /// Which weights of the --policy run drive (best, bc-best, dagger-N-best): those of
    /// the agent the selector will serve.
    #[arg(long, default_value = "best", value_parser = crate::eval_cmd::parse_weights)]
    policy_weights: String,
    /// Where the proposals come from: the front end's boxes (the method), or the true boxes
    /// of the objects in view embedded by its head (`segmentation`, privileged: the bound
    /// with perfect boxes; an evaluation with such a selector is starred).
    #[arg(long, value_enum, default_value_t = ProposalsArg::Learned)]
    proposals: ProposalsArg,
    /// Training episodes in training houses (1..=100000): the expert's final frame of each
    /// (4,500 chosen on validation houses: 0.381 validation accuracy against 0.348 with
    /// 1,500).
    #[arg(long, default_value_t = 4500, value_parser = RangedU64ValueParser::<usize>::new().range(1..=100_000))]
    episodes: usize,
    /// Training houses the episodes are drawn from (1..=5000).
    #[arg(long, default_value_t = 1000, value_parser = RangedU64ValueParser::<u64>::new().range(1..=5000))]
    houses: u64,
    /// Poses jittered around each expert's final pose by one or two random moves (0..=10).
    #[arg(long, default_value_t = 2, value_parser = RangedU64ValueParser::<usize>::new().range(0..=10))]
    jitter: usize,
    /// Train a selector that abstains (beyond the paper): one more output, "none of these",
    /// learned on every training frame, those where Done fails or no proposal is right
    /// too. Its confidence is then the probability that a right proposal is in view, and
    /// `ddn eval --learned-stop C` lets it decide when to call Done. With --policy, its
    /// epoch is chosen on the frames of the policy's walks in validation houses.
    #[arg(long)]
    abstain: bool,
    /// Training episodes the --policy run walks with its own stop taken away (its Done
    /// gate `never`), whose frames teach an abstaining selector the walk a learned stop is
    /// put on (0..=100000; with --abstain and --policy).
    #[arg(long, default_value_t = 0, value_parser = RangedU64ValueParser::<usize>::new().range(0..=100_000))]
    walk_episodes: usize,
    /// Keep every S-th pose of each walk (1..=100).
    #[arg(long, default_value_t = 4, value_parser = RangedU64ValueParser::<usize>::new().range(1..=100))]
    walk_every: usize,
    /// Training episodes the --policy run drives for its own Done poses (1..=100000).
    #[arg(long, default_value_t = 400, value_parser = RangedU64ValueParser::<usize>::new().range(1..=100_000))]
    policy_episodes: usize,
    /// Validation-house episodes (1..=20000; their final frames and one jitter each) for
    /// choosing the epoch.
    #[arg(long, default_value_t = 300, value_parser = RangedU64ValueParser::<usize>::new().range(1..=20_000))]
    val_episodes: usize,
    /// Episodes per setting of the fixed evaluation lists whose expert final frames are
    /// scored (1..=20000; the lists `ddn eval --episodes N` draws).
    #[arg(long, default_value_t = 200, value_parser = RangedU64ValueParser::<usize>::new().range(1..=20_000))]
    test_episodes: usize,
    /// Token width of the selector (8..=512; heads 4).
    #[arg(long, default_value_t = 64, value_parser = RangedU64ValueParser::<usize>::new().range(8..=512))]
    width: usize,
    /// Dropout in training, a number in [0, 0.9].
    #[arg(long, default_value_t = 0.1, value_parser = parse_dropout)]
    dropout: f32,
    /// Each proposal token also reads the proposal's predicted log-depth (the front end's
    /// depth head; 0 without one). Beyond the paper: SSR counts a box only on an object
    /// within 1.5 m.
    #[arg(long)]
    box_depth: bool,
    /// Epochs (1..=10000).
    #[arg(long, default_value_t = VgTrainConfig::default().epochs, value_parser = RangedU64ValueParser::<usize>::new().range(1..=10_000))]
    epochs: usize,
    /// Frames per batch (1..=4096).
    #[arg(long, default_value_t = VgTrainConfig::default().batch, value_parser = RangedU64ValueParser::<usize>::new().range(1..=4096))]
    batch: usize,
    /// Peak learning rate, a number in (0, 1].
    #[arg(long, default_value_t = VgTrainConfig::default().lr, value_parser = crate::train_cmd::parse_lr)]
    lr: f64,
    /// Seed of the weights, batches, episode draws and jitters.
    #[arg(long, default_value_t = 2023)]
    seed: u64,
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
    /// The instructions of the training and validation episodes (the expert's, the
    /// policy's and its walks'): `seen` (the paper's), or `wide` (beyond the paper): the
    /// seen and attribute-train instructions less every unseen and attribute-val one, as
    /// `ddn collect --instructions` takes them. The test lists keep theirs.
    #[arg(long, value_enum, default_value_t = crate::policy_cmd::InstructionsArg::Seen)]
    instructions: crate::policy_cmd::InstructionsArg,
    #[command(flatten)]
    dataset: DatasetArg,
}

/// Where a selector's proposals come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProposalsArg {
    /// The front end's learned boxes.
    Learned,
    /// The true boxes (privileged).
    Segmentation,
}

impl ProposalsArg {
    fn proposals(self) -> Proposals {
        match self {
            ProposalsArg::Learned => Proposals::Learned,
            ProposalsArg::Segmentation => Proposals::Segmentation,
        }
    }
}

/// What `ddn eval --grounding` reads from a selector run (grounding.json): the encoder the
/// selector was trained on.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroundingSpec {
    /// The perception checkpoint.
    pub perception: PathBuf,
    /// The attribute module's weights.
    pub attribute: PathBuf,
    /// The text encoder's id.
    pub text_encoder: String,
    /// The dataset it was trained on.
    pub dataset: String,
    /// The camera's frame size.
    pub camera: u32,
    /// Where its proposals come from.
    pub proposals: ProposalsArg,
}

/// A selector run's grounder for the demands of `texts`, with its spec and its weights'
/// fingerprint. The demands are encoded (or taken from `texts`, if the policy asked first)
/// after the run's files are checked.
pub fn load_grounder(
    dir: &Path,
    texts: &crate::policy_cmd::SharedTexts<'_>,
    device: &candle_core::Device,
) -> Result<(Arc<Grounder>, GroundingSpec, String)> {
    let text = texts.encoder()?;
    let spec_path = dir.join(GROUNDING_FILE);
    let raw = std::fs::read_to_string(&spec_path).with_context(|| {
        format!(
            "cannot read {}; --grounding names a folder written by `ddn train grounding`",
            spec_path.display()
        )
    })?;
    let spec: GroundingSpec = serde_json::from_str(&raw)
        .with_context(|| format!("{}: not a grounding spec", spec_path.display()))?;
    if text.id() != spec.text_encoder {
        bail!(
            "{}: the selector was trained with text encoder {}, --model gives {}",
            dir.display(),
            spec.text_encoder,
            text.id()
        );
    }
    let weights = dir.join(VG_BEST);
    let vg = load_vg(&weights, device).with_context(|| {
        format!(
            "cannot load the selector {}; has the run finished an epoch?",
            weights.display()
        )
    })?;
    let encoder = load_step_encoder(&spec.perception, Some(&spec.attribute), text.dim(), device)?;
    check_fits(&vg, &encoder, text.dim(), &weights)?;
    let grounder = Grounder::new(
        encoder,
        spec.proposals.proposals(),
        Arc::new(vg),
        texts.table()?,
    )?;
    Ok((Arc::new(grounder), spec, fingerprint_file(&weights)?))
}

fn check_fits(
    vg: &ddn_grounding::VgModel,
    encoder: &StepEncoder,
    demand_dim: usize,
    path: &Path,
) -> Result<()> {
    let c = vg.config();
    let s = example_shape(encoder, demand_dim, c.box_depth);
    if (c.k, c.token_dim(), c.demand_dim, c.global_dim)
        != (s.k, s.token_dim, s.demand_dim, s.global_dim)
    {
        bail!(
            "{}: a selector for k {}, token inputs {}, demand {}, global {}, but its front end and attribute module give {:?}",
            path.display(),
            c.k,
            c.token_dim(),
            c.demand_dim,
            c.global_dim,
            s
        );
    }
    Ok(())
}

/// Validation-house episodes walked by the --policy run for an abstaining selector's
/// validation frames (the first of the validation draw).
const VAL_WALKS: usize = 100;
/// The set of those frames.
const VAL_WALK_SET: &str = "val-walk";

/// A named set of frame points and the houses they are in.
struct PointSet<'a> {
    name: String,
    points: Vec<FramePoint>,
    houses: &'a HouseSet,
}

fn parse_dropout(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=0.9).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a dropout probability in [0, 0.9]")),
    }
}

/// SS, SU, US, UU: seen/unseen house, then seen/unseen instructions.
fn short(s: Setting) -> &'static str {
    match s {
        Setting::SeenHouseSeenInstruction => "SS",
        Setting::SeenHouseUnseenInstruction => "SU",
        Setting::UnseenHouseSeenInstruction => "US",
        Setting::UnseenHouseUnseenInstruction => "UU",
    }
}

fn hash_hex(text: &str) -> String {
    format!("{:016x}", fnv64_words(FNV_OFFSET, text.as_bytes()))
}

/// The frame points of a run, cached in OUT/examples/points.json: per set, its name, which
/// houses (0 training, 1 validation, 2 test) and its points.
#[derive(Serialize, Deserialize)]
struct PointsFile {
    identity: String,
    sets: Vec<(String, usize, Vec<FramePoint>)>,
}

/// Draws the episodes of every set and the points where Done succeeds in them: training
/// (expert final poses, jitters, the policy's Done poses, and for an abstaining selector the
/// policy's walks), validation (final poses and one jitter each), each setting of the test
/// lists (final poses), and for an abstaining selector with a policy the policy's walks in
/// validation houses ([`VAL_WALK_SET`]).
fn draw_points(
    args: &GroundingArgs,
    [dataset, test_dataset]: [&ddn_dataset::Dataset; 2],
    text: &crate::text_model::TextModel,
    list_cfg: &EpisodeListConfig,
    [train_houses, val_houses, test_houses]: [&HouseSet; 3],
    camera: CameraConfig,
    device: &candle_core::Device,
) -> Result<Vec<(String, usize, Vec<FramePoint>)>> {
    let train_eps = draw_episodes(
        dataset,
        train_houses,
        HouseSplit::Train,
        args.houses,
        args.episodes,
        args.seed,
        "train",
        "grounding-train",
    )?;
    let val_eps = draw_episodes(
        dataset,
        val_houses,
        HouseSplit::Val,
        200,
        args.val_episodes,
        args.seed,
        "val",
        "grounding-val",
    )?;
    let lists = make_episode_lists(test_dataset, list_cfg, test_houses)?;
    let mut train_points = done_points(&train_eps, train_houses, args.jitter, args.seed)?;
    let mut val_walk = None;
    if let Some(dir) = &args.policy {
        let policy_eps = draw_episodes(
            dataset,
            train_houses,
            HouseSplit::Train,
            args.houses,
            args.policy_episodes,
            args.seed,
            "policy",
            "grounding-policy",
        )?;
        let (pspec, penc, policy) = load_agent(dir, &args.policy_weights, text, device)?;
        let walk_eps = if args.abstain && args.walk_episodes > 0 {
            draw_episodes(
                dataset,
                train_houses,
                HouseSplit::Train,
                args.houses,
                args.walk_episodes,
                args.seed,
                "walk",
                "grounding-walk",
            )?
        } else {
            Vec::new()
        };
        let table = demand_table(
            text,
            policy_eps
                .iter()
                .chain(&walk_eps)
                .chain(val_eps.iter().take(VAL_WALKS))
                .map(|e| e.demand.as_str()),
        )?;
        let models = Arc::new(DdnModels::new(
            penc,
            pspec.boxes,
            policy,
            Arc::new(table),
            pspec.words.clone().map(Arc::new),
            device.clone(),
        )?);
        let t = Instant::now();
        let own = policy_done_points(&policy_eps, train_houses, camera, &models)?;
        note!(
            "the policy called Done in {} of {} training episodes ({:.1} s)",
            own.len(),
            policy_eps.len(),
            t.elapsed().as_secs_f64()
        );
        train_points.extend(own);
        if args.abstain {
            let t = Instant::now();
            let walks =
                policy_walk_points(&walk_eps, train_houses, camera, &models, args.walk_every)?;
            let val_walks = policy_walk_points(
                &val_eps[..VAL_WALKS.min(val_eps.len())],
                val_houses,
                camera,
                &models,
                args.walk_every,
            )?;
            note!(
                "the policy walked {} training and {} validation episodes without its stop: {} and {} poses ({:.1} s)",
                walk_eps.len(),
                VAL_WALKS.min(val_eps.len()),
                walks.len(),
                val_walks.len(),
                t.elapsed().as_secs_f64()
            );
            train_points.extend(walks);
            val_walk = Some(val_walks);
        }
    }
    let mut sets = vec![
        ("train".to_owned(), 0, train_points),
        (
            "val".to_owned(),
            1,
            done_points(&val_eps, val_houses, 1, args.seed)?,
        ),
    ];
    for setting in Setting::ALL {
        let eps: Vec<Episode> = lists
            .episodes
            .iter()
            .filter(|e| e.setting == setting)
            .cloned()
            .collect();
        sets.push((
            format!("test-{}", short(setting)),
            2,
            done_points(&eps, test_houses, 0, args.seed)?,
        ));
    }
    if let Some(points) = val_walk {
        sets.push((VAL_WALK_SET.to_owned(), 1, points));
    }
    Ok(sets)
}

pub fn grounding(args: GroundingArgs) -> Result<()> {
    let t0 = Instant::now();
    args.instructions.for_training()?;
    let out = args.out.clone();
    let device = candle_core::Device::Cpu;
    let camera = CameraConfig::with_size(args.size, args.size);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let _lock = DirLock::acquire(&out, &holder())?;
    let text = crate::text_model::TextModel::load(&args.model, &device)
        .context("cannot load the text encoder")?;

    // The earlier stages: given, or built with their quick defaults inside OUT.
    let perception_dir = ensure_perception(
        &out,
        args.perception.as_deref(),
        &args.dataset,
        &args.model,
        args.attribute.as_deref(),
    )?;
    let attribute_dir = ensure_attribute(
        &out,
        args.attribute.as_deref(),
        false,
        &args.dataset,
        &args.model,
    )?;
    let spec = GroundingSpec {
        perception: std::path::absolute(perception_dir.join("checkpoint.safetensors"))?,
        attribute: std::path::absolute(attribute_dir.join(BEST_FILE))?,
        text_encoder: text.id().to_owned(),
        dataset: args.dataset.describe(),
        camera: args.size,
        proposals: args.proposals,
    };
    let proposals = args.proposals.proposals();
    if args.walk_episodes > 0 && !(args.abstain && args.policy.is_some()) {
        bail!(
            "--walk-episodes {} walks the --policy run for an abstaining selector's frames: give --abstain and --policy DIR too",
            args.walk_episodes
        );
    }
    if let Some(dir) = &args.policy
        && !dir.join(AGENT_FILE).exists()
    {
        note!("training the quick policy into {}", dir.display());
        crate::policy_cmd::policy(
            crate::policy_cmd::PolicyArgs::defaults(
                dir.clone(),
                args.dataset.clone(),
                args.model.clone(),
                perception_dir.clone(),
                attribute_dir.clone(),
            )
            .with_instructions(args.instructions),
        )?;
    }
    let encoder = load_step_encoder(&spec.perception, Some(&spec.attribute), text.dim(), &device)?;
    let shape = example_shape(&encoder, text.dim(), args.box_depth);
    let perception_fp = crate::policy_cmd::fingerprint_front_end(&spec.perception)?;
    let attribute_fp = fingerprint_file(&spec.attribute)?;
    let policy_fp = args
        .policy
        .as_ref()
        .map(|d| crate::policy_cmd::checkpoint_fingerprint(d, &args.policy_weights))
        .transpose()?;
    let model = VgConfig {
        d_model: args.width,
        ffn_dim: 2 * args.width,
        dropout: args.dropout,
        box_depth: args.box_depth,
        abstain: args.abstain,
        ..VgConfig::quick(
            encoder.front_end().dim(),
            encoder.slot_dim(),
            text.dim(),
            encoder.global_dim(),
            encoder.k(),
        )
    };
    let train_cfg = VgTrainConfig {
        epochs: args.epochs,
        batch: args.batch,
        lr: args.lr,
        warmup: VgTrainConfig::default().warmup,
        seed: args.seed,
    };
    train_cfg.validate()?;
    // Only an abstaining selector with a policy walks it, and only its identity names the
    // walks, so folders written before the option resume.
    let walks = (args.abstain && args.policy.is_some())
        .then_some(json!([args.walk_episodes, args.walk_every]));
    let inputs = json!({
        "perception": perception_fp,
        "attribute": attribute_fp,
        "text_encoder": text.id(),
        "camera": args.size,
        "dataset": args.dataset.describe(),
        "seed": args.seed,
        "proposals": args.proposals,
    });
    let mut identity = json!({
        "command": "train grounding",
        "ddn_version": env!("CARGO_PKG_VERSION"),
        "inputs": inputs,
        "policy": policy_fp,
        "episodes": [args.episodes, args.houses, args.jitter, args.policy_episodes],
        "val_episodes": args.val_episodes,
        "test_episodes": args.test_episodes,
        "model": model,
        "training": train_cfg,
    });
    if let Some(w) = &walks {
        identity["walks"] = w.clone();
    }
    // Only other instructions say so, so folders of seen ones keep their identity.
    let instructions = (args.instructions != crate::policy_cmd::InstructionsArg::Seen)
        .then_some(json!(args.instructions));
    if let Some(i) = &instructions {
        identity["instructions"] = i.clone();
    }
    check_identity(&out, &identity)?;
    write_atomic(
        &out.join(GROUNDING_FILE),
        &serde_json::to_string_pretty(&spec)?,
    )?;

    // Where Done succeeds: episodes in training, validation and test houses.
    let t_points = Instant::now();
    let dataset = args.dataset.load()?;
    let drawn = args.instructions.apply(dataset.clone())?;
    // Each house is generated when a draw first picks it.
    let train_houses = HouseSet::lazy(
        (0..args.houses).map(|i| HouseSplit::Train.seed(i)),
        &GeneratorConfig::default(),
    );
    let val_houses = HouseSet::lazy(
        (0..200).map(|i| HouseSplit::Val.seed(i)),
        &GeneratorConfig::default(),
    );
    let mut list_cfg = EpisodeListConfig::new(&dataset);
    list_cfg.per_setting = args.test_episodes;
    let test_houses = HouseSet::lazy(list_cfg.house_seeds(), &list_cfg.generator);
    let houses = [&train_houses, &val_houses, &test_houses];
    // The points are cached: drawing the episodes and the policy's rollouts are most of
    // this stage's time, and a resumed run needs the same points.
    let mut points_id = json!({
        "inputs": inputs,
        "policy": policy_fp,
        "episodes": [args.episodes, args.houses, args.jitter, args.policy_episodes],
        "val_episodes": args.val_episodes,
        "test_episodes": args.test_episodes,
    });
    if let Some(w) = &walks {
        points_id["walks"] = w.clone();
    }
    if let Some(i) = &instructions {
        points_id["instructions"] = i.clone();
    }
    let points_id = points_id.to_string();
    let points_file = out.join("examples").join("points.json");
    let cached: Option<PointsFile> = std::fs::read_to_string(&points_file)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .filter(|p: &PointsFile| p.identity == points_id);
    let named = match cached {
        Some(p) => p.sets,
        None => {
            let sets = draw_points(
                &args,
                [&drawn, &dataset],
                &text,
                &list_cfg,
                houses,
                camera,
                &device,
            )?;
            std::fs::create_dir_all(out.join("examples"))?;
            let file = PointsFile {
                identity: points_id,
                sets,
            };
            write_atomic(&points_file, &serde_json::to_string(&file)?)?;
            file.sets
        }
    };
    let demands = demand_table(
        &text,
        named
            .iter()
            .flat_map(|(_, _, ps)| ps.iter().map(|p| p.demand.as_str())),
    )?;
    let sets: Vec<PointSet<'_>> = named
        .into_iter()
        .map(|(name, h, points)| PointSet {
            name,
            points,
            houses: houses[h],
        })
        .collect();
    let points_s = t_points.elapsed().as_secs_f64();

    // The frames through the front end and the attribute module, labelled (cached).
    let t_examples = Instant::now();
    let judge = Judge::DDN;
    let spec = ExampleSpec {
        proposals,
        judge: &judge,
        box_depth: args.box_depth,
        keep_failures: false,
    };
    // An abstaining selector learns "none" from the training frames where Done fails, and
    // is validated on the walks' frames, failures and all.
    let keeps = |name: &str| (args.abstain && name == "train") || name == VAL_WALK_SET;
    let examples_dir = out.join("examples");
    std::fs::create_dir_all(&examples_dir)
        .with_context(|| format!("cannot create {}", examples_dir.display()))?;
    let mut built = Vec::with_capacity(sets.len());
    for set in &sets {
        let mut identity = json!({"set": set.name, "inputs": inputs, "points": hash_hex(&format!("{:?}", set.points)), "count": set.points.len()});
        // Tokens with the proposals' depth are other examples; those without keep the
        // identity they had before the option existed.
        if args.box_depth {
            identity["box_depth"] = json!(true);
        }
        let keep_failures = keeps(&set.name);
        if keep_failures {
            identity["keep_failures"] = json!(true);
        }
        let identity = identity.to_string();
        let spec = ExampleSpec {
            keep_failures,
            ..spec
        };
        let path = examples_dir.join(format!("{}.safetensors", set.name));
        let examples = if path.exists() {
            ExampleSet::load(&path, &identity)?
        } else {
            let pb = bar(set.points.len() as u64, &set.name);
            let mut all = Vec::with_capacity(set.points.len());
            for chunk in set.points.chunks(64) {
                let labelled =
                    grounding_examples(chunk, set.houses, camera, &encoder, &demands, spec)?;
                all.extend(labelled.into_iter().map(|l| l.example));
                pb.inc(chunk.len() as u64);
            }
            pb.finish_and_clear();
            let s = ExampleSet::new(shape, all)?;
            s.save(&path, &identity)?;
            s
        };
        if keep_failures {
            note!(
                "{}: {} frames, {} with a proposal that matches",
                set.name,
                examples.examples.len(),
                examples.positive_frames()
            );
        } else {
            note!(
                "{}: {} points, {} frames where Done succeeds, {} with a proposal that matches",
                set.name,
                set.points.len(),
                examples.examples.len(),
                examples.positive_frames()
            );
        }
        built.push((identity, examples));
    }
    let examples_s = t_examples.elapsed().as_secs_f64();

    // Training, validated after every epoch; the best validation accuracy is kept.
    // What the sets hold, counted before the training set moves into the trainer.
    let counts: Vec<(usize, usize)> = built
        .iter()
        .map(|(_, e)| (e.examples.len(), e.positive_frames()))
        .collect();
    let train_id = built[0].0.clone();
    let train_set = std::mem::replace(&mut built[0].1, ExampleSet::new(shape, Vec::new())?);
    let val_set = &built[1].1;
    let walk_set = sets
        .iter()
        .position(|s| s.name == VAL_WALK_SET)
        .map(|i| &built[i].1);
    // An abstaining selector with validation walks is chosen by its loss on them (lower is
    // better); any other by its selection accuracy given a navigation success.
    let by_stop = args.abstain && walk_set.is_some();
    let merit = |v: &ddn_grounding::vg::VgValidation| match v.stop_loss {
        Some(l) if by_stop => -l,
        _ => v.accuracy,
    };
    let mut trainer = VgTrainer::new(
        &model,
        train_cfg.clone(),
        train_set,
        hash_hex(&train_id),
        &device,
    )?;
    let ckpt = out.join("checkpoint.safetensors");
    if ckpt.exists() {
        trainer.resume(&ckpt)?;
        note!("resuming at step {}", trainer.steps_done());
    }
    let t_train = Instant::now();
    let first = trainer.steps_done();
    let per = trainer.steps_per_epoch();
    let pb = bar(trainer.total_steps() as u64, "selector");
    pb.set_position(trainer.steps_done() as u64);
    let mut val_s = 0.0;
    while !trainer.finished() && args.stop_at.is_none_or(|s| trainer.steps_done() < s) {
        let e = trainer.step()?;
        pb.set_position(e.step as u64);
        pb.set_message(format!("loss {:.3} acc {:.2}", e.loss, e.accuracy));
        if !e.step.is_multiple_of(per) {
            continue;
        }
        let tv = Instant::now();
        let best = trainer
            .validation()
            .iter()
            .map(merit)
            .fold(f32::NEG_INFINITY, f32::max);
        let v = trainer.validate(val_set, walk_set)?;
        if merit(&v) > best {
            trainer.save_model(&out.join(VG_BEST))?;
        }
        val_s += tv.elapsed().as_secs_f64();
        let stop = match (v.stop_loss, v.stop_accuracy) {
            (Some(l), Some(a)) => format!(", on validation walks loss {l:.3} accuracy {a:.3}"),
            _ => String::new(),
        };
        crate::args::note_above(
            &pb,
            format_args!(
                "epoch {}: train loss {:.3}, validation loss {:.3}, validation selection accuracy {:.3}{stop}",
                v.epoch, e.loss, v.loss, v.accuracy
            ),
        );
        save(&trainer, &out)?;
    }
    save(&trainer, &out)?;
    pb.finish_and_clear();
    let trained = trainer.steps_done() - first;
    let train_s = t_train.elapsed().as_secs_f64() - val_s;
    if trained > 0 {
        note!(
            "trained {trained} steps on {} frames in {train_s:.1} s ({:.1} steps/s) plus {val_s:.1} s of validation",
            trainer.frames(),
            trained as f64 / train_s.max(1e-9)
        );
    }
    if !trainer.finished() {
        note!(
            "paused at step {} of {}; run the same command to resume",
            trainer.steps_done(),
            trainer.total_steps()
        );
        return Ok(());
    }
    crate::plots::grounding_curves(
        &out.join("curves.png"),
        trainer.log(),
        trainer.validation(),
        per,
    )?;

    // Scores of the best weights on validation and on the test lists.
    let best = load_vg(&out.join(VG_BEST), &device)?;
    let mut rows = Vec::new();
    for (set, (_, examples)) in sets
        .iter()
        .zip(&built)
        .skip(1)
        .filter(|(s, _)| s.name != VAL_WALK_SET)
    {
        rows.push((
            set.name.clone(),
            selection_scores(Some(&best), examples, &device)?,
        ));
    }
    let mut md = scores_markdown(&rows);
    // An abstaining selector's stop on the validation walks: at each threshold, the share
    // of frames where it would call Done, and of those how many hold a right proposal.
    let stop_rows = match walk_set {
        Some(w) if args.abstain => {
            let p = ddn_grounding::vg::stop_probabilities(&best, w, &device)?;
            let right: Vec<bool> = w.examples.iter().map(|e| e.has_positive()).collect();
            let rows = stop_table(&p, &right);
            md.push_str(&format!(
                "\nThe learned stop on {} frames of the policy's walks in validation houses ({} with a right proposal):\n\n| threshold | frames at or above | precision | recall |\n|---:|---:|---:|---:|\n",
                p.len(),
                right.iter().filter(|r| **r).count()
            ));
            for r in &rows {
                md.push_str(&format!(
                    "| {} | {:.3} | {:.3} | {:.3} |\n",
                    r.threshold, r.share, r.precision, r.recall
                ));
            }
            Some(rows)
        }
        _ => None,
    };
    out_raw!("{md}");
    let uu = sets
        .iter()
        .position(|s| s.name == "test-UU")
        .unwrap_or(sets.len() - 1);
    let sheet_points: Vec<FramePoint> =
        sets[uu].points.iter().take(SHEET_FRAMES).cloned().collect();
    let labelled = grounding_examples(
        &sheet_points,
        &test_houses,
        camera,
        &encoder,
        &demands,
        spec,
    )?;
    let grounder = Grounder::new(
        encoder.clone(),
        proposals,
        Arc::new(best),
        Arc::new(demands.clone()),
    )?;
    example_sheet(
        &out.join("examples.png"),
        &labelled,
        &test_houses,
        camera,
        &grounder,
    )?;
    let doc = json!({
        "selection_given_navigation_success": rows.iter().map(|(n, s)| json!({"set": n, "scores": s})).collect::<Vec<_>>(),
        "stop_on_validation_walks": stop_rows,
        "training_frames": trainer.frames(),
        "frames": counts.iter().zip(&sets).map(|((n, p), s)| json!({"set": s.name, "points": s.points.len(), "done_succeeds": n, "with_matching_proposal": p})).collect::<Vec<_>>(),
        "points_s": points_s,
        "examples_s": examples_s,
        "training_s": train_s,
        "validation_s": val_s,
        "best_validation_accuracy": trainer.validation().iter().map(|v| v.accuracy).fold(0f32, f32::max),
    });
    write_atomic(&out.join("eval.json"), &serde_json::to_string_pretty(&doc)?)?;
    write_atomic(&out.join("eval.md"), &md)?;
    out!(
        "selector: frames {points_s:.1} s (poses) + {examples_s:.1} s (rendered and encoded), training {train_s:.1} s, validation {val_s:.1} s; whole command {:.1} s; wrote {}",
        t0.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

/// One threshold of a learned stop on a set of frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
struct StopRow {
    threshold: f32,
    /// The share of frames whose confidence is at least the threshold.
    share: f32,
    /// Of those, the share with a right proposal.
    precision: f32,
    /// Of the frames with a right proposal, the share at or above the threshold.
    recall: f32,
}

/// A learned stop's [`StopRow`]s at fixed thresholds, from each frame's confidence `p`
/// and whether it holds a right proposal.
fn stop_table(p: &[f32], right: &[bool]) -> Vec<StopRow> {
    let positives = right.iter().filter(|r| **r).count();
    [0.3f32, 0.5, 0.7, 0.8, 0.9, 0.95]
        .into_iter()
        .map(|threshold| {
            let above: Vec<bool> = p
                .iter()
                .zip(right)
                .filter(|(p, _)| **p >= threshold)
                .map(|(_, r)| *r)
                .collect();
            let hits = above.iter().filter(|r| **r).count();
            StopRow {
                threshold,
                share: above.len() as f32 / p.len().max(1) as f32,
                precision: hits as f32 / above.len().max(1) as f32,
                recall: hits as f32 / positives.max(1) as f32,
            }
        })
        .collect()
}

/// The selection-accuracy table (percent of frames where Done succeeds).
fn scores_markdown(rows: &[(String, SelectionScores)]) -> String {
    let mut s = String::from(
        "| frames | n | vg | attribute argmax | random proposal | best proposal | true box |\n|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, r) in rows {
        s.push_str(&format!(
            "| {name} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            r.frames,
            100.0 * r.vg.unwrap_or(f32::NAN),
            100.0 * r.argmax,
            100.0 * r.random,
            100.0 * r.oracle_proposal,
            100.0 * r.oracle_box
        ));
    }
    s
}

fn save(trainer: &VgTrainer, out: &Path) -> Result<()> {
    trainer.save_checkpoint(&out.join("checkpoint.safetensors"))?;
    let lines = |v: Vec<String>| v.into_iter().map(|l| l + "\n").collect::<String>();
    write_atomic(
        &out.join("log.jsonl"),
        &lines(
            trainer
                .log()
                .iter()
                .map(serde_json::to_string)
                .collect::<Result<_, _>>()?,
        ),
    )?;
    write_atomic(
        &out.join("validation.jsonl"),
        &lines(
            trainer
                .validation()
                .iter()
                .map(serde_json::to_string)
                .collect::<Result<_, _>>()?,
        ),
    )
}

/// examples.png: test frames with the true boxes (green), the selector's choice (red) and
/// the attribute argmax's (blue), the demand and whether each choice is right written below.
fn example_sheet(
    path: &Path,
    frames: &[GroundingFrame],
    houses: &HouseSet,
    camera: CameraConfig,
    grounder: &Grounder,
) -> Result<()> {
    use plotters::style::{BLUE, GREEN, RED};
    let mut tiles = Vec::with_capacity(frames.len());
    for l in frames {
        let mut sim = houses.simulator(
            &l.point.house,
            SimConfig {
                camera,
                render: false,
            },
        )?;
        sim.reset(&ddn_sim_bridge::EpisodeStart {
            pose: l.point.pose,
            max_steps: ddn_sim_bridge::MAX_STEPS,
        })?;
        let frame = sim.current_frame()?;
        let demand = grounder.demand(&l.point.demand)?;
        let (vg, features) = grounder.select(&frame, &demand)?;
        let c = ddn_policy::learned::grounding::candidates(
            &features,
            &demand,
            grounder.encoder().k(),
            frame.width,
            frame.height,
        );
        let argmax = AttributeArgmax.select(&c)?;
        let right =
            |s: &Option<ddn_grounding::Selection>| s.is_some_and(|s| l.example.is_right(s.index));
        let mark = |b: bool| if b { "right" } else { "wrong" };
        let mut boxes: Vec<_> = l
            .targets
            .iter()
            .map(|b| (*b, "true".to_owned(), GREEN))
            .collect();
        if let Some(s) = argmax {
            boxes.push((s.bbox, "argmax".into(), BLUE));
        }
        if let Some(s) = vg {
            boxes.push((s.bbox, format!("vg {:.2}", s.confidence), RED));
        }
        let demand_text: String = l.point.demand.chars().take(44).collect();
        let caption = format!(
            "{demand_text}\nvg {}, argmax {}",
            mark(right(&vg)),
            mark(right(&argmax))
        );
        tiles.push(crate::images::draw_coloured_boxes(
            frame.rgb.clone(),
            frame.width,
            frame.height,
            &boxes,
            Some(&caption),
        )?);
    }
    crate::images::sheet_png(path, &tiles, camera.width, camera.height, 4)
}
