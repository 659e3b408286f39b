//! The learned agent's data: stored trajectories from expert ones (frames re-rendered from
//! the stored poses, then through the [`StepEncoder`]), fixed validation episodes, and the
//! closed-loop NSR of an agent on them.

use std::sync::Arc;

use ddn_dataset::Dataset;
use ddn_dataset::hash::keyed_seed;
use ddn_metrics::{EpisodeRecord, Judge, Setting};
use ddn_sim_bridge::{
    CameraConfig, EmbeddedSim, Episode, EpisodeStart, Expert, ExpertConfig, Frame, HouseSplit,
    MAX_STEPS, Pose, SimConfig, Simulator, targets_of,
};
use rayon::prelude::*;
use serde::Serialize;

use crate::agent::Agent;
use crate::episodes::{HousePool, HouseSet, draw_retrying};
use crate::error::{PolicyError, Result};
use crate::frames::rgb_image;
use crate::learned::agent::DemandFeatures;
use crate::learned::features::{StepEncoder, StepFeatures};
use crate::learned::grounding::{Proposals, segmentation_boxes};
use crate::learned::model::{ACTIONS, BLOCKED_MOVE, START_ACTION};
use crate::learned::store::{StoredTrajectory, to_f16_bits};
use crate::rollout::rollout;
use crate::trajectory::Trajectory;

/// A simulator of `camera` that renders only when asked (frames at stored poses).
fn still(camera: CameraConfig) -> SimConfig {
    SimConfig {
        camera,
        render: false,
    }
}

/// The frame at `pose`.
fn frame_at(sim: &mut EmbeddedSim, pose: &Pose) -> Result<Arc<Frame>> {
    sim.reset(&EpisodeStart {
        pose: *pose,
        max_steps: MAX_STEPS,
    })?;
    Ok(sim.current_frame()?)
}

/// The fewest pixels an object shows for [`in_view_labels`] to count it in view: the
/// perception labels' threshold ([`FrameConfig::new`](crate::frames::FrameConfig::new)),
/// below which the front end is not taught to box an object.
pub const IN_VIEW_PIXELS: u32 = 50;

/// Whether one of the object instances `targets` shows at least `min_pixels` pixels in
/// `frame` (1) or not (0): the in-view target of a step.
fn in_view(frame: &Frame, targets: &[usize], min_pixels: u32) -> u8 {
    u8::from(
        frame
            .detections()
            .iter()
            .any(|d| d.pixels >= min_pixels && targets.contains(&d.object)),
    )
}

/// The targets of [`PolicyConfig::aux_in_view`](super::PolicyConfig::aux_in_view), one
/// per step of each trajectory: 1 where an object of a type that satisfies the trajectory's
/// demand in `dataset` shows at least `min_pixels` pixels in the frame at the step's pose
/// in `houses`, at any distance, else 0. Training data only (the simulator's instance ids
/// are privileged); the acting agent never sees them. In parallel, in order; a demand
/// the dataset does not hold is an error naming the trajectory.
pub fn in_view_labels(
    trajectories: &[Trajectory],
    houses: &HouseSet,
    dataset: &Dataset,
    camera: CameraConfig,
    min_pixels: u32,
) -> Result<Vec<Vec<u8>>> {
    trajectories
        .par_iter()
        .map(|t| {
            let id = dataset.find(&t.demand).ok_or_else(|| {
                PolicyError::Episodes(format!(
                    "trajectory {}: its demand {:?} is not in the dataset",
                    t.id, t.demand
                ))
            })?;
            let mut sim = houses.simulator(&t.house, still(camera))?;
            let targets = targets_of(sim.house(), &dataset.demand(id).objects);
            t.poses
                .iter()
                .map(|pose| Ok(in_view(&*frame_at(&mut sim, pose)?, &targets, min_pixels)))
                .collect()
        })
        .collect()
}

