//! `ddn eval` and `ddn collect`: fixed-episode evaluation of the baselines, and expert
//! trajectories for imitation learning.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ddn_dataset::Dataset;
use ddn_metrics::{Judge, ResultsTable, Setting, Summary};
use ddn_policy::eval::{EpisodeListConfig, EpisodeLists, HouseSet, evaluate, make_episode_lists};
use ddn_policy::{Agent, FbeAgent, OracleAgent, RandomAgent, rollout};
use ddn_sim_bridge::{
    Action, CameraConfig, EmbeddedSim, Expert, ExpertConfig, GeneratorConfig, HouseSplit, Pose,
    SimConfig, Simulator, SkipCounts,
};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AgentArg {
    /// Uniform over the six actions; a random visible box at Done.
    Random,
    /// Follows the A* expert and names the true box (the upper bound; privileged).
    Oracle,
    /// Frontier-based exploration with an oracle recognizer (the paper's FBE*).
    Fbe,
}

/// Which dataset the instructions come from.
#[derive(Debug, Args)]
pub struct DatasetArg {
    /// An official DDN dataset folder; without it, the bundled dataset.
    #[arg(long, value_name = "DIR")]
    official: Option<PathBuf>,
}

impl DatasetArg {
    fn load(&self) -> Result<Dataset> {
        load_dataset(self.official.as_deref())
    }
}

/// The official dataset in `official`, or the bundled one.
pub fn load_dataset(official: Option<&Path>) -> Result<Dataset> {
    Ok(match official {
        Some(d) => {
            ddn_dataset::official::load(d)
                .with_context(|| format!("cannot load the official dataset in {}", d.display()))?
                .0
        }
        None => ddn_dataset::bundled()?,
    })
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The agent.
    #[arg(long, value_enum)]
    agent: AgentArg,
    /// Evaluation seeds (0..N); the table reports mean(std) over them.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Episodes per setting.
    #[arg(long, default_value_t = 500)]
    episodes: usize,
    /// Houses per house split the episodes are drawn from.
    #[arg(long, default_value_t = 200)]
    houses: u64,
    #[command(flatten)]
    dataset: DatasetArg,
    /// The run folder: episodes.json, records.jsonl (appended; a rerun resumes), results.*.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Also write, for the first K episodes of each setting (seed 0), a GIF of the
    /// first-person frames and a top-down map with the path.
    #[arg(long, default_value_t = 0, value_name = "K")]
    save_episodes: usize,
    /// Image size of the agent's camera.
    #[arg(long, default_value_t = 300)]
    size: u32,
}

pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .map(|s| s.progress_chars("=> "))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_message(what.to_owned());
    pb
}

use ddn_dataset::hash::keyed_seed as mix;

