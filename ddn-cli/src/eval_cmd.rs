//! `ddn eval` and `ddn collect`: fixed-episode evaluation of the baselines, and expert
//! trajectories for imitation learning.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::builder::RangedU64ValueParser;
use clap::{Args, ValueEnum};
use ddn_dataset::hash::{dataset_fingerprint, keyed_seed};
use ddn_dataset::io::{DirLock, check_identity};
use ddn_metrics::{EpisodeRecord, Judge, ResultsTable, Setting, Summary};
use ddn_policy::eval::{
    EpisodeListConfig, EpisodeLists, Faults, HouseSet, RunFolder, evaluate, evaluate_with,
};
use ddn_policy::learned::{
    DdnAgent, DdnModels, ExploreAgent, ExploreModels, Grounded, Grounder, LearnedStop,
};
use ddn_policy::shard::Shard;
use ddn_policy::trajectory::{
    CollectConfig, TRAJECTORIES_FILE, Trajectory, collect_shard, split_name, write_trajectories,
};
use ddn_policy::{Agent, FbeAgent, OracleAgent, PolicyError, RandomAgent, rollout};
use ddn_sim_bridge::{
    Action, CameraConfig, EpisodeStart, HouseRef, HouseSplit, SimConfig, Simulator,
};
use rayon::prelude::*;
use serde_json::json;

use crate::args::{DatasetArg, bar, holder, write_atomic};