/// Each trajectory's steps through `encoder`: its frames re-rendered at its poses in
/// `houses`, its demand's feature from `demands`, the expert's actions as labels and the
/// previous expert action as the policy's previous action (teacher forcing). The proposals
/// are the front end's, or with [`Proposals::Segmentation`] the true boxes of each frame's
/// instance ids (privileged). In parallel, in order.
pub fn featurize(
    trajectories: &[Trajectory],
    houses: &HouseSet,
    camera: CameraConfig,
    encoder: &StepEncoder,
    proposals: Proposals,
    demands: &dyn DemandFeatures,
) -> Result<Vec<StoredTrajectory>> {
    trajectories
        .par_iter()
        .map(|t| {
            if t.poses.len() != t.actions.len() || t.actions.is_empty() {
                return Err(PolicyError::Episodes(format!(
                    "trajectory {}: {} poses for {} actions (one pose before each action expected)",
                    t.id,
                    t.poses.len(),
                    t.actions.len()
                )));
            }
            let mut sim = houses.simulator(&t.house, still(camera))?;
            let mut images = Vec::with_capacity(t.poses.len());
            let mut true_boxes = Vec::new();
            for pose in &t.poses {
                let frame = frame_at(&mut sim, pose)?;
                images.push(rgb_image(&frame)?);
                if proposals == Proposals::Segmentation {
                    true_boxes.push(segmentation_boxes(&frame));
                }
            }
            let demand = demands.feature(&t.demand)?;
            let feats = match proposals {
                Proposals::Learned => encoder.encode(&images, &demand)?,
                Proposals::Segmentation => encoder.encode_boxes(&images, &true_boxes, &demand)?,
            };
            let labels: Vec<u8> = t.labels().iter().map(|a| a.index() as u8).collect();
            if labels.len() != t.actions.len() {
                return Err(PolicyError::Episodes(format!(
                    "trajectory {}: {} labels for {} actions (one expert action a step expected)",
                    t.id,
                    labels.len(),
                    t.actions.len()
                )));
            }
            let prev = previous_actions(t);
            // Sized exactly: a store that holds its slots (`SlotStorage::Memory`) keeps these
            // for the whole run, and grown by doubling they held up to twice their length.
            // Computing the 8,000-trajectory store and training on it with the slots held
            // peaked at 4.12 GB with the slack and at 3.17 GB without it (the same logs and
            // weights); with the slots on disk, the default, they are written and let go.
            let size = |v: fn(&StepFeatures) -> usize| feats.iter().map(v).sum::<usize>();
            let mut slots = Vec::with_capacity(size(|f| f.slots.len()));
            let mut boxes = Vec::with_capacity(size(|f| f.boxes.len()));
            let mut global = Vec::with_capacity(size(|f| f.global.len()));
            for f in &feats {
                slots.extend(to_f16_bits(&f.slots));
                boxes.extend_from_slice(&f.boxes);
                global.extend_from_slice(&f.global);
            }
            Ok(StoredTrajectory {
                id: t.id.clone(),
                demand,
                labels,
                prev,
                slots: slots.into(),
                boxes,
                global,
                in_view: None,
            })
        })
        .collect()
}

/// The previous-action input at each step of `t`: [`START_ACTION`] first, then the action
/// taken before (teacher forcing). Where a noisy collection's MoveAhead left the pose as it
/// was, [`BLOCKED_MOVE`], as the agent reads it; the expert's own path has no blocked move,
/// and its inputs are the previous labels, as before noise existed.
pub fn previous_actions(t: &Trajectory) -> Vec<u8> {
    let n = t.actions.len();
    let taken = t.actions.iter().enumerate().take(n.saturating_sub(1));
    std::iter::once(START_ACTION as u8)
        .chain(taken.map(|(i, &a)| {
            let blocked = t.labels.is_some()
                && a == ddn_sim_bridge::Action::MoveAhead
                && t.poses.get(i + 1) == t.poses.get(i);
            if blocked {
                BLOCKED_MOVE as u8
            } else {
                a.index() as u8
            }
        }))
        .collect()
}

/// `n` fixed episodes with seen instructions in the first `count` houses of `split`
/// (validation houses for choosing checkpoints), drawn as `ddn collect` draws them.
pub fn validation_episodes(
    dataset: &Dataset,
    houses: &HouseSet,
    split: HouseSplit,
    count: u64,
    n: usize,
    seed: u64,
) -> Result<Vec<Episode>> {
    draw_episodes(dataset, houses, split, count, n, seed, "val", "policy-val")
}

