//! Expert trajectories for imitation learning: the [`Trajectory`] type, its JSON-lines file
//! (`trajectories.jsonl`), and [`collect_trajectories`], which draws episodes in a house split
//! and replays the A* expert in them.

use std::path::Path;

use ddn_dataset::Dataset;
use ddn_dataset::hash::keyed_seed;
use ddn_metrics::{BBox, Setting};
use ddn_sim_bridge::{
    Action, CameraConfig, Episode, EpisodeStart, Expert, ExpertConfig, HouseRef, HouseSplit,
    MAX_STEPS, Pose, SimConfig, Simulator, SkipCounts, targets_of,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::episodes::{HousePool, HouseSet, draw_retrying};
use crate::error::{PolicyError, Result};
use crate::shard::Shard;

/// The file a collection writes.
pub const TRAJECTORIES_FILE: &str = "trajectories.jsonl";

/// One expert trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// `<split>/<index>`.
    pub id: String,
    /// The house.
    pub house: HouseRef,
    /// The demand.
    pub demand: String,
    /// The poses, the start first, one after each action before Done.
    pub poses: Vec<Pose>,
    /// The actions (official indices via `Action::index`), ending with Done.
    pub actions: Vec<Action>,
    /// The object seen at the end.
    pub target: Option<String>,
    /// Its box in the agent's frame at Done.
    pub target_box: Option<BBox>,
    /// Planar path length, metres.
    pub path_m: f32,
    /// The expert's action at each pose, where the actions taken are not all the expert's
    /// (a collection with expert noise, [`CollectConfig::noise`]): what to imitate there.
    /// None where the actions taken are the expert's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<Action>>,
}

impl Trajectory {
    /// The action to imitate at each pose: the expert's.
    pub fn labels(&self) -> &[Action] {
        self.labels.as_deref().unwrap_or(&self.actions)
    }
}

/// What to collect.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollectConfig {
    /// The house split (training or validation houses).
    pub split: HouseSplit,
    /// Trajectories to collect.
    pub episodes: usize,
    /// Houses of the split to draw from (its first seeds).
    pub houses: u64,
    /// Seed of the draw.
    pub seed: u64,
    /// The agent's camera (for the target box at Done).
    pub camera: CameraConfig,
    /// Expert noise (DART, Laskey et al. 2017), a probability in [0, 0.5]: at each step
    /// before Done the action taken is, with this probability, one of the five moves drawn
    /// uniformly instead of the expert's; the label stays the expert's action
    /// ([`Trajectory::labels`]) and the expert plans again from wherever the noise led. 0
    /// (the default, and absent from configurations without it): the expert's own path.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub noise: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

/// Steps of a noisy rollout after which no more noise is injected, so that the expert can
/// finish within the step limit.
const NOISE_STEPS: usize = MAX_STEPS as usize / 2;

/// The actions expert noise draws from: every action but Done.
const NOISE_ACTIONS: [Action; 5] = [
    Action::MoveAhead,
    Action::RotateLeft,
    Action::RotateRight,
    Action::LookUp,
    Action::LookDown,
];

/// The short name of a house split in trajectory ids (`train/000012`).
pub fn split_name(split: HouseSplit) -> &'static str {
    match split {
        HouseSplit::Train => "train",
        HouseSplit::Val => "val",
        HouseSplit::Test => "test",
    }
}

/// Trajectories and the draws skipped collecting them.
#[derive(Clone, Debug, Default)]
pub struct Collected {
    /// The trajectories, in index order.
    pub trajectories: Vec<Trajectory>,
    /// Skipped draws, by reason.
    pub skipped: SkipCounts,
}

/// Collects `cfg.episodes` expert trajectories in `houses` (which must hold the first
/// `cfg.houses` seeds of `cfg.split`), in parallel and deterministically: trajectory `k`
/// draws from its own seeded streams. Seen instructions train the policy (the paper's
/// seen-instruction split). `progress` is called once per trajectory.
pub fn collect_trajectories(
    dataset: &Dataset,
    cfg: &CollectConfig,
    houses: &HouseSet,
    progress: &(dyn Fn() + Sync),
) -> Result<Collected> {
    collect_shard(dataset, cfg, houses, Shard::WHOLE, progress)
}

