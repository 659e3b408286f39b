//! Fixed episode lists and the evaluation runner: parallel, deterministic, resumable.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ddn_dataset::Dataset;
use ddn_metrics::{EpisodeRecord, Setting};
use ddn_sim_bridge::{
    CameraConfig, EmbeddedSim, Episode, Expert, ExpertConfig, GeneratorConfig, PreparedHouse,
    SimConfig, SkipCounts, draw_episode, generate_house, setting_splits,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::agent::Agent;
use crate::error::{PolicyError, Result};
use crate::rollout::rollout;

/// Prepared houses by seed.
#[derive(Clone, Debug, Default)]
pub struct HouseSet {
    houses: HashMap<u64, PreparedHouse>,
}

impl HouseSet {
    /// Generates and prepares the houses `seeds` (in parallel).
    pub fn generate(
        seeds: impl IntoIterator<Item = u64>,
        cfg: &GeneratorConfig,
    ) -> Result<HouseSet> {
        let seeds: Vec<u64> = seeds.into_iter().collect();
        let houses = seeds
            .par_iter()
            .map(|&s| {
                let h = generate_house(s, cfg)?;
                Ok((s, PreparedHouse::new(Arc::new(h))?))
            })
            .collect::<Result<HashMap<_, _>>>()?;
        Ok(HouseSet { houses })
    }

    /// The house of `seed`.
    pub fn get(&self, seed: u64) -> Option<&PreparedHouse> {
        self.houses.get(&seed)
    }

    /// All prepared houses.
    pub fn iter(&self) -> impl Iterator<Item = &PreparedHouse> {
        self.houses.values()
    }

    /// Number of houses.
    pub fn len(&self) -> usize {
        self.houses.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.houses.is_empty()
    }
}

/// How the fixed episode lists are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeListConfig {
    /// Episodes per setting (the paper's tables use 500 here by default).
    pub per_setting: usize,
    /// Houses per house split (the first seeds of the train and test splits).
    pub houses_per_split: u64,
    /// The seed of the draw.
    pub seed: u64,
    /// The expert that measures shortest paths.
    pub expert: ExpertConfig,
    /// The house generator.
    pub generator: GeneratorConfig,
    /// The dataset's name (so a list is not reused with another dataset).
    pub dataset: String,
}

impl EpisodeListConfig {
    /// The default lists: 500 episodes per setting in 200 houses per split, seed 0.
    pub fn new(dataset: &Dataset) -> Self {
        EpisodeListConfig {
            per_setting: 500,
            houses_per_split: 200,
            seed: 0,
            expert: ExpertConfig::default(),
            generator: GeneratorConfig::default(),
            dataset: dataset.name().to_owned(),
        }
    }

    /// The house seeds the lists draw from.
    pub fn house_seeds(&self) -> Vec<u64> {
        let mut v = Vec::new();
        for split in [
            ddn_sim_bridge::HouseSplit::Train,
            ddn_sim_bridge::HouseSplit::Test,
        ] {
            v.extend((0..self.houses_per_split).map(|i| split.seed(i)));
        }
        v
    }
}

/// The four fixed lists and what was skipped drawing them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLists {
    /// How they were drawn.
    pub config: EpisodeListConfig,
    /// All episodes, setting by setting.
    pub episodes: Vec<Episode>,
    /// Skipped draws per setting, by reason.
    pub skipped: BTreeMap<Setting, SkipCounts>,
}

use ddn_dataset::hash::splitmix as mix;

/// Draws the fixed lists: for each setting, `per_setting` episodes, each from its own seeded
/// stream (so the lists do not depend on thread scheduling), redrawing on a skip.
pub fn make_episode_lists(
    dataset: &Dataset,
    cfg: &EpisodeListConfig,
    houses: &HouseSet,
) -> Result<EpisodeLists> {
    let mut episodes = Vec::new();
    let mut skipped = BTreeMap::new();
    for (si, setting) in Setting::ALL.into_iter().enumerate() {
        let (house_split, _) = setting_splits(setting);
        let drawn: Vec<(Option<Episode>, Vec<ddn_sim_bridge::Skip>)> = (0..cfg.per_setting)
            .into_par_iter()
            .map_init(
                || Expert::new(cfg.expert),
                |expert, k| {
                    let Ok(expert) = expert.as_mut() else {
                        return (None, Vec::new());
                    };
                    let mut skips = Vec::new();
                    for attempt in 0..64u64 {
                        let key = mix(mix(cfg.seed, si as u64), mix(k as u64, attempt));
                        let mut rng = ChaCha8Rng::seed_from_u64(key);
                        let house_seed =
                            house_split.seed(rng.random_range(0..cfg.houses_per_split));
                        let Some(prepared) = houses.get(house_seed) else {
                            continue;
                        };
                        let id = format!("{}/{k:04}", setting.name());
                        match draw_episode(
                            id, setting, house_seed, prepared, dataset, expert, &mut rng,
                        ) {
                            Ok(e) => return (Some(e), skips),
                            Err(s) => skips.push(s),
                        }
                    }
                    (None, skips)
                },
            )
            .collect();
        let mut counts = SkipCounts::default();
        for (e, skips) in drawn {
            for s in skips {
                counts.add(s);
            }
            match e {
                Some(e) => episodes.push(e),
                None => {
                    return Err(PolicyError::Episodes(format!(
                        "could not draw a satisfiable {setting} episode in 64 attempts; see the skip counts"
                    )));
                }
            }
        }
        skipped.insert(setting, counts);
    }
    Ok(EpisodeLists {
        config: cfg.clone(),
        episodes,
        skipped,
    })
}