/// `n` episodes with seen instructions in the first `count` houses of `split`, with ids
/// `<prefix>/<k>`; episode `k`'s attempt `a` draws from `keyed_seed(seed, "<key>/<k>/<a>")`.
#[allow(clippy::too_many_arguments)]
pub fn draw_episodes(
    dataset: &Dataset,
    houses: &HouseSet,
    split: HouseSplit,
    count: u64,
    n: usize,
    seed: u64,
    prefix: &str,
    key: &str,
) -> Result<Vec<Episode>> {
    let mut expert = Expert::new(ExpertConfig::default())?;
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let id = format!("{prefix}/{k:04}");
        let (e, _) = draw_retrying(
            &id,
            Setting::SeenHouseSeenInstruction,
            HousePool {
                split,
                count,
                houses,
                listed: None,
            },
            dataset,
            &mut expert,
            |attempt| keyed_seed(seed, &format!("{key}/{k}/{attempt}")),
        );
        out.extend(e);
    }
    if out.is_empty() {
        return Err(PolicyError::Episodes(format!(
            "no {prefix} episode could be drawn"
        )));
    }
    Ok(out)
}

/// One episode of `agent` (evaluation seed 0, no frames kept), its failure as a
/// [`PolicyError::Episode`] naming the episode.
pub fn run_episode<S, A>(sim: &mut S, e: &Episode, agent: &mut A) -> Result<crate::Rollout>
where
    S: Simulator,
    S::Error: std::error::Error + Send + Sync + 'static,
    A: Agent<Error = PolicyError>,
{
    rollout(sim, e, agent, 0, false).map_err(|err| PolicyError::Episode {
        episode: e.id.clone(),
        seed: 0,
        source: Box::new(err),
    })
}

/// Runs a fresh agent from `make_agent` on each episode (in parallel) and returns the
/// navigation success rate and the records.
pub fn closed_loop<A, M>(
    episodes: &[Episode],
    houses: &HouseSet,
    camera: CameraConfig,
    make_agent: M,
) -> Result<(f32, Vec<EpisodeRecord>)>
where
    A: Agent<Error = PolicyError>,
    M: Fn(&Episode) -> A + Sync,
{
    let (nsr, rollouts) = closed_loop_rollouts(episodes, houses, camera, make_agent)?;
    Ok((nsr, rollouts.into_iter().map(|r| r.record).collect()))
}

/// [`closed_loop`], keeping each episode's whole rollout (poses and actions) instead of its
/// record alone.
pub fn closed_loop_rollouts<A, M>(
    episodes: &[Episode],
    houses: &HouseSet,
    camera: CameraConfig,
    make_agent: M,
) -> Result<(f32, Vec<crate::Rollout>)>
where
    A: Agent<Error = PolicyError>,
    M: Fn(&Episode) -> A + Sync,
{
    let rollouts = episodes
        .par_iter()
        .map(|e| {
            let mut sim = houses.simulator(
                &e.house,
                SimConfig {
                    camera,
                    render: false,
                },
            )?;
            let mut agent = make_agent(e);
            run_episode(&mut sim, e, &mut agent)
        })
        .collect::<Result<Vec<_>>>()?;
    let ok = navigation_successes(&rollouts);
    Ok((ok as f32 / rollouts.len().max(1) as f32, rollouts))
}

/// How many of `rollouts` succeed by the DDN navigation rule (what [`closed_loop`]'s NSR
/// counts).
pub fn navigation_successes(rollouts: &[crate::Rollout]) -> usize {
    rollouts
        .iter()
        .filter(|r| Judge::DDN.score(&r.record).navigation)
        .count()
}

/// How an agent behaved over some rollouts: what it did, not whether it succeeded. For
/// telling the ways a closed-loop policy fails apart (stopping too early, walking into
/// walls, turning in place).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Behaviour {
    /// Episodes summarised.
    pub episodes: usize,
    /// Share of all actions that were each action, in `Action::index` order.
    pub action_share: [f64; ACTIONS],
    /// Share of MoveAhead actions that left the agent where it was (blocked).
    pub blocked_moves: f64,
    /// Episodes in which the agent repeated a blocked MoveAhead right after a blocked one.
    pub repeated_blocked: usize,
    /// Mean number of distinct positions visited an episode (the start included).
    pub distinct_positions: f64,
    /// Mean over episodes of the longest run of consecutive steps at one position.
    pub longest_stay: f64,
}