pub fn write_atomic(path: &Path, text: &str) -> Result<()> {
    ddn_dataset::io::write_atomic(path, text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Loads the episode lists of the run folder, or draws and writes them.
fn episode_lists(
    dataset: &Dataset,
    cfg: &EpisodeListConfig,
    houses: &HouseSet,
    out: &Path,
) -> Result<EpisodeLists> {
    let path = out.join("episodes.json");
    if path.exists() {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let lists: EpisodeLists = serde_json::from_str(&text)
            .with_context(|| format!("{} is not an episode list written by ddn", path.display()))?;
        if lists.config != *cfg {
            bail!(
                "{} was drawn with other settings (episodes {}, houses {}, dataset {}); use another --out or delete it",
                path.display(),
                lists.config.per_setting,
                lists.config.houses_per_split,
                lists.config.dataset
            );
        }
        return Ok(lists);
    }
    let t0 = std::time::Instant::now();
    let lists = make_episode_lists(dataset, cfg, houses)?;
    eprintln!(
        "drew {} episodes in {:.1} s",
        lists.episodes.len(),
        t0.elapsed().as_secs_f64()
    );
    write_atomic(&path, &serde_json::to_string(&lists)?)?;
    Ok(lists)
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let t_start = std::time::Instant::now();
    let dataset = args.dataset.load()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut cfg = EpisodeListConfig::new(&dataset);
    cfg.per_setting = args.episodes;
    cfg.houses_per_split = args.houses;
    let houses =
        HouseSet::generate(cfg.house_seeds(), &cfg.generator).context("cannot build the houses")?;
    let lists = episode_lists(&dataset, &cfg, &houses, &args.out)?;
    for (s, c) in &lists.skipped {
        if c.total() > 0 {
            let reasons: Vec<String> = c.0.iter().map(|(k, v)| format!("{k}: {v}")).collect();
            eprintln!("{s}: skipped {} draws ({})", c.total(), reasons.join("; "));
        }
    }
    let camera = CameraConfig::with_size(args.size, args.size);
    let seeds: Vec<u64> = (0..args.seeds).collect();
    let agent = args.agent;
    let make = move |seed: u64, e: &ddn_sim_bridge::Episode| -> Box<dyn Agent + Send> {
        match agent {
            AgentArg::Random => Box::new(RandomAgent::new(mix(seed, &e.id))),
            AgentArg::Oracle => Box::new(OracleAgent::new()),
            AgentArg::Fbe => Box::new(FbeAgent::new(camera, mix(seed, &e.id))),
        }
    };
    let name = make(0, &lists.episodes[0]).name().to_owned();
    let log = args.out.join("records.jsonl");
    let pb = bar((seeds.len() * lists.episodes.len()) as u64, "episodes");
    let t_eval = std::time::Instant::now();
    let records = evaluate(
        &lists.episodes,
        &houses,
        &seeds,
        make,
        camera,
        &log,
        &|done, _| pb.set_position(done as u64),
    )?;
    pb.finish_and_clear();
    let summary = Summary::from_records(&records, Judge::DDN)?;
    let mut table = ResultsTable::default();
    table.push(name.clone(), summary);
    let md = table.to_markdown();
    print!("{md}");
    write_atomic(&args.out.join("results.md"), &md)?;
    write_atomic(&args.out.join("results.csv"), &table.to_csv())?;
    write_atomic(&args.out.join("results.json"), &table.to_json()?)?;
    let steps: u64 = records.iter().map(|r| r.steps as u64).sum();
    eprintln!(
        "{name}: {} episodes, {steps} steps; evaluation {:.1} s, whole command {:.1} s; wrote {}",
        records.len(),
        t_eval.elapsed().as_secs_f64(),
        t_start.elapsed().as_secs_f64(),
        args.out.display()
    );
    if args.save_episodes > 0 {
        save_episodes(&args, &lists, &houses, camera, &make)?;
    }
    Ok(())
}

fn save_episodes(
    args: &EvalArgs,
    lists: &EpisodeLists,
    houses: &HouseSet,
    camera: CameraConfig,
    make: &dyn Fn(u64, &ddn_sim_bridge::Episode) -> Box<dyn Agent + Send>,
) -> Result<()> {
    let dir = args.out.join("episodes");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut sim = EmbeddedSim::new(SimConfig {
        camera,
        render: true,
    })?;
    for setting in Setting::ALL {
        for e in lists
            .episodes
            .iter()
            .filter(|e| e.setting == setting)
            .take(args.save_episodes)
        {
            let prepared = houses.get(e.house_seed).context("episode house missing")?;
            let mut agent = make(0, e);
            let r = rollout(&mut sim, &prepared.house, e, &mut agent, 0, true)?;
            let stem = e.id.replace('/', "_");
            let gif = dir.join(format!("{stem}.gif"));
            crate::images::write_gif(&gif, &r.frames)?;
            let map = dir.join(format!("{stem}_map.png"));
            let trail: Vec<[f32; 2]> = r.poses.iter().map(|p| [p.x(), p.z()]).collect();
            let last = r.poses.last().copied().unwrap_or(e.start);
            crate::images::top_down(&map, &prepared.house, &[e.start, last], &trail)?;
            println!("wrote {} and {}", gif.display(), map.display());
        }
    }
    Ok(())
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
    /// Trajectories to collect.
    #[arg(long)]
    episodes: usize,
    /// Houses of the split to draw from.
    #[arg(long, default_value_t = 1000)]
    houses: u64,
    /// Seed of the draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    dataset: DatasetArg,
    /// Output folder: trajectories.jsonl (and frames/ with --frames).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Also save every frame of every trajectory as PNG (large).
    #[arg(long)]
    frames: bool,
    /// Image size of the agent's camera (for target boxes and frames).
    #[arg(long, default_value_t = 300)]
    size: u32,
}

/// One expert trajectory.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Trajectory {
    /// `<split>/<index>`.
    pub id: String,
    /// The house seed.
    pub house_seed: u64,
    /// The demand.
    pub demand: String,
    /// The poses, the start first, one after each action before Done.
    pub poses: Vec<Pose>,
    /// The actions (official indices via `Action::index`), ending with Done.
    pub actions: Vec<Action>,
    /// The object seen at the end.
    pub target: Option<String>,
    /// Its box in the agent's frame at Done.
    pub target_box: Option<ddn_metrics::BBox>,
    /// Planar path length, metres.
    pub path_m: f32,
}

pub fn collect(args: CollectArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let dataset = args.dataset.load()?;
    let split = match args.split {
        CollectSplit::Train => HouseSplit::Train,
        CollectSplit::Val => HouseSplit::Val,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let gcfg = GeneratorConfig::default();
    let seeds: Vec<u64> = (0..args.houses).map(|i| split.seed(i)).collect();
    let pb = bar(seeds.len() as u64, "houses");
    let houses = HouseSet::generate(seeds, &gcfg)?;
    pb.finish_and_clear();
    let t_houses = t0.elapsed().as_secs_f64();
    let camera = CameraConfig::with_size(args.size, args.size);
    let split_name = match args.split {
        CollectSplit::Train => "train",
        CollectSplit::Val => "val",
    };
    let pb = bar(args.episodes as u64, "trajectories");
    let out: Vec<(Option<Trajectory>, SkipCounts)> = (0..args.episodes)
        .into_par_iter()
        .map_init(
            || {
                (
                    Expert::new(ExpertConfig::default()),
                    EmbeddedSim::new(SimConfig {
                        camera,
                        render: false,
                    }),
                )
            },
            |(expert, sim), k| {
                let (Ok(expert), Ok(sim)) = (expert.as_mut(), sim.as_mut()) else {
                    return (None, SkipCounts::default());
                };
                let mut skips = SkipCounts::default();
                for attempt in 0..64u64 {
                    let key = mix(args.seed, &format!("{split_name}/{k}/{attempt}"));
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(key);
                    let house_seed =
                        split.seed(rand::RngExt::random_range(&mut rng, 0..args.houses));
                    let Some(prepared) = houses.get(house_seed) else {
                        continue;
                    };
                    let id = format!("{split_name}/{k:06}");
                    // Seen instructions train the policy (the paper's seen-instruction split).
                    match ddn_sim_bridge::draw_episode(
                        id.clone(),
                        Setting::SeenHouseSeenInstruction,
                        house_seed,
                        prepared,
                        &dataset,
                        expert,
                        &mut rng,
                    ) {
                        Ok(e) => {
                            pb.inc(1);
                            return (trajectory(sim, prepared, e, id).ok(), skips);
                        }
                        Err(s) => skips.add(s),
                    }
                }
                (None, skips)
            },
        )
        .collect();
    pb.finish_and_clear();
    let mut skipped = SkipCounts::default();
    let mut text = String::new();
    let (mut n, mut no_box) = (0usize, 0usize);
    let mut trajectories = Vec::new();
    for (t, s) in out {
        for (k, v) in s.0 {
            *skipped.0.entry(k).or_insert(0) += v;
        }
        if let Some(t) = t {
            no_box += usize::from(t.target_box.is_none());
            text.push_str(&serde_json::to_string(&t)?);
            text.push('\n');
            n += 1;
            trajectories.push(t);
        }
    }
    let path = args.out.join("trajectories.jsonl");
    write_atomic(&path, &text)?;
    if args.frames {
        save_frames(&args, &houses, camera, &trajectories)?;
    }
    let steps: usize = trajectories.iter().map(|t| t.actions.len()).sum();
    println!(
        "{n} {split_name} trajectories ({steps} steps, {:.1} per trajectory; {no_box} without a box at 300 px) in {:.1} s ({t_houses:.1} s for {} houses); skipped draws: {}; wrote {}",
        steps as f64 / n.max(1) as f64,
        t0.elapsed().as_secs_f64(),
        args.houses,
        skipped.total(),
        path.display()
    );
    for (k, v) in &skipped.0 {
        println!("  skipped ({k}): {v}");
    }
    Ok(())
}

/// Replays an episode's expert actions to record poses and the target box in the agent's
/// camera at Done.
fn trajectory(
    sim: &mut EmbeddedSim,
    prepared: &ddn_sim_bridge::PreparedHouse,
    e: ddn_sim_bridge::Episode,
    id: String,
) -> Result<Trajectory> {
    sim.reset_prepared(prepared, e.start, ddn_sim_bridge::MAX_STEPS)?;
    let mut poses = vec![e.start];
    for a in &e.expert_actions[..e.expert_actions.len().saturating_sub(1)] {
        poses.push(sim.step(*a)?.observation.pose);
    }
    let targets: Vec<usize> = ddn_sim_bridge::targets_of(&prepared.house, &e.satisfying_types);
    let views = sim.object_views()?;
    let best = views
        .iter()
        .filter(|v| targets.contains(&v.object) && v.in_success_range())
        .max_by_key(|v| (v.pixels, std::cmp::Reverse(v.object)));
    Ok(Trajectory {
        id,
        house_seed: e.house_seed,
        demand: e.demand,
        poses,
        actions: e.expert_actions,
        target: best.map(|v| v.object_id.clone()),
        target_box: best.and_then(|v| v.bbox),
        path_m: e.shortest_path_m,
    })
}

fn save_frames(
    args: &CollectArgs,
    houses: &HouseSet,
    camera: CameraConfig,
    ts: &[Trajectory],
) -> Result<()> {
    let pb = bar(ts.len() as u64, "frames");
    ts.par_iter().try_for_each_init(
        || {
            EmbeddedSim::new(SimConfig {
                camera,
                render: true,
            })
        },
        |sim, t| -> Result<()> {
            let sim = sim.as_mut().map_err(|e| anyhow::anyhow!("{e}"))?;
            let prepared = houses.get(t.house_seed).context("house missing")?;
            let dir = args.out.join("frames").join(t.id.replace('/', "_"));
            std::fs::create_dir_all(&dir)?;
            sim.reset_prepared(prepared, t.poses[0], ddn_sim_bridge::MAX_STEPS)?;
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
                let f = sim.render_now()?.clone();
                crate::images::write_rgb(&dir.join(format!("{k:03}.png")), &f)?;
            }
            pb.inc(1);
            Ok(())
        },
    )?;
    pb.finish_and_clear();
    Ok(())
}