/// Most evaluation seeds (the table is mean(std) over them).
pub const MAX_SEEDS: u64 = 100;
/// Most episodes per setting of a fixed list.
pub const MAX_EPISODES: u64 = 20_000;
/// Most houses per house split kept prepared in memory (each a few MB of lattice and
/// triangles).
pub const MAX_HOUSES: u64 = 5_000;
/// Most expert trajectories of one collection.
pub const MAX_TRAJECTORIES: u64 = 200_000;
/// Image sizes the agent's camera may have (square).
pub const SIZES: std::ops::RangeInclusive<u64> = 16..=1024;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AgentArg {
    /// Uniform over the six actions; a random visible box at Done.
    Random,
    /// Follows the A* expert and names the true box (the upper bound; privileged).
    Oracle,
    /// Frontier-based exploration with an oracle recognizer (the paper's FBE*).
    Fbe,
    /// The learned DDN agent of a `ddn train policy` run (--checkpoint DIR); no privileged
    /// facts. It names at Done the proposal with the highest attribute score.
    Ddn,
    /// The modular DDN agent (beyond the paper): the --checkpoint run's front end and
    /// attribute module recognise, a map of the predicted depth and frontier exploration
    /// walk (--explore sets its thresholds); no privileged facts.
    Explore,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The agent.
    #[arg(long, value_enum)]
    agent: AgentArg,
    /// Evaluation seeds (0..N, N in 1..=100); the table reports mean(std) over them.
    #[arg(long, default_value_t = 3, value_parser = RangedU64ValueParser::<u64>::new().range(1..=MAX_SEEDS))]
    seeds: u64,
    /// Episodes per setting (1..=20000).
    #[arg(long, default_value_t = 500, value_parser = RangedU64ValueParser::<usize>::new().range(1..=MAX_EPISODES))]
    episodes: usize,
    /// Houses per house split the episodes are drawn from (1..=5000).
    #[arg(long, default_value_t = 200, value_parser = RangedU64ValueParser::<u64>::new().range(1..=MAX_HOUSES))]
    houses: u64,
    #[command(flatten)]
    dataset: DatasetArg,
    /// The run folder: run.json, episodes.json, records.jsonl (appended; a rerun resumes),
    /// results.*. One process at a time; a rerun with other settings is refused.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Also write, for the first K episodes of each setting (seed 0), a GIF of the
    /// first-person frames and a top-down map with the path.
    #[arg(long, default_value_t = 0, value_name = "K", value_parser = RangedU64ValueParser::<usize>::new().range(0..=MAX_EPISODES))]
    save_episodes: usize,
    /// Image size of the agent's camera (16..=1024).
    #[arg(long, default_value_t = 300, value_parser = RangedU64ValueParser::<u32>::new().range(SIZES))]
    size: u32,
    /// The policy run folder of `--agent ddn` (from `ddn train policy`).
    #[arg(long, value_name = "DIR")]
    checkpoint: Option<PathBuf>,
    /// Which weights of the `--checkpoint` run: `best` (the best closed-loop validation NSR
    /// over all phases), `bc-best` (behaviour cloning alone) or `dagger-N-best`.
    #[arg(long, default_value = "best", value_parser = parse_weights)]
    weights: String,
    /// How `--agent ddn` acts (default: as its training run validated it).
    #[arg(long, value_enum)]
    acting: Option<crate::policy_cmd::ActingArg>,
    /// A gate on `--agent ddn`'s Done, `score=S[,depth=D][,p=P]` (beyond the paper): the
    /// policy's Done stands only where some proposal has an attribute score of at least S
    /// (and a predicted depth of at most D metres); otherwise the agent takes its most
    /// likely move. With p=P the agent wants Done whenever the policy gives Done a
    /// probability of at least P, not only when Done is its choice. Choose them with
    /// `ddn validate --done-gate` on validation houses.
    #[arg(long, value_name = "GATE")]
    done_gate: Option<ddn_policy::learned::DoneGate>,
    /// The thresholds of `--agent explore`,
    /// `score=S[,depth=D][,p=P][,vg=C][,approach=A][,floor=F][,map=predicted|sensor]`:
    /// Done where a proposal has an attribute score of at least S and a predicted depth of
    /// at most D metres (and the run's policy gives Done a probability of at least P, and
    /// the --grounding selector's pick a confidence of at least C); it walks toward
    /// proposals of score A or more; depth hits below F metres are floor (default 0.25);
    /// the map is built from the predicted depth (RGB, the default) or the depth image.
    /// Choose them with `ddn validate --agent explore --explore ...` on validation houses.
    #[arg(long, value_name = "CONFIG")]
    explore: Option<ddn_policy::learned::ExploreConfig>,
    /// Give the agent the oracle's stop (privileged, a starred row): Done as soon as a
    /// satisfying object has pixels in the frame within 1.5 m, else the agent acts. It
    /// measures how often the agent's walk passes a place where Done succeeds; give a
    /// learned agent a Done gate no frame passes (`--done-gate score=-1,depth=0.01`, or
    /// `--explore depth=0.01,...`) to take its own stop away.
    #[arg(long)]
    oracle_stop: bool,
    /// A learned stop (beyond the paper): before each step the --grounding selector, which
    /// must abstain (`ddn train grounding --abstain`), reads the frame, and where its
    /// confidence that a right proposal is in view is at least C (0..=1) the agent calls
    /// Done and names that box; otherwise the agent acts. Give the policy `--done-gate
    /// never` to leave the stop to the selector alone. Choose C with `ddn validate
    /// --learned-stop` on validation houses.
    #[arg(long, value_name = "C", value_parser = parse_probability, conflicts_with = "oracle_stop")]
    learned_stop: Option<f32>,
    /// A check on `--agent ddn`'s Done (beyond the paper): where the policy wants Done and
    /// its gate lets it stand, the Done stands only if the --grounding selector, which must
    /// abstain, is at least C (0..=1) sure that a right proposal is in view; otherwise the
    /// agent takes its most likely move. The policy decides when, the selector vetoes;
    /// --learned-stop is the other way round. Choose C with `ddn validate --stop-check`.
    #[arg(long, value_name = "C", value_parser = parse_probability)]
    stop_check: Option<f32>,
    /// The way of acting and the Done gate chosen on validation houses by `ddn validate
    /// --out DIR` (its DIR/choice.json), for the same `--checkpoint` weights; instead of
    /// `--acting` and `--done-gate`.
    #[arg(long, value_name = "FILE", requires = "checkpoint", conflicts_with_all = ["acting", "done_gate", "learned_stop", "stop_check"])]
    choice: Option<PathBuf>,
    /// A selector run (`ddn train grounding`): every agent names its box at Done with its
    /// trained selector in the Done frame (the paper evaluates every method so). Default:
    /// CHECKPOINT/grounding when the --checkpoint folder holds one. Without one, each agent
    /// uses its own rule: the attribute argmax for ddn, the true box for the oracle and
    /// FBE*, a random visible object's box for random.
    #[arg(long, value_name = "DIR")]
    grounding: Option<PathBuf>,
    /// The text encoder's folder (for `--agent ddn`'s demand features).
    /// A sentence-transformers BERT folder (the default all-MiniLM-L6-v2) or a Hugging
    /// Face CLIP folder (config.json with text_config, model.safetensors, tokenizer.json).
    #[arg(long, value_name = "DIR", default_value = ddn_attribute::DEFAULT_MODEL_DIR)]
    model: PathBuf,
    /// Run only shard I of N (0 <= I < N): the episodes whose index is I modulo N, every
    /// seed, into OUT/shards/shard-I-of-N; `ddn merge OUT` joins the finished shards into
    /// the records and table one unsharded run writes.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    /// The simulator: ddn's embedded one, or AI2-THOR through the Python sidecar
    /// (`ai2thor==5.0.0`; needs --houses-seen and --houses-unseen, the houses AI2-THOR opens).
    #[arg(long, value_enum, default_value_t = SimArg::Embedded)]
    sim: SimArg,
    /// The seen-house settings' houses: a ProcTHOR JSON-lines file (ProcTHOR-10K's
    /// train.jsonl.gz), houses 0..--houses of it, named procthor:STEM/INDEX in the episode
    /// lists. Instead of the generator's training houses.
    #[arg(long, value_name = "FILE", requires = "houses_unseen")]
    houses_seen: Option<PathBuf>,
    /// The unseen-house settings' houses (ProcTHOR-10K's val.jsonl.gz or test.jsonl.gz).
    #[arg(long, value_name = "FILE", requires = "houses_seen")]
    houses_unseen: Option<PathBuf>,
    #[command(flatten)]
    thor: ThorArgs,
    /// Run again the episodes an earlier run recorded as failed by the simulator.
    #[arg(long)]
    retry_failed: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SimArg {
    /// ddn's embedded simulator.
    Embedded,
    /// AI2-THOR 5.0.0 through ddn's Python sidecar.
    Thor,
}

/// How `--sim thor` starts AI2-THOR.
#[derive(Debug, Clone, Args)]
pub struct ThorArgs {
    /// The Python interpreter that has ai2thor==5.0.0.
    #[arg(long, value_name = "PYTHON", default_value = "python3")]
    thor_python: PathBuf,
    /// A sidecar script instead of the one compiled into ddn (ddn-sim-bridge/python/ddn_thor.py).
    #[arg(long, value_name = "FILE")]
    thor_script: Option<PathBuf>,
    /// AI2-THOR's platform, e.g. CloudRendering on a machine without a display.
    #[arg(long, value_name = "NAME")]
    thor_platform: Option<String>,
    /// Seconds to wait for one answer of AI2-THOR (1..=3600; starting a house gets 5 times as long).
    #[arg(long, value_name = "SECONDS", default_value_t = 60, value_parser = RangedU64ValueParser::<u64>::new().range(1..=3600))]
    thor_timeout: u64,
}

impl ThorArgs {
    fn config(&self, size: u32) -> ddn_sim_bridge::ThorConfig {
        ddn_sim_bridge::ThorConfig {
            python: self.thor_python.clone(),
            script: self.thor_script.clone(),
            env: Vec::new(),
            width: size,
            height: size,
            platform: self.thor_platform.clone(),
            start_timeout: std::time::Duration::from_secs(5 * self.thor_timeout),
            step_timeout: std::time::Duration::from_secs(self.thor_timeout),
        }
    }
}

/// The split name of a ProcTHOR JSON-lines file: its name before `.jsonl` (`train` for
/// `train.jsonl.gz`).
fn split_of(path: &std::path::Path) -> String {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    name.split('.').next().unwrap_or(&name).to_owned()
}

/// The houses of the episode lists: the generator's, or ProcTHOR files' (with their JSON,
/// for AI2-THOR), and a fingerprint of the files' houses.
fn list_houses(
    cfg: &EpisodeListConfig,
    files: Option<(&PathBuf, &PathBuf)>,
) -> Result<(HouseSet, HashMap<HouseRef, String>, Option<String>)> {
    let Some((seen, unseen)) = files else {
        let houses = HouseSet::lazy(cfg.house_seeds(), &cfg.generator);
        return Ok((houses, HashMap::new(), None));
    };
    let indices: Vec<usize> = (0..cfg.houses_per_split as usize).collect();
    let mut houses = HouseSet::default();
    let mut json = HashMap::new();
    let mut hasher = <sha2::Sha256 as sha2::Digest>::new();
    for file in [seen, unseen] {
        let split = split_of(file);
        let lines = ddn_sim_bridge::load_house_lines(file, &indices)
            .with_context(|| format!("cannot read the houses of {}", file.display()))?;
        let prepared: Vec<_> = lines
            .into_par_iter()
            .map(|l| {
                let r = HouseRef::Procthor {
                    split: split.clone(),
                    index: l.index,
                };
                let p = ddn_sim_bridge::PreparedHouse::new(Arc::new(l.house.house))
                    .with_context(|| format!("{r} ({})", file.display()))?;
                Ok((r, p, l.json))
            })
            .collect::<Result<_>>()?;
        for (r, p, text) in prepared {
            sha2::Digest::update(&mut hasher, text.as_bytes());
            houses.insert(r.clone(), p);
            json.insert(r, text);
        }
    }
    let digest = sha2::Digest::finalize(hasher);
    let fp: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
    Ok((houses, json, Some(fp)))
}

/// What a finished shard writes (`done.json`), for `ddn merge`.
pub const SHARD_DONE: &str = "done.json";

type BoxedAgent = Box<dyn Agent<Error = PolicyError> + Send>;

/// The agent of one episode; `stream` seeds its randomness (`keyed_seed(eval seed,
/// episode id)`, so every (seed, episode) pair has its own stream).
fn make_agent(
    agent: AgentArg,
    camera: CameraConfig,
    stream: u64,
    learned: Option<&Learned>,
    grounder: Option<&Arc<Grounder>>,
    stop: Stop<'_>,
) -> BoxedAgent {
    let mut inner = own_agent(agent, camera, stream, learned);
    if let Stop::Oracle = stop {
        inner = Box::new(ddn_policy::OracleStop::new(inner));
    }
    match (stop, grounder) {
        (Stop::Learned(s), _) => Box::new(Grounded::with_stop(inner, s)),
        (_, Some(g)) => Box::new(Grounded::new(inner, g.clone())),
        (_, None) => inner,
    }
}

/// The learned stop that `flag` asks for at confidence `c` (None: not asked) with the
/// selector `grounder` of the run in `dir`: an error naming the flag when it is asked
/// without a selector or with one that does not abstain.
pub fn selector_stop(
    flag: &str,
    c: Option<f32>,
    grounder: Option<&Arc<Grounder>>,
    dir: Option<&std::path::Path>,
) -> Result<Option<LearnedStop>> {
    let Some(c) = c else {
        return Ok(None);
    };
    let Some(g) = grounder else {
        anyhow::bail!(
            "{flag} C is the confidence of a selector: give --grounding DIR (a run of `ddn train grounding --abstain`)"
        );
    };
    let stop = LearnedStop::new(g.clone(), c).with_context(|| {
        format!(
            "{flag} with the selector of {}",
            dir.map_or("--grounding".into(), |d| d.display().to_string())
        )
    })?;
    Ok(Some(stop))
}

/// Who may call Done besides the agent itself.
#[derive(Clone, Copy, Debug)]
enum Stop<'a> {
    /// Only the agent.
    Own,
    /// The oracle's stop (privileged).
    Oracle,
    /// A learned stop (its grounder also names the box).
    Learned(&'a LearnedStop),
}

/// A probability in 0..=1.
pub fn parse_probability(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a probability in 0..=1")),
    }
}

