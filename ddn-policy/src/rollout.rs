//! The episode loop: an agent in a simulator, from reset to Done or the step limit, and the
//! ddn-metrics record the judge reads.

use std::sync::Arc;

use ddn_metrics::{EpisodeRecord, TypeMatch};
use ddn_sim_bridge::{
    Action, Episode, EpisodeStart, Frame, House, MAX_STEPS, Observation, Pose, Simulator,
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
    /// The frames seen, when asked for (the start first).
    pub frames: Vec<Frame>,
}

/// Runs `agent` on `episode` in `sim`. `house` must be the episode's house (its objects
/// named by `episode.targets`); `seed` is the evaluation seed written into the record.
/// With `keep_frames`, every frame is rendered and kept (for pictures).
pub fn rollout<S: Simulator>(
    sim: &mut S,
    house: &Arc<House>,
    episode: &Episode,
    agent: &mut dyn Agent,
    seed: u64,
    keep_frames: bool,
) -> Result<Rollout, S::Error> {
    let targets: Vec<usize> = house
        .objects
        .iter()
        .enumerate()
        .filter(|(_, o)| episode.targets.contains(&o.id))
        .map(|(i, _)| i)
        .collect();
    let task = Task {
        demand: &episode.demand,
        oracle: Oracle {
            house,
            targets: &targets,
            expert_actions: &episode.expert_actions,
        },
    };
    let start = EpisodeStart {
        house: house.clone(),
        pose: episode.start,
        max_steps: MAX_STEPS,
    };
    agent.reset(&task);
    let mut poses = vec![episode.start];
    let mut actions = Vec::new();
    let mut frames = Vec::new();
    let wants_frames = agent.uses_frames() || keep_frames;
    let mut action = {
        let obs = sim.reset(&start)?;
        let steps = obs.steps;
        if wants_frames && obs.frame.is_none() {
            let f = sim.current_frame()?.clone();
            let obs = Observation {
                pose: episode.start,
                steps,
                frame: Some(&f),
            };
            if keep_frames {
                frames.push(f.clone());
            }
            agent.act(&obs)
        } else {
            if keep_frames {
                frames.extend(obs.frame.cloned());
            }
            agent.act(&obs)
        }
    };
    let mut predicted_box = None;
    let mut called_done = false;
    loop {
        if action == Action::Done {
            let pose = *poses.last().unwrap_or(&episode.start);
            let steps = actions.len() as u32;
            let frame = sim.current_frame()?;
            let obs = Observation {
                pose,
                steps,
                frame: Some(frame),
            };
            predicted_box = agent.select_box(&obs, frame);
            sim.step(Action::Done)?;
            actions.push(Action::Done);
            called_done = true;
            break;
        }
        let (pose, steps, truncated) = {
            let out = sim.step(action)?;
            (out.observation.pose, out.observation.steps, out.truncated)
        };
        actions.push(action);
        poses.push(pose);
        if wants_frames {
            let f = sim.current_frame()?.clone();
            if !truncated {
                let obs = Observation {
                    pose,
                    steps,
                    frame: Some(&f),
                };
                action = agent.act(&obs);
            }
            if keep_frames {
                frames.push(f);
            }
        } else if !truncated {
            let obs = Observation {
                pose,
                steps,
                frame: None,
            };
            action = agent.act(&obs);
        }
        if truncated {
            break;
        }
    }
    // The judge's facts: every object whose type could count under either matching rule.
    let satisfying: Vec<String> = episode
        .satisfying_types
        .iter()
        .map(|t| t.as_str().to_owned())
        .collect();
    let views = sim.object_views()?;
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
    };
    Ok(Rollout {
        record,
        poses,
        actions,
        frames,
    })
}
