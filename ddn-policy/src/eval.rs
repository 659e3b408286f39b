//! The evaluation runner: every (seed, episode) pair, in parallel, deterministic, resumable,
//! over any [`Simulator`] a factory makes for an episode's house.

use std::collections::HashMap;

use ddn_metrics::EpisodeRecord;
use ddn_sim_bridge::{Episode, HouseRef, Simulator};
use rayon::prelude::*;

use crate::agent::Agent;
use crate::error::{PolicyError, Result};
use crate::rollout::{RolloutError, rollout};
use crate::run::RecordLog;

pub use crate::episodes::{
    EpisodeListConfig, EpisodeLists, HousePool, HouseSet, ProcthorSplits, draw_retrying,
    make_episode_lists,
};
pub use crate::run::{RunFolder, read_records};

/// Episodes run between two appends to the log (a kill loses at most one batch).
const BATCH: usize = 64;

/// What the runner does when the simulator fails in an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Faults {
    /// Stop the run, naming the episode and seed (the embedded simulator: a failure is a bug).
    #[default]
    Stop,
    /// Record the episode as failed, with the reason in [`EpisodeRecord::failure`], and go on
    /// (an external simulator that can die or hang). Agent errors still stop the run.
    Record,
}

/// Runs the agents made by `make_agent` on every (seed, episode) pair not yet in `log`, each
/// in a simulator that `make_sim` makes for the episode's house, appending one record per
/// finished episode, and returns the records of all requested pairs (those of earlier runs
/// included), in (setting, seed, episode) order. `progress` is called with (done, total)
/// after each batch.
///
/// An agent gets the oracle facts only if it is [`Agent::privileged`]. A failing episode
/// stops the run with the episode and seed named; the batches before it stay in the log.
/// [`evaluate_with`] with [`Faults::Record`] records simulator failures instead.
pub fn evaluate<S, F, A, M>(
    episodes: &[Episode],
    seeds: &[u64],
    make_sim: F,
    make_agent: M,
    log: &mut RecordLog,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<EpisodeRecord>>
where
    S: Simulator,
    F: Fn(&HouseRef) -> std::result::Result<S, S::Error> + Sync,
    A: Agent,
    M: Fn(u64, &Episode) -> A + Sync,
{
    evaluate_with(
        episodes,
        seeds,
        make_sim,
        make_agent,
        log,
        progress,
        Faults::Stop,
    )
}

/// The record of an episode the simulator could not run: a failure of the agent, with the
/// reason.
#[must_use]
pub fn failed_record(episode: &Episode, seed: u64, reason: String) -> EpisodeRecord {
    EpisodeRecord {
        episode_id: episode.id.clone(),
        setting: episode.setting,
        seed,
        demand: episode.demand.clone(),
        satisfying_types: episode
            .satisfying_types
            .iter()
            .map(|t| t.as_str().to_owned())
            .collect(),
        called_done: false,
        steps: 0,
        objects: Vec::new(),
        predicted_box: None,
        path: vec![[episode.start.x(), episode.start.z()]],
        shortest_path_m: episode.shortest_path_m,
        failure: Some(reason),
    }
}

/// [`evaluate`], with a choice of what a simulator failure does.
pub fn evaluate_with<S, F, A, M>(
    episodes: &[Episode],
    seeds: &[u64],
    make_sim: F,
    make_agent: M,
    log: &mut RecordLog,
    progress: &(dyn Fn(usize, usize) + Sync),
    faults: Faults,
) -> Result<Vec<EpisodeRecord>>
where
    S: Simulator,
    F: Fn(&HouseRef) -> std::result::Result<S, S::Error> + Sync,
    A: Agent,
    M: Fn(u64, &Episode) -> A + Sync,
{
    let jobs: Vec<(u64, &Episode)> = seeds
        .iter()
        .flat_map(|&seed| episodes.iter().map(move |e| (seed, e)))
        .filter(|(seed, e)| !log.contains(*seed, &e.id))
        .collect();
    let total = seeds.len() * episodes.len();
    let mut finished = total - jobs.len();
    progress(finished, total);
    let run_one = |&(seed, episode): &(u64, &Episode)| -> Result<EpisodeRecord> {
        let failed = |source: Box<dyn std::error::Error + Send + Sync>| PolicyError::Episode {
            episode: episode.id.clone(),
            seed,
            source,
        };
        let record_fault = |what: &str, e: &dyn std::error::Error| {
            Ok(failed_record(episode, seed, format!("{what}: {e}")))
        };
        let mut sim = match make_sim(&episode.house) {
            Ok(s) => s,
            Err(e) if faults == Faults::Record => {
                return record_fault("the simulator did not start", &e);
            }
            Err(e) => return Err(failed(Box::new(e))),
        };
        let mut agent = make_agent(seed, episode);
        match rollout(&mut sim, episode, &mut agent, seed, false) {
            Ok(r) => Ok(r.record),
            Err(RolloutError::Sim(e)) if faults == Faults::Record => record_fault("simulator", &e),
            Err(e) => Err(failed(Box::new(e))),
        }
    };
    for batch in jobs.chunks(BATCH) {
        let results: Vec<Result<EpisodeRecord>> = batch.par_iter().map(run_one).collect();
        // Keep the episodes that finished before the first failure of the batch.
        let mut done = Vec::with_capacity(results.len());
        let mut failure = None;
        for r in results {
            match r {
                Ok(r) if failure.is_none() => done.push(r),
                Ok(_) => {}
                Err(e) => {
                    failure.get_or_insert(e);
                }
            }
        }
        finished += done.len();
        log.append(done)?;
        if let Some(e) = failure {
            return Err(e);
        }
        progress(finished, total);
    }
    let order: HashMap<&str, usize> = episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.id.as_str(), i))
        .collect();
    // Only the requested (seed, episode) pairs: the log may hold other seeds of earlier runs.
    let mut records: Vec<EpisodeRecord> = log
        .records()
        .iter()
        .filter(|r| seeds.contains(&r.seed) && order.contains_key(r.episode_id.as_str()))
        .cloned()
        .collect();
    records.sort_by_key(|r| {
        (
            r.setting,
            r.seed,
            order
                .get(r.episode_id.as_str())
                .copied()
                .unwrap_or(usize::MAX),
        )
    });
    Ok(records)
}