/// The agent with its own way of naming the box.
fn own_agent(
    agent: AgentArg,
    camera: CameraConfig,
    stream: u64,
    learned: Option<&Learned>,
) -> BoxedAgent {
    match (agent, learned) {
        (AgentArg::Ddn, Some(Learned::Ddn((name, models, acting)))) => Box::new(
            DdnAgent::with_acting(name.clone(), models.clone(), *acting, stream),
        ),
        (AgentArg::Explore, Some(Learned::Explore(name, models))) => {
            Box::new(ExploreAgent::new(name.clone(), models.clone(), stream))
        }
        (AgentArg::Random, _) | (AgentArg::Ddn | AgentArg::Explore, _) => {
            Box::new(RandomAgent::new(stream))
        }
        (AgentArg::Oracle, _) => Box::new(OracleAgent::new()),
        (AgentArg::Fbe, _) => Box::new(FbeAgent::new(camera, stream)),
    }
}

pub fn parse_weights(s: &str) -> std::result::Result<String, String> {
    let ok = s == "best"
        || s == "bc-best"
        || s.strip_prefix("dagger-")
            .and_then(|r| r.strip_suffix("-best"))
            .is_some_and(|n| n.parse::<u32>().is_ok());
    if ok {
        Ok(s.to_owned())
    } else {
        Err(format!("{s:?} is not best, bc-best or dagger-N-best"))
    }
}

