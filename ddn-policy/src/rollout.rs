//! The episode loop: an agent in a simulator, from reset to Done or the step limit, and the
//! ddn-metrics record the judge reads.

use std::sync::Arc;

use ddn_metrics::{EpisodeRecord, TypeMatch};
use ddn_sim_bridge::{
    Action, Episode, EpisodeStart, Frame, MAX_STEPS, Observation, Pose, Simulator,
};

use crate::agent::{Agent, Oracle, Task};

/// What one episode left behind.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// The judge's record.
    pub record: EpisodeRecord,
    /// The agent's poses, the start first.
    pub poses: Vec<Pose>,
    /// The actions taken.
    pub actions: Vec<Action>,
    /// The frames seen, when asked for (the start first); shared, not copied.
    pub frames: Vec<Arc<Frame>>,
}

/// Why a rollout stopped early: the simulator or the agent failed.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError<S, A> {
    /// The simulator failed.
    #[error("simulator: {0}")]
    Sim(#[source] S),
    /// The agent failed.
    #[error("agent: {0}")]
    Agent(#[source] A),
    /// The simulator's house is not the episode's (a target id is missing from it).
    #[error(
        "the simulator's house {house} has no object {target}, a target of episode {episode}: the simulator was made for another house"
    )]
    WrongHouse {
        /// The episode.
        episode: String,
        /// The missing target id.
        target: String,
        /// The simulator's house.
        house: String,
    },
}

/// Runs `agent` on `episode` in `sim`, which must be a simulator of the episode's house;
/// `seed` is the evaluation seed written into the record. With `keep_frames`, every frame is
/// rendered and kept (for pictures). The agent is given the oracle facts only if it is
/// [`Agent::privileged`].
pub fn rollout<S, A>(
    sim: &mut S,
    episode: &Episode,
    agent: &mut A,
    seed: u64,
    keep_frames: bool,
) -> Result<Rollout, RolloutError<S::Error, A::Error>>
where
    S: Simulator + ?Sized,
    A: Agent + ?Sized,
{
    let house = sim.house().clone();
    let mut targets = Vec::with_capacity(episode.targets.len());
    for t in &episode.targets {
        let i = house
            .objects
            .iter()
            .position(|o| &o.id == t)
            .ok_or_else(|| RolloutError::WrongHouse {
                episode: episode.id.clone(),
                target: t.clone(),
                house: house.name.clone(),
            })?;
        targets.push(i);
    }
    targets.sort_unstable();
    let task = Task {
        demand: &episode.demand,
        oracle: agent.privileged().then_some(Oracle {
            house: &house,
            targets: &targets,
            expert_actions: &episode.expert_actions,
        }),
    };
    agent.reset(&task).map_err(RolloutError::Agent)?;
    let wants_frames = agent.uses_frames() || keep_frames;
    let mut poses = vec![episode.start];
    let mut actions = Vec::new();
    let mut frames = Vec::new();
    // The observation the agent acts on; its frame filled in when the agent or the caller
    // wants frames and the simulator did not render one.
    let mut observe = |sim: &mut S, mut obs: Observation| {
        if wants_frames && obs.frame.is_none() {
            obs.frame = Some(sim.current_frame().map_err(RolloutError::Sim)?);
        }
        if keep_frames {
            frames.extend(obs.frame.clone());
        }
        Ok::<_, RolloutError<S::Error, A::Error>>(obs)
    };
    let start = EpisodeStart {
        pose: episode.start,
        max_steps: MAX_STEPS,
    };
    let first = sim.reset(&start).map_err(RolloutError::Sim)?;
    let mut obs = observe(sim, first)?;
    let mut action = agent.act(&obs).map_err(RolloutError::Agent)?;
    let mut predicted_box = None;
    let mut called_done = false;
    loop {
        if action == Action::Done {
            let frame = match &obs.frame {
                Some(f) => f.clone(),
                None => sim.current_frame().map_err(RolloutError::Sim)?,
            };
            obs.frame = Some(frame.clone());
            predicted_box = agent
                .select_box(&obs, &frame)
                .map_err(RolloutError::Agent)?;
            sim.step(Action::Done).map_err(RolloutError::Sim)?;
            actions.push(Action::Done);
            called_done = true;
            break;
        }
        let out = sim.step(action).map_err(RolloutError::Sim)?;
        actions.push(action);
        poses.push(out.observation.pose);
        let truncated = out.truncated;
        obs = observe(sim, out.observation)?;
        if truncated {
            break;
        }
        action = agent.act(&obs).map_err(RolloutError::Agent)?;
    }
    // The judge's facts: every object whose type could count under either matching rule.
    let satisfying: Vec<String> = episode
        .satisfying_types
        .iter()
        .map(|t| t.as_str().to_owned())
        .collect();
    let views = sim.object_views().map_err(RolloutError::Sim)?;
    let objects = views
        .iter()
        .filter(|v| {
            satisfying
                .iter()
                .any(|t| TypeMatch::OfficialSubstring.matches(v.object_type.as_str(), t))
        })
        .map(|v| v.fact())
        .collect();
    let record = EpisodeRecord {
        episode_id: episode.id.clone(),
        setting: episode.setting,
        seed,
        demand: episode.demand.clone(),
        satisfying_types: satisfying,
        called_done,
        steps: actions.len() as u32,
        objects,
        predicted_box,
        path: poses.iter().map(|p| [p.x(), p.z()]).collect(),
        shortest_path_m: episode.shortest_path_m,
        failure: None,
    };
    Ok(Rollout {
        record,
        poses,
        actions,
        frames,
    })
}