/// [`collect_trajectories`] for the indices `k` of `shard` only: each trajectory is drawn
/// from its own keyed stream, so the shards' trajectories, merged in index order, are those
/// of the unsharded collection.
pub fn collect_shard(
    dataset: &Dataset,
    cfg: &CollectConfig,
    houses: &HouseSet,
    shard: Shard,
    progress: &(dyn Fn() + Sync),
) -> Result<Collected> {
    let name = split_name(cfg.split);
    let sim_cfg = SimConfig {
        camera: cfg.camera,
        render: false,
    };
    let indices: Vec<usize> = (0..cfg.episodes).filter(|&k| shard.contains(k)).collect();
    let out: Vec<Result<(Option<Trajectory>, Vec<ddn_sim_bridge::Skip>)>> = indices
        .into_par_iter()
        .map_init(
            || Expert::new(ExpertConfig::default()),
            |expert, k| {
                let expert = expert
                    .as_mut()
                    .map_err(|e| PolicyError::Episodes(e.to_string()))?;
                let id = format!("{name}/{k:06}");
                let (episode, skips) = draw_retrying(
                    &id,
                    Setting::SeenHouseSeenInstruction,
                    HousePool {
                        split: cfg.split,
                        count: cfg.houses,
                        houses,
                        listed: None,
                    },
                    dataset,
                    expert,
                    |attempt| keyed_seed(cfg.seed, &format!("{name}/{k}/{attempt}")),
                );
                let t = match episode {
                    Some(e) if cfg.noise > 0.0 => {
                        progress();
                        let mut rng = ChaCha8Rng::seed_from_u64(keyed_seed(
                            cfg.seed,
                            &format!("{name}/{k}/noise"),
                        ));
                        Some(noisy(houses, sim_cfg, e, cfg.noise, expert, &mut rng)?)
                    }
                    Some(e) => {
                        progress();
                        Some(replay(houses, sim_cfg, e)?)
                    }
                    None => None,
                };
                Ok((t, skips))
            },
        )
        .collect();
    let mut collected = Collected::default();
    for r in out {
        let (t, skips) = r?;
        for s in skips {
            collected.skipped.add(s);
        }
        collected.trajectories.extend(t);
    }
    Ok(collected)
}

/// Replays an episode's expert actions to record poses and the target box in the agent's
/// camera at Done.
fn replay(houses: &HouseSet, cfg: SimConfig, e: Episode) -> Result<Trajectory> {
    let mut sim = houses.simulator(&e.house, cfg)?;
    sim.reset(&EpisodeStart {
        pose: e.start,
        max_steps: MAX_STEPS,
    })?;
    let mut poses = vec![e.start];
    for a in &e.expert_actions[..e.expert_actions.len().saturating_sub(1)] {
        poses.push(sim.step(*a)?.observation.pose);
    }
    let actions = e.expert_actions.clone();
    finish(&mut sim, e, poses, actions, None)
}

/// The trajectory that ends where `sim` stands, with the satisfying object it sees best
/// there (the largest within the success range) as its target.
fn finish(
    sim: &mut ddn_sim_bridge::EmbeddedSim,
    e: Episode,
    poses: Vec<Pose>,
    actions: Vec<Action>,
    labels: Option<Vec<Action>>,
) -> Result<Trajectory> {
    let targets = targets_of(sim.house(), &e.satisfying_types);
    let views = sim.object_views()?;
    let best = views
        .iter()
        .filter(|v| targets.contains(&v.object) && v.in_success_range())
        .max_by_key(|v| (v.pixels, std::cmp::Reverse(v.object)));
    Ok(Trajectory {
        id: e.id,
        house: e.house,
        demand: e.demand,
        poses,
        actions,
        target: best.map(|v| v.object_id.clone()),
        target_box: best.and_then(|v| v.bbox),
        path_m: e.shortest_path_m,
        labels,
    })
}

/// The expert's next action wherever an agent stands that the expert does not drive (a
/// policy in DAgger, noise in a collection): it keeps its plan while the agent follows
/// it and plans again only where the pose left the plan.
#[derive(Debug, Default)]
pub(crate) struct ExpertGuide {
    /// The rest of the plan: its actions and the pose before each.
    plan: Option<(Vec<Action>, Vec<Pose>)>,
}