/// The learned agent's name, models and how it acts.
type DdnRun = (String, Arc<DdnModels>, ddn_policy::learned::Acting);

/// The agent made from a `--checkpoint` run: the learned policy, or the explorer on its
/// step encoder.
#[derive(Clone)]
enum Learned {
    Ddn(DdnRun),
    Explore(String, Arc<ExploreModels>),
}

/// The learned agent (`--agent ddn` or `explore`) and its checkpoint's fingerprint.
fn ddn_models(
    args: &EvalArgs,
    texts: &crate::policy_cmd::SharedTexts<'_>,
    grounder: Option<&Arc<Grounder>>,
    check: Option<LearnedStop>,
) -> Result<Option<(Learned, String)>> {
    let Some(dir) = &args.checkpoint else {
        if matches!(args.agent, AgentArg::Ddn | AgentArg::Explore) {
            anyhow::bail!(
                "--agent {} needs --checkpoint DIR, a folder written by `ddn train policy`",
                if matches!(args.agent, AgentArg::Ddn) {
                    "ddn"
                } else {
                    "explore"
                }
            );
        }
        return Ok(None);
    };
    if !matches!(args.agent, AgentArg::Ddn | AgentArg::Explore) {
        anyhow::bail!("--checkpoint is for --agent ddn and --agent explore only");
    }
    // (--explore with another agent is refused before this.)
    if matches!(args.agent, AgentArg::Explore) && args.explore.is_none() {
        anyhow::bail!(
            "--explore CONFIG sets the thresholds of --agent explore, which needs them (e.g. --explore score=0.7,depth=1.5,approach=0.6)"
        );
    }
    let device = candle_core::Device::Cpu;
    let text = texts.encoder()?;
    let (spec, encoder, policy) = crate::policy_cmd::load_agent(dir, &args.weights, text, &device)?;
    if spec.dataset != args.dataset.describe() {
        anyhow::bail!(
            "{}: the policy was trained on dataset {}, this evaluation uses {}",
            dir.display(),
            spec.dataset,
            args.dataset.describe()
        );
    }
    if text.id() != spec.text_encoder {
        anyhow::bail!(
            "{}: the policy was trained with text encoder {}, --model gives {}",
            dir.display(),
            spec.text_encoder,
            text.id()
        );
    }
    let models = Arc::new(
        DdnModels::new(
            encoder,
            spec.boxes,
            policy,
            texts.table()?,
            spec.words.clone().map(Arc::new),
            device,
        )?
        .with_done_gate(args.done_gate)
        .with_context(|| format!("--done-gate for the policy of {}", dir.display()))?
        .with_stop_check(check),
    );
    if let Some(config) = args.explore {
        let camera = CameraConfig::with_size(args.size, args.size);
        let explorer = ExploreModels::new(models, grounder.cloned(), camera, config)
            .with_context(|| format!("--agent explore on the stages of {}", dir.display()))?;
        let name = format!("ddn-explore ({config})");
        // The explorer reads the run's encoder, and with p= its policy's Done.
        let fp = crate::policy_cmd::checkpoint_fingerprint(dir, &args.weights)?;
        return Ok(Some((Learned::Explore(name, Arc::new(explorer)), fp)));
    }
    let acting = args.acting.unwrap_or(spec.acting);
    let mut name = match args
        .weights
        .strip_prefix("dagger-")
        .and_then(|r| r.strip_suffix("-best"))
    {
        Some(round) => format!(
            "{} + DAgger ({round} round{})",
            spec.name,
            if round == "1" { "" } else { "s" }
        ),
        None => spec.name,
    };
    if let Some(g) = args.done_gate {
        name = format!("{name} + Done gate ({g})");
    }
    if let Some(c) = args.stop_check {
        name = format!("{name} + stop check ({c})");
    }
    Ok(Some((
        Learned::Ddn((name, models, acting.acting())),
        crate::policy_cmd::checkpoint_fingerprint(dir, &args.weights)?,
    )))
}