/// Reads records appended by earlier runs. A torn last line (a run killed mid-write) is
/// dropped and the file cut back to the last complete record, so the run can go on.
pub fn read_records(path: &Path) -> Result<Vec<EpisodeRecord>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let io = |source| PolicyError::Io {
        path: path.to_owned(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut out = Vec::new();
    let mut good_bytes = 0u64;
    let lines: Vec<String> = std::io::BufReader::new(file)
        .lines()
        .collect::<std::io::Result<_>>()
        .map_err(io)?;
    let n = lines.len();
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            good_bytes += line.len() as u64 + 1;
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(line) {
            Ok(r) => {
                out.push(r);
                good_bytes += line.len() as u64 + 1;
            }
            Err(e) if i + 1 == n => {
                tracing_note(&format!(
                    "{}: dropping a torn last record ({e})",
                    path.display()
                ));
                let f = std::fs::OpenOptions::new()
                    .write(true)
                    .open(path)
                    .map_err(io)?;
                f.set_len(good_bytes).map_err(io)?;
            }
            Err(e) => {
                return Err(PolicyError::Json {
                    path: path.to_owned(),
                    line: i + 1,
                    message: e.to_string(),
                });
            }
        }
    }
    Ok(out)
}

fn tracing_note(msg: &str) {
    eprintln!("note: {msg}");
}

/// One evaluation job.
#[derive(Clone, Copy, Debug)]
struct Job<'a> {
    seed: u64,
    episode: &'a Episode,
}

/// Runs the agents made by `make_agent` on every (seed, episode) pair not yet in `log`,
/// appending one JSON line per finished episode, and returns the records of all requested
/// pairs (those of earlier runs included), in (setting, seed, episode) order. `camera` is the agents' camera.
/// `progress` is called with (done, total) after each batch.
pub fn evaluate<F>(
    episodes: &[Episode],
    houses: &HouseSet,
    seeds: &[u64],
    make_agent: F,
    camera: CameraConfig,
    log: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<EpisodeRecord>>
where
    F: Fn(u64, &Episode) -> Box<dyn Agent + Send> + Sync,
{
    let mut records = read_records(log)?;
    let done: HashSet<(u64, String)> = records
        .iter()
        .map(|r| (r.seed, r.episode_id.clone()))
        .collect();
    let jobs: Vec<Job<'_>> = seeds
        .iter()
        .flat_map(|&seed| episodes.iter().map(move |episode| Job { seed, episode }))
        .filter(|j| !done.contains(&(j.seed, j.episode.id.clone())))
        .collect();
    let total = seeds.len() * episodes.len();
    let mut finished = total - jobs.len();
    progress(finished, total);
    if let Some(dir) = log.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| PolicyError::Io {
            path: dir.to_owned(),
            source,
        })?;
    }
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .map_err(|source| PolicyError::Io {
            path: log.to_owned(),
            source,
        })?;
    let Some(first) = episodes.first() else {
        return Ok(Vec::new());
    };
    let frames_needed = make_agent(0, first).uses_frames();
    let shared: Vec<PreparedHouse> = houses.iter().cloned().collect();
    for batch in jobs.chunks(64) {
        let results: Vec<Result<EpisodeRecord>> = batch
            .par_iter()
            .map_init(
                || {
                    let mut sim = EmbeddedSim::new(SimConfig {
                        camera,
                        render: frames_needed,
                    })?;
                    sim.register(shared.iter().cloned());
                    Ok::<_, PolicyError>(sim)
                },
                |sim, job| {
                    let sim = sim
                        .as_mut()
                        .map_err(|e| PolicyError::Episodes(e.to_string()))?;
                    let prepared = houses.get(job.episode.house_seed).ok_or_else(|| {
                        PolicyError::Episodes(format!(
                            "episode {} names house {} that is not loaded",
                            job.episode.id, job.episode.house_seed
                        ))
                    })?;
                    let mut agent = make_agent(job.seed, job.episode);
                    let r = rollout(
                        sim,
                        &prepared.house,
                        job.episode,
                        &mut agent,
                        job.seed,
                        false,
                    )?;
                    Ok(r.record)
                },
            )
            .collect();
        let mut text = String::new();
        for r in results {
            let r = r?;
            text.push_str(
                &serde_json::to_string(&r).map_err(|e| PolicyError::Episodes(e.to_string()))?,
            );
            text.push('\n');
            records.push(r);
        }
        file.write_all(text.as_bytes())
            .and_then(|_| file.flush())
            .and_then(|_| file.sync_data())
            .map_err(|source| PolicyError::Io {
                path: log.to_owned(),
                source,
            })?;
        finished += batch.len();
        progress(finished, total);
    }
    let order: HashMap<&str, usize> = episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.id.as_str(), i))
        .collect();
    // Only the requested (seed, episode) pairs: the log may hold other seeds of earlier runs.
    records.retain(|r| seeds.contains(&r.seed) && order.contains_key(r.episode_id.as_str()));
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

/// Where a run folder keeps things.
#[derive(Clone, Debug)]
pub struct RunFolder {
    /// The folder.
    pub dir: PathBuf,
}

impl RunFolder {
    /// The per-episode log.
    pub fn records(&self) -> PathBuf {
        self.dir.join("records.jsonl")
    }
    /// The fixed episode lists.
    pub fn episodes(&self) -> PathBuf {
        self.dir.join("episodes.json")
    }
}