impl Behaviour {
    /// The summary of `rollouts`.
    pub fn of(rollouts: &[crate::Rollout]) -> Behaviour {
        use ddn_sim_bridge::Action;
        let mut counts = [0usize; ACTIONS];
        let (mut moves, mut blocked) = (0usize, 0usize);
        let mut b = Behaviour {
            episodes: rollouts.len(),
            ..Behaviour::default()
        };
        let (mut positions, mut stays) = (0usize, 0usize);
        for r in rollouts {
            let mut last_blocked = false;
            let mut repeated = false;
            for (i, a) in r.actions.iter().enumerate() {
                counts[a.index()] += 1;
                if *a == Action::MoveAhead {
                    moves += 1;
                    let stuck = match (r.poses.get(i), r.poses.get(i + 1)) {
                        (Some(p), Some(q)) => p.ix == q.ix && p.iz == q.iz,
                        _ => false,
                    };
                    if stuck {
                        blocked += 1;
                        repeated |= last_blocked;
                    }
                    last_blocked = stuck;
                } else {
                    last_blocked = false;
                }
            }
            b.repeated_blocked += usize::from(repeated);
            let mut seen: Vec<(i32, i32)> = r.poses.iter().map(|p| (p.ix, p.iz)).collect();
            seen.sort_unstable();
            seen.dedup();
            positions += seen.len();
            let (mut best, mut run) = (1usize, 1usize);
            for w in r.poses.windows(2) {
                run = if (w[0].ix, w[0].iz) == (w[1].ix, w[1].iz) {
                    run + 1
                } else {
                    1
                };
                best = best.max(run);
            }
            stays += best;
        }
        let total: usize = counts.iter().sum();
        for (s, c) in b.action_share.iter_mut().zip(counts) {
            *s = c as f64 / total.max(1) as f64;
        }
        b.blocked_moves = blocked as f64 / moves.max(1) as f64;
        let n = rollouts.len().max(1) as f64;
        b.distinct_positions = positions as f64 / n;
        b.longest_stay = stays as f64 / n;
        b
    }
}