pub fn eval(mut args: EvalArgs) -> Result<()> {
    let t_start = std::time::Instant::now();
    if let (Some(file), Some(dir)) = (&args.choice, &args.checkpoint) {
        let (c, gate) = crate::policy_cmd::Choice::read_for(file, dir, &args.weights)?;
        args.acting = Some(c.acting);
        args.done_gate = gate;
        args.learned_stop = c.learned_stop;
        args.stop_check = c.stop_check;
    }
    let dataset = args.dataset.load()?;
    let mut cfg = EpisodeListConfig::new(&dataset);
    cfg.per_setting = args.episodes;
    cfg.houses_per_split = args.houses;
    let files = args.houses_seen.as_ref().zip(args.houses_unseen.as_ref());
    if let Some((seen, unseen)) = files {
        cfg.procthor = Some(ddn_policy::eval::ProcthorSplits {
            seen: split_of(seen),
            unseen: split_of(unseen),
        });
    }
    if args.sim == SimArg::Thor && files.is_none() {
        anyhow::bail!(
            "--sim thor needs --houses-seen FILE and --houses-unseen FILE (ProcTHOR JSON lines, e.g. ProcTHOR-10K's train.jsonl.gz and val.jsonl.gz): AI2-THOR opens those houses, not the embedded generator's"
        );
    }
    if args.sim == SimArg::Thor && args.save_episodes > 0 {
        anyhow::bail!(
            "--save-episodes draws the embedded simulator's frames; use it with --sim embedded"
        );
    }
    if args.explore.is_some() && !matches!(args.agent, AgentArg::Explore) {
        anyhow::bail!("--explore CONFIG is for --agent explore only");
    }
    let camera = CameraConfig::with_size(args.size, args.size);
    let agent_arg = args.agent;
    let demands: Vec<&str> = dataset.demands().iter().map(|d| d.text.as_str()).collect();
    let device = candle_core::Device::Cpu;
    let texts = crate::policy_cmd::SharedTexts::new(&args.model, &demands, &device);
    // A policy run folder that holds a selector run in grounding/ uses it by default.
    let grounding_dir = args.grounding.clone().or_else(|| {
        args.checkpoint
            .as_ref()
            .map(|c| c.join("grounding"))
            .filter(|d| d.join(crate::grounding_cmd::GROUNDING_FILE).is_file())
    });
    let grounding = match &grounding_dir {
        Some(dir) => {
            let (g, spec, fp) = crate::grounding_cmd::load_grounder(dir, &texts, &device)?;
            if spec.dataset != args.dataset.describe() || spec.camera != args.size {
                anyhow::bail!(
                    "{}: the selector was trained on dataset {} with {} px frames, this evaluation uses {} with {} px",
                    dir.display(),
                    spec.dataset,
                    spec.camera,
                    args.dataset.describe(),
                    args.size
                );
            }
            Some((g, fp))
        }
        None => None,
    };
    let grounder = grounding.as_ref().map(|(g, _)| g.clone());
    let dir = grounding_dir.as_deref();
    let learned_stop = selector_stop("--learned-stop", args.learned_stop, grounder.as_ref(), dir)?;
    let stop = match (&learned_stop, args.oracle_stop) {
        (Some(s), _) => Stop::Learned(s),
        (None, true) => Stop::Oracle,
        (None, false) => Stop::Own,
    };
    let check = selector_stop("--stop-check", args.stop_check, grounder.as_ref(), dir)?;
    if check.is_some() && !matches!(args.agent, AgentArg::Ddn) {
        anyhow::bail!("--stop-check checks the policy's Done: it is for --agent ddn");
    }
    let ddn = ddn_models(&args, &texts, grounder.as_ref(), check)?;
    let ddn_ref = ddn.as_ref().map(|(run, _)| run.clone());
    let name = make_agent(agent_arg, camera, 0, ddn_ref.as_ref(), None, stop)
        .name()
        .to_owned();
    let caption = match (&grounding, &grounding_dir) {
        (Some((g, fp)), Some(dir)) => format!(
            "Selector at Done: {} on {} ({}, weights {fp}).",
            g.name(),
            match g.proposals() {
                ddn_policy::learned::Proposals::Learned => "the learned proposals",
                ddn_policy::learned::Proposals::Segmentation =>
                    "segmentation proposals* (the true boxes: privileged)",
            },
            dir.display()
        ),
        _ => format!(
            "Selector at Done: the agent's own ({}).",
            match agent_arg {
                _ if args.oracle_stop => "the true box, privileged",
                AgentArg::Ddn | AgentArg::Explore => "the attribute argmax",
                AgentArg::Oracle | AgentArg::Fbe => "the true box, privileged",
                AgentArg::Random => "a random visible object's box, privileged",
            }
        ),
    };
    let caption = match &learned_stop {
        Some(s) => format!(
            "{caption} Learned stop: Done where the selector's confidence that a right proposal is in view is at least {}.",
            s.threshold()
        ),
        None => caption,
    };
    let mut identity = json!({
        "command": "eval",
        "ddn_version": env!("CARGO_PKG_VERSION"),
        "agent": name,
        "agent_checkpoint": ddn.as_ref().map(|d| d.1.clone()),
        "acting": ddn.as_ref().and_then(|d| match &d.0 {
            Learned::Ddn(r) => Some(format!("{:?}", r.2)),
            Learned::Explore(..) => None,
        }),
        "camera": {"width": camera.width, "height": camera.height},
        "dataset": args.dataset.describe(),
        "dataset_fingerprint": dataset_fingerprint(&dataset),
        "episodes": cfg,
    });
    let (houses, house_json, houses_fp) = list_houses(&cfg, files)?;
    // Only runs that use them name the simulator and the house files, so folders written
    // before resume.
    if args.sim == SimArg::Thor {
        identity["sim"] = json!("thor");
    }
    if let Some(fp) = &houses_fp {
        identity["house_files"] = json!(fp);
    }
    // Only gated agents name a gate, so folders written before the gate resume.
    if let Some(g) = args.done_gate {
        identity["done_gate"] = json!(g);
    }
    if let Some(c) = args.explore {
        identity["explore"] = json!(c);
    }
    if args.oracle_stop {
        identity["oracle_stop"] = json!(true);
    }
    if let Some(c) = args.learned_stop {
        identity["learned_stop"] = json!(c);
    }
    if let Some(c) = args.stop_check {
        identity["stop_check"] = json!(c);
    }
    // Only runs with a selector name one, so folders written before selectors resume.
    if let Some((_, fp)) = &grounding {
        identity["selector"] = json!(fp);
    }
    let shard = args.shard.filter(|s| !s.is_whole());
    let out = match shard {
        Some(s) => {
            identity["shard"] = json!(s.to_string());
            s.folder(&args.out)
        }
        None => args.out.clone(),
    };
    let run = RunFolder::open(&out, &holder(), &identity)?;
    let t0 = std::time::Instant::now();
    let (lists, drawn) = run.episode_lists(&dataset, &cfg, &houses)?;
    if drawn {
        note!(
            "drew {} episodes in {:.1} s",
            lists.episodes.len(),
            t0.elapsed().as_secs_f64()
        );
    }
    for (s, c) in &lists.skipped {
        if c.total() > 0 {
            let reasons: Vec<String> = c.0.iter().map(|(k, v)| format!("{k}: {v}")).collect();
            note!("{s}: skipped {} draws ({})", c.total(), reasons.join("; "));
        }
    }
    let seeds: Vec<u64> = (0..args.seeds).collect();
    let sim_cfg = SimConfig {
        camera,
        render: false,
    };
    let mut log = run.records()?;
    if args.retry_failed {
        let n = log.drop_failed()?;
        note!("running again {n} episodes the simulator failed before");
    }
    let mine: std::borrow::Cow<'_, [ddn_sim_bridge::Episode]> = match shard {
        Some(s) => lists
            .episodes
            .iter()
            .enumerate()
            .filter(|(k, _)| s.contains(*k))
            .map(|(_, e)| e.clone())
            .collect(),
        None => std::borrow::Cow::Borrowed(&lists.episodes),
    };
    let pb = bar((seeds.len() * mine.len()) as u64, "episodes");
    let t_eval = std::time::Instant::now();
    let agent_of = |seed: u64, e: &ddn_sim_bridge::Episode| {
        make_agent(
            agent_arg,
            camera,
            keyed_seed(seed, &e.id),
            ddn_ref.as_ref(),
            grounder.as_ref(),
            stop,
        )
    };
    let progress = |done: usize, _: usize| pb.set_position(done as u64);
    let records = match args.sim {
        SimArg::Embedded => evaluate(
            &mine,
            &seeds,
            |h: &HouseRef| houses.simulator(h, sim_cfg),
            agent_of,
            &mut log,
            &progress,
        )?,
        SimArg::Thor => {
            let thor = args.thor.config(args.size);
            // One Unity process per worker thread: each episode resets it to its house.
            let pool = ddn_sim_bridge::ThorPool::new();
            evaluate_with(
                &mine,
                &seeds,
                |h: &HouseRef| {
                    let (Some(p), Some(text)) = (houses.get(h), house_json.get(h)) else {
                        return Err(ddn_sim_bridge::ThorError::Failed(format!(
                            "house {h} is not among the loaded houses"
                        )));
                    };
                    pool.start(thor.clone(), p.house.clone(), text)
                },
                agent_of,
                &mut log,
                &progress,
                Faults::Record,
            )?
        }
    };
    pb.finish_and_clear();
    let failed: Vec<&EpisodeRecord> = records.iter().filter(|r| r.failure.is_some()).collect();
    if let Some(first) = failed.first() {
        note!(
            "{} of {} episodes failed in the simulator and count as failures (first: {} seed {}: {}); `--retry-failed` runs them again",
            failed.len(),
            records.len(),
            first.episode_id,
            first.seed,
            crate::shorten_line(first.failure.as_deref().unwrap_or(""))
        );
    }
    if let Some(s) = shard {
        let done = json!({"agent": name, "caption": caption, "seeds": seeds,
                          "episodes": mine.len(), "records": records.len()});
        run.write(SHARD_DONE, serde_json::to_string_pretty(&done)?.as_bytes())?;
        note!(
            "shard {s}: {} episodes x {} seeds in {:.1} s into {}; `ddn merge {}` joins the shards once all {} are done",
            mine.len(),
            seeds.len(),
            t_eval.elapsed().as_secs_f64(),
            out.display(),
            args.out.display(),
            s.count
        );
        return Ok(());
    }
    let summary = Summary::from_records(&records, Judge::DDN)?;
    let mut table = ResultsTable::default();
    table.push(name.clone(), summary);
    out_raw!("{caption}\n\n{}", table.to_markdown());
    run.write_results(&table, &caption)?;
    let steps: u64 = records.iter().map(|r| r.steps as u64).sum();
    note!(
        "{name}: {} episodes, {steps} steps; evaluation {:.1} s, whole command {:.1} s; wrote {}",
        records.len(),
        t_eval.elapsed().as_secs_f64(),
        t_start.elapsed().as_secs_f64(),
        args.out.display()
    );
    if args.save_episodes > 0 {
        save_episodes(
            &args,
            &run,
            &lists,
            &houses,
            camera,
            ddn_ref.as_ref(),
            (grounder.as_ref(), stop),
        )?;
    }
    Ok(())
}