impl ExpertGuide {
    /// The expert's action at `pose`; None where no plan reaches a target from there.
    pub(crate) fn label(
        &mut self,
        expert: &mut Expert,
        prepared: &ddn_sim_bridge::PreparedHouse,
        pose: Pose,
        targets: &[usize],
    ) -> Option<Action> {
        let follows = self
            .plan
            .as_ref()
            .is_some_and(|(a, p)| !a.is_empty() && p.first() == Some(&pose));
        if !follows {
            self.plan = expert
                .plan(prepared, pose, targets)
                .ok()
                .map(|p| (p.actions, p.poses));
        }
        self.plan.as_ref().map(|(a, _)| a[0])
    }

    /// After `action` was taken where the expert's was `label`: the plan moves on when
    /// they agree. When they do not, it still holds if the pose did not change (a blocked
    /// move, a look past the limit): the next [`label`](Self::label) replans only where
    /// the pose left the plan.
    pub(crate) fn taken(&mut self, action: Action, label: Action) {
        if let Some((actions, poses)) = self.plan.as_mut().filter(|_| action == label) {
            actions.remove(0);
            poses.remove(0);
        }
    }
}

/// An episode rolled out by the expert with noise in its hands ([`CollectConfig::noise`]):
/// the states beside the expert's path (a wall ahead, a blocked move, a view turned away)
/// with the expert's action there, which its own path never shows. The expert keeps its
/// plan while its action is taken and plans again where the noise moved the agent. A
/// rollout the expert cannot finish from where the noise left it (no plan, or the step
/// limit) is replaced by the expert's own path.
fn noisy(
    houses: &HouseSet,
    cfg: SimConfig,
    e: Episode,
    noise: f32,
    expert: &mut Expert,
    rng: &mut ChaCha8Rng,
) -> Result<Trajectory> {
    let prepared = houses.require(&e.house)?;
    let (mut sim, mut pose) = houses.simulator_at_start(&e, cfg)?;
    let targets = targets_of(sim.house(), &e.satisfying_types);
    let (mut poses, mut actions, mut labels) = (Vec::new(), Vec::new(), Vec::new());
    let mut guide = ExpertGuide::default();
    loop {
        if actions.len() >= MAX_STEPS as usize {
            return replay(houses, cfg, e);
        }
        let Some(label) = guide.label(expert, prepared, pose, &targets) else {
            return replay(houses, cfg, e);
        };
        let action = if label != Action::Done
            && actions.len() < NOISE_STEPS
            && rng.random::<f32>() < noise
        {
            NOISE_ACTIONS[rng.random_range(0..NOISE_ACTIONS.len())]
        } else {
            label
        };
        poses.push(pose);
        actions.push(action);
        labels.push(label);
        if action == Action::Done {
            break;
        }
        guide.taken(action, label);
        pose = sim.step(action)?.observation.pose;
    }
    let labels = (labels != actions).then_some(labels);
    finish(&mut sim, e, poses, actions, labels)
}

/// Writes trajectories as JSON lines, atomically.
pub fn write_trajectories(path: &Path, trajectories: &[Trajectory]) -> Result<()> {
    let mut text = String::new();
    for t in trajectories {
        text.push_str(&serde_json::to_string(t).map_err(|e| PolicyError::Json {
            path: path.to_owned(),
            line: 0,
            message: e.to_string(),
        })?);
        text.push('\n');
    }
    Ok(ddn_dataset::io::write_atomic(path, text.as_bytes())?)
}

/// Reads a trajectories file. A line that is not a trajectory is an error naming it, and so
/// is a file with none.
pub fn read_trajectories(path: &Path) -> Result<Vec<Trajectory>> {
    let text = std::fs::read_to_string(path).map_err(|source| PolicyError::Io {
        path: path.to_owned(),
        source,
    })?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(line).map_err(|e| PolicyError::Json {
            path: path.to_owned(),
            line: i + 1,
            message: format!("not a trajectory: {e}"),
        })?);
    }
    if out.is_empty() {
        return Err(PolicyError::Episodes(format!(
            "{}: holds no trajectory; collect some with `ddn collect`",
            path.display()
        )));
    }
    Ok(out)
}