/// DAgger's data (Ross et al. 2011): the current policy, as a [`DdnAgent`](crate::learned::DdnAgent) on `models`,
/// drives each episode; at every pose it visits the A* expert is asked for its next action,
/// which becomes that step's label, while the policy's own action is executed (and is the
/// next step's previous action). An episode ends at the policy's Done, at the step limit,
/// or where the expert has no plan. Each step also records its in-view target (whether an
/// object satisfying the demand shows [`IN_VIEW_PIXELS`]+ pixels in the frame, as
/// [`in_view_labels`] gives it), so a policy with the in-view head trains on DAgger's data
/// too. Returns the labelled trajectories and the share of episodes the policy completed
/// (NSR). In parallel, in order.
///
/// The embedded simulator can afford this because the expert plans from any pose in
/// milliseconds; while the policy follows the expert's plan the rest of that plan is reused
/// (the tail of a shortest path is a shortest path), and a step that leaves the pose where
/// it was (a blocked move) keeps it too, so the expert replans only where the policy moves
/// off it.
pub fn dagger_trajectories(
    episodes: &[Episode],
    houses: &HouseSet,
    camera: CameraConfig,
    models: &std::sync::Arc<crate::learned::DdnModels>,
) -> Result<(Vec<StoredTrajectory>, f32)> {
    use crate::learned::DdnAgent;
    use ddn_sim_bridge::Action;
    let out = episodes
        .par_iter()
        .map(|e| -> Result<(StoredTrajectory, bool)> {
            let prepared = houses.require(&e.house)?;
            let mut sim = houses.simulator(&e.house, still(camera))?;
            let mut expert = Expert::new(ExpertConfig::default())?;
            let targets = targets_of(sim.house(), &e.satisfying_types);
            let mut agent = DdnAgent::new("dagger", models.clone());
            agent.reset(&crate::agent::Task {
                demand: &e.demand,
                oracle: None,
            })?;
            let mut obs = sim.reset(&EpisodeStart {
                pose: e.start,
                max_steps: MAX_STEPS,
            })?;
            let (mut labels, mut prev) = (Vec::new(), Vec::new());
            let (mut slots, mut boxes, mut global) = (Vec::new(), Vec::new(), Vec::new());
            let mut in_views = Vec::new();
            let mut guide = crate::trajectory::ExpertGuide::default();
            let mut success = false;
            while labels.len() < MAX_STEPS as usize {
                let Some(label) = guide.label(&mut expert, prepared, obs.pose, &targets) else {
                    break;
                };
                let frame = match &obs.frame {
                    Some(f) => f,
                    None => obs.frame.insert(sim.current_frame()?),
                };
                // The in-view target, as `in_view_labels` gives it at this pose.
                in_views.push(in_view(frame, &targets, IN_VIEW_PIXELS));
                let action = agent.act(&obs)?;
                let f = agent
                    .last_features()
                    .ok_or_else(|| PolicyError::Model("the agent kept no features".into()))?;
                slots.extend(to_f16_bits(&f.slots));
                boxes.extend_from_slice(&f.boxes);
                global.extend_from_slice(&f.global);
                labels.push(label.index() as u8);
                // What the policy read (a blocked move is its own value).
                prev.push(agent.last_previous_action() as u8);
                if action == Action::Done {
                    success = label == Action::Done;
                    break;
                }
                guide.taken(action, label);
                obs = sim.step(action)?.observation;
            }
            // What the policy read: the text feature, or the bag of the words.
            let demand = models.instruction(&e.demand, &models.demand_feature(&e.demand)?);
            // An aggregate that holds its slots (`SlotStorage::Memory`) keeps these for the
            // rest of the run: no doubling slack. With the slots on disk they are written,
            // let go and read back exactly sized.
            for v in [&mut labels, &mut prev, &mut in_views] {
                v.shrink_to_fit();
            }
            slots.shrink_to_fit();
            boxes.shrink_to_fit();
            global.shrink_to_fit();
            Ok((
                StoredTrajectory {
                    id: format!("dagger/{}", e.id),
                    demand,
                    labels,
                    prev,
                    slots: slots.into(),
                    boxes,
                    global,
                    in_view: Some(in_views),
                },
                success,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let n = out.len().max(1) as f32;
    let ok = out.iter().filter(|(_, s)| *s).count() as f32;
    Ok((
        out.into_iter()
            .map(|(t, _)| t)
            .filter(|t| !t.is_empty())
            .collect(),
        ok / n,
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use ddn_sim_bridge::{Action, Pose};

    fn rollout(poses: &[(i32, i32, u8)], actions: &[Action]) -> crate::Rollout {
        crate::Rollout {
            record: EpisodeRecord {
                episode_id: "e".into(),
                setting: Setting::SeenHouseSeenInstruction,
                seed: 0,
                demand: "d".into(),
                satisfying_types: Vec::new(),
                called_done: actions.last() == Some(&Action::Done),
                steps: actions.len() as u32,
                objects: Vec::new(),
                predicted_box: None,
                path: Vec::new(),
                shortest_path_m: 1.0,
                failure: None,
            },
            poses: poses
                .iter()
                .map(|&(ix, iz, yaw)| Pose {
                    ix,
                    iz,
                    yaw,
                    horizon: 0,
                })
                .collect(),
            actions: actions.to_vec(),
            frames: Vec::new(),
        }
    }

    #[test]
    fn behaviour_counts_blocked_moves_positions_and_stays() {
        use Action::*;
        // Moves, is blocked twice in a row, turns, moves, stops.
        let a = rollout(
            &[
                (0, 0, 0),
                (0, 1, 0),
                (0, 1, 0),
                (0, 1, 0),
                (0, 1, 3),
                (1, 1, 3),
            ],
            &[
                MoveAhead,
                MoveAhead,
                MoveAhead,
                RotateRight,
                MoveAhead,
                Done,
            ],
        );
        // Turns in place and stops.
        let b = rollout(&[(5, 5, 0), (5, 5, 1)], &[RotateRight, Done]);
        let s = Behaviour::of(&[a, b]);
        assert_eq!(s.episodes, 2);
        assert!((s.action_share[0] - 4.0 / 8.0).abs() < 1e-12);
        assert!((s.action_share[2] - 2.0 / 8.0).abs() < 1e-12);
        assert!((s.blocked_moves - 2.0 / 4.0).abs() < 1e-12);
        assert_eq!(s.repeated_blocked, 1);
        assert!((s.distinct_positions - (3.0 + 1.0) / 2.0).abs() < 1e-12);
        // Four steps at (0, 1) in a; two at (5, 5) in b.
        assert!((s.longest_stay - (4.0 + 2.0) / 2.0).abs() < 1e-12);
        assert_eq!(Behaviour::of(&[]), Behaviour::default());
    }
}