fn save_episodes(
    args: &EvalArgs,
    run: &RunFolder,
    lists: &EpisodeLists,
    houses: &HouseSet,
    camera: CameraConfig,
    learned: Option<&Learned>,
    (grounder, stop): (Option<&Arc<Grounder>>, Stop<'_>),
) -> Result<()> {
    let dir = run.path("episodes");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let cfg = SimConfig {
        camera,
        render: true,
    };
    for setting in Setting::ALL {
        for e in lists
            .episodes
            .iter()
            .filter(|e| e.setting == setting)
            .take(args.save_episodes)
        {
            let mut sim = houses.simulator(&e.house, cfg)?;
            let stem = e.id.replace('/', "_");
            let gif = dir.join(format!("{stem}.gif"));
            let r = match learned {
                // The learned agents' frames carry their proposals and attribute scores.
                Some(Learned::Ddn((name, models, acting))) if !args.oracle_stop => {
                    let agent = DdnAgent::with_acting(
                        name.clone(),
                        models.clone(),
                        *acting,
                        keyed_seed(0, &e.id),
                    );
                    record_episode(agent, &mut sim, e, grounder, stop, &gif)?
                }
                Some(Learned::Explore(name, models)) if !args.oracle_stop => {
                    let agent =
                        ExploreAgent::new(name.clone(), models.clone(), keyed_seed(0, &e.id));
                    record_episode(agent, &mut sim, e, grounder, stop, &gif)?
                }
                _ => {
                    let mut agent = make_agent(
                        args.agent,
                        camera,
                        keyed_seed(0, &e.id),
                        learned,
                        grounder,
                        stop,
                    );
                    let r = rollout(&mut sim, e, &mut agent, 0, true)?;
                    crate::images::write_gif(&gif, &r.frames)?;
                    r
                }
            };
            let map = dir.join(format!("{stem}_map.png"));
            let trail: Vec<[f32; 2]> = r.poses.iter().map(|p| [p.x(), p.z()]).collect();
            let last = r.poses.last().copied().unwrap_or(e.start);
            crate::images::top_down(&map, sim.house(), &[e.start, last], &trail)?;
            out!("wrote {} and {}", gif.display(), map.display());
        }
    }
    Ok(())
}

/// Runs episode `e` with `agent` (named by `grounder`'s selector when given) and writes
/// its frames as the GIF `gif`, each with the five best-scored proposals of that step.
fn record_episode<A: SeesFeatures>(
    agent: A,
    sim: &mut ddn_sim_bridge::EmbeddedSim,
    e: &ddn_sim_bridge::Episode,
    grounder: Option<&Arc<Grounder>>,
    stop: Stop<'_>,
    gif: &std::path::Path,
) -> Result<ddn_policy::Rollout> {
    let mut agent = Recorder {
        inner: agent,
        seen: Vec::new(),
    };
    let r = match (stop, grounder) {
        (Stop::Learned(s), _) => {
            let mut grounded = Grounded::with_stop(&mut agent, s);
            rollout(sim, e, &mut grounded, 0, true)?
        }
        (_, Some(g)) => {
            let mut grounded = Grounded::new(&mut agent, g.clone());
            rollout(sim, e, &mut grounded, 0, true)?
        }
        (_, None) => rollout(sim, e, &mut agent, 0, true)?,
    };
    let frames = r
        .frames
        .iter()
        .zip(&agent.seen)
        .map(|(f, boxes)| {
            let rgb = crate::images::draw_boxes(f.rgb.clone(), f.width, f.height, boxes)?;
            let mut f = (**f).clone();
            f.rgb = rgb;
            Ok(Arc::new(f))
        })
        .collect::<Result<Vec<_>>>()?;
    crate::images::write_gif(gif, &frames)?;
    Ok(r)
}

/// A learned agent whose last step's features (proposals and their attribute scores) can
/// be drawn.
trait SeesFeatures: Agent<Error = PolicyError> {
    fn last_features(&self) -> Option<&ddn_policy::learned::StepFeatures>;
}

impl SeesFeatures for DdnAgent {
    fn last_features(&self) -> Option<&ddn_policy::learned::StepFeatures> {
        DdnAgent::last_features(self)
    }
}

impl SeesFeatures for ExploreAgent {
    fn last_features(&self) -> Option<&ddn_policy::learned::StepFeatures> {
        ExploreAgent::last_features(self)
    }
}

/// A learned agent, keeping each step's five best-scored proposals for the pictures.
struct Recorder<A> {
    inner: A,
    seen: Vec<Vec<(ddn_metrics::BBox, String)>>,
}

impl<A: SeesFeatures> Agent for Recorder<A> {
    type Error = PolicyError;
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn reset(&mut self, task: &ddn_policy::Task<'_>) -> Result<(), PolicyError> {
        self.inner.reset(task)
    }
    fn act(&mut self, obs: &ddn_sim_bridge::Observation) -> Result<Action, PolicyError> {
        let a = self.inner.act(obs)?;
        let mut boxes: Vec<(ddn_metrics::BBox, String)> = Vec::new();
        if let Some(f) = self.inner.last_features() {
            let mut order: Vec<usize> = (0..f.scores.len()).collect();
            order.sort_by(|&i, &j| f.scores[j].total_cmp(&f.scores[i]));
            for &i in order.iter().take(5) {
                boxes.push((f.percept.proposals[i].bbox, format!("{:.2}", f.scores[i])));
            }
        }
        self.seen.push(boxes);
        Ok(a)
    }
    fn select_box(
        &mut self,
        obs: &ddn_sim_bridge::Observation,
        frame: &ddn_sim_bridge::Frame,
    ) -> Result<Option<ddn_metrics::BBox>, PolicyError> {
        self.inner.select_box(obs, frame)
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum CollectSplit {
    /// Training houses.
    Train,
    /// Validation houses.
    Val,
}

#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Which houses.
    #[arg(long, value_enum)]
    split: CollectSplit,
    /// Trajectories to collect (1..=200000).
    #[arg(long, value_parser = RangedU64ValueParser::<usize>::new().range(1..=MAX_TRAJECTORIES))]
    episodes: usize,
    /// Houses of the split to draw from (1..=5000).
    #[arg(long, default_value_t = 1000, value_parser = RangedU64ValueParser::<u64>::new().range(1..=MAX_HOUSES))]
    houses: u64,
    /// Seed of the draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    dataset: DatasetArg,
    /// Output folder: run.json, trajectories.jsonl (and frames/ with --frames).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Also save every frame of every trajectory as PNG (large).
    #[arg(long)]
    frames: bool,
    /// Image size of the agent's camera, for target boxes and frames (16..=1024).
    #[arg(long, default_value_t = 300, value_parser = RangedU64ValueParser::<u32>::new().range(SIZES))]
    size: u32,
    /// Collect only shard I of N (0 <= I < N): the trajectories whose index is I modulo N,
    /// into OUT/shards/shard-I-of-N; `ddn merge OUT` joins the finished shards.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    /// Expert noise (DART, beyond the paper), a probability in [0, 0.5]: at each step
    /// before Done the action taken is, with this probability, a random move instead of the
    /// expert's, whose action stays the label, and the expert plans again from where the
    /// noise led. The trajectories then show the states beside the expert's path (walls,
    /// blocked moves) with what to do there, which only DAgger rollouts showed before.
    #[arg(long, default_value_t = 0.0, value_parser = parse_noise)]
    noise: f32,
    /// The instructions to draw: `seen` (the paper's training instructions), or `wide`
    /// (beyond the paper): the seen and attribute-train instructions less every unseen and
    /// attribute-val one, the language the attribute module learns from (`held-out`: the
    /// attribute-val ones that are neither seen nor unseen, for validation).
    #[arg(long, value_enum, default_value_t = crate::policy_cmd::InstructionsArg::Seen)]
    pub instructions: crate::policy_cmd::InstructionsArg,
}

fn parse_noise(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=0.5).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a noise probability in [0, 0.5]")),
    }
}

