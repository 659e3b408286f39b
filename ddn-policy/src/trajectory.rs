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
}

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
        actions: e.expert_actions,
        target: best.map(|v| v.object_id.clone()),
        target_box: best.and_then(|v| v.bbox),
        path_m: e.shortest_path_m,
    })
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