impl CollectArgs {
    /// A collection without frames (what `ddn train policy` runs when it is given no
    /// trajectories): training houses when `train`, validation houses otherwise.
    pub fn new(
        train: bool,
        episodes: usize,
        houses: u64,
        seed: u64,
        dataset: DatasetArg,
        out: PathBuf,
        size: u32,
    ) -> CollectArgs {
        CollectArgs {
            split: if train {
                CollectSplit::Train
            } else {
                CollectSplit::Val
            },
            episodes,
            houses,
            seed,
            dataset,
            out,
            frames: false,
            size,
            shard: None,
            noise: 0.0,
            instructions: crate::policy_cmd::InstructionsArg::Seen,
        }
    }
}

pub fn collect(args: CollectArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    if matches!(args.split, CollectSplit::Train) {
        args.instructions.for_training()?;
    }
    let dataset = args.instructions.apply(args.dataset.load()?)?;
    let split = match args.split {
        CollectSplit::Train => HouseSplit::Train,
        CollectSplit::Val => HouseSplit::Val,
    };
    let cfg = CollectConfig {
        split,
        episodes: args.episodes,
        houses: args.houses,
        seed: args.seed,
        camera: CameraConfig::with_size(args.size, args.size),
        noise: args.noise,
    };
    let mut identity = json!({
        "command": "collect",
        "ddn_version": env!("CARGO_PKG_VERSION"),
        "collect": cfg,
        "frames": args.frames,
        "dataset": args.dataset.describe(),
        "dataset_fingerprint": dataset_fingerprint(&dataset),
    });
    // Only other instructions say so, so seen collections keep their identity.
    if args.instructions != crate::policy_cmd::InstructionsArg::Seen {
        identity["instructions"] = json!(args.instructions);
    }
    let shard = args.shard.unwrap_or(Shard::WHOLE);
    let out = if shard.is_whole() {
        args.out.clone()
    } else {
        identity["shard"] = json!(shard.to_string());
        shard.folder(&args.out)
    };
    let _lock = DirLock::acquire(&out, &holder())?;
    check_identity(&out, &identity)?;
    let seeds: Vec<u64> = (0..args.houses).map(|i| split.seed(i)).collect();
    // Each house is generated when a draw first picks it: a few validation trajectories
    // from 200 houses touch a handful.
    let houses = HouseSet::lazy(seeds, &ddn_sim_bridge::GeneratorConfig::default());
    let pb = bar(args.episodes as u64, "trajectories");
    let collected = collect_shard(&dataset, &cfg, &houses, shard, &|| pb.inc(1))?;
    pb.finish_and_clear();
    let trajectories = &collected.trajectories;
    let path = out.join(TRAJECTORIES_FILE);
    write_trajectories(&path, trajectories)?;
    if args.frames {
        save_frames(&out, &houses, cfg.camera, trajectories)?;
    }
    if !shard.is_whole() {
        let done = json!({"trajectories": trajectories.len(), "skipped": collected.skipped.0});
        write_atomic(&out.join(SHARD_DONE), &serde_json::to_string_pretty(&done)?)?;
    }
    let n = trajectories.len();
    let no_box = trajectories
        .iter()
        .filter(|t| t.target_box.is_none())
        .count();
    let steps: usize = trajectories.iter().map(|t| t.actions.len()).sum();
    out!(
        "{n} {} trajectories ({steps} steps, {:.1} per trajectory; {no_box} without a box at {} px) in {:.1} s ({} of {} houses used); skipped draws: {}; wrote {}",
        split_name(split),
        steps as f64 / n.max(1) as f64,
        args.size,
        t0.elapsed().as_secs_f64(),
        houses.prepared(),
        args.houses,
        collected.skipped.total(),
        path.display()
    );
    for (k, v) in &collected.skipped.0 {
        out!("  skipped ({k}): {v}");
    }
    if args.noise > 0.0 {
        let noisy: usize = trajectories
            .iter()
            .map(|t| {
                t.actions
                    .iter()
                    .zip(t.labels())
                    .filter(|(a, l)| a != l)
                    .count()
            })
            .sum();
        let blocked: usize = trajectories
            .iter()
            .map(|t| {
                let prev = ddn_policy::learned::prepare::previous_actions(t);
                prev.iter()
                    .filter(|&&p| usize::from(p) == ddn_policy::learned::model::BLOCKED_MOVE)
                    .count()
            })
            .sum();
        out!(
            "  expert noise {}: {noisy} of the {steps} actions taken were noise; {blocked} moves blocked",
            args.noise
        );
    }
    Ok(())
}

fn save_frames(
    out: &std::path::Path,
    houses: &HouseSet,
    camera: CameraConfig,
    ts: &[Trajectory],
) -> Result<()> {
    let pb = bar(ts.len() as u64, "frames");
    let cfg = SimConfig {
        camera,
        render: true,
    };
    ts.par_iter().try_for_each(|t| -> Result<()> {
        let mut sim = houses.simulator(&t.house, cfg)?;
        let dir = out.join("frames").join(t.id.replace('/', "_"));
        std::fs::create_dir_all(&dir)?;
        sim.reset(&EpisodeStart {
            pose: t.poses[0],
            max_steps: ddn_sim_bridge::MAX_STEPS,
        })?;
        for (k, a) in std::iter::once(None)
            .chain(t.actions.iter().map(Some))
            .enumerate()
        {
            if let Some(a) = a {
                if *a == Action::Done {
                    break;
                }
                sim.step(*a)?;
            }
            let f = sim.render_now()?;
            crate::images::write_rgb(&dir.join(format!("{k:03}.png")), f)?;
        }
        pb.inc(1);
        Ok(())
    })?;
    pb.finish_and_clear();
    Ok(())
}
