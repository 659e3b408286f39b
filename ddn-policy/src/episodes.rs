//! Houses and episodes: the prepared houses of a run ([`HouseSet`]), the fixed evaluation
//! lists of the four settings ([`EpisodeLists`]), and the one retrying draw both the lists
//! and expert-trajectory collection use ([`draw_retrying`]).

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use ddn_dataset::Dataset;
use ddn_dataset::hash::splitmix;
use ddn_metrics::Setting;
use ddn_sim_bridge::{
    EmbeddedSim, Episode, Expert, ExpertConfig, GeneratorConfig, HouseRef, HouseSplit,
    PreparedHouse, SimConfig, SimError, Skip, SkipCounts, draw_episode, generate_house,
    setting_splits,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// Prepared houses by reference.
#[derive(Clone, Debug, Default)]
pub struct HouseSet {
    houses: HashMap<HouseRef, PreparedHouse>,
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
                Ok((HouseRef::Seed(s), PreparedHouse::new(Arc::new(h))?))
            })
            .collect::<Result<HashMap<_, _>>>()?;
        Ok(HouseSet { houses })
    }

    /// Adds a prepared house under `house`.
    pub fn insert(&mut self, house: HouseRef, prepared: PreparedHouse) {
        self.houses.insert(house, prepared);
    }

    /// The house `house`.
    pub fn get(&self, house: &HouseRef) -> Option<&PreparedHouse> {
        self.houses.get(house)
    }

    fn missing(&self, house: &HouseRef) -> String {
        format!(
            "house {house} is not among the {} loaded houses",
            self.len()
        )
    }

    /// The house `house`, or an error naming it.
    pub fn require(&self, house: &HouseRef) -> Result<&PreparedHouse> {
        self.get(house)
            .ok_or_else(|| PolicyError::Episodes(self.missing(house)))
    }

    /// An embedded simulator in `house`: the factory the evaluation runner takes.
    pub fn simulator(&self, house: &HouseRef, cfg: SimConfig) -> Result<EmbeddedSim, SimError> {
        let prepared = self
            .get(house)
            .ok_or_else(|| SimError::Config(self.missing(house)))?;
        EmbeddedSim::new(cfg, prepared.clone())
    }

    /// All prepared houses.
    pub fn iter(&self) -> impl Iterator<Item = (&HouseRef, &PreparedHouse)> {
        self.houses.iter()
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

/// Draw attempts per episode before giving up (each attempt a new house, start and demand).
pub const DRAW_ATTEMPTS: u64 = 64;

/// The houses a draw picks from: the first `count` seeds of `split`, or the `listed` houses
/// when given (ProcTHOR houses), prepared in `houses`.
#[derive(Clone, Copy, Debug)]
pub struct HousePool<'a> {
    /// The house split.
    pub split: HouseSplit,
    /// How many of its first seeds.
    pub count: u64,
    /// Where they are prepared.
    pub houses: &'a HouseSet,
    /// The houses to draw from instead of the split's seeds.
    pub listed: Option<&'a [HouseRef]>,
}

/// Draws one episode of `setting`, retrying up to [`DRAW_ATTEMPTS`] times. Attempt `a` draws
/// from `ChaCha8Rng::seed_from_u64(key(a))`: first a house, uniformly from `pool`, then the
/// start and demand ([`draw_episode`]). Returns the episode (if one was drawn) and the
/// skipped draws, so the result does not depend on which thread ran it.
pub fn draw_retrying(
    id: &str,
    setting: Setting,
    pool: HousePool<'_>,
    dataset: &Dataset,
    expert: &mut Expert,
    key: impl Fn(u64) -> u64,
) -> (Option<Episode>, Vec<Skip>) {
    let mut skips = Vec::new();
    let count = pool.listed.map_or(pool.count, |l| l.len() as u64);
    if count == 0 {
        return (None, skips);
    }
    for attempt in 0..DRAW_ATTEMPTS {
        let mut rng = ChaCha8Rng::seed_from_u64(key(attempt));
        let k = rng.random_range(0..count);
        let house = match pool.listed {
            Some(l) => l[k as usize].clone(),
            None => HouseRef::Seed(pool.split.seed(k)),
        };
        let Some(prepared) = pool.houses.get(&house) else {
            continue;
        };
        match draw_episode(
            id.to_owned(),
            setting,
            house,
            prepared,
            dataset,
            expert,
            &mut rng,
        ) {
            Ok(e) => return (Some(e), skips),
            Err(s) => skips.push(s),
        }
    }
    (None, skips)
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
    /// ProcTHOR dataset splits to draw the houses from instead of the generator: houses
    /// `0..houses_per_split` of each (`procthor:SPLIT/INDEX`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub procthor: Option<ProcthorSplits>,
}

/// The ProcTHOR splits of the seen and unseen houses (the names of their JSON-lines files,
/// e.g. `train` and `val` for ProcTHOR-10K's `train.jsonl.gz` and `val.jsonl.gz`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcthorSplits {
    /// The split of the seen-house settings.
    pub seen: String,
    /// The split of the unseen-house settings.
    pub unseen: String,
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
            procthor: None,
        }
    }

    /// The listed houses of a house split, for ProcTHOR lists (`None` for the generator's).
    pub fn listed_houses(&self, split: HouseSplit) -> Option<Vec<HouseRef>> {
        let p = self.procthor.as_ref()?;
        let name = if split == HouseSplit::Train {
            &p.seen
        } else {
            &p.unseen
        };
        Some(
            (0..self.houses_per_split as usize)
                .map(|index| HouseRef::Procthor {
                    split: name.clone(),
                    index,
                })
                .collect(),
        )
    }

    /// The house seeds the lists draw from.
    pub fn house_seeds(&self) -> Vec<u64> {
        let mut v = Vec::new();
        for split in [HouseSplit::Train, HouseSplit::Test] {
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
        let listed = cfg.listed_houses(house_split);
        let drawn: Vec<(Option<Episode>, Vec<Skip>)> = (0..cfg.per_setting)
            .into_par_iter()
            .map_init(
                || Expert::new(cfg.expert),
                |expert, k| {
                    let Ok(expert) = expert.as_mut() else {
                        return (None, Vec::new());
                    };
                    let id = format!("{}/{k:04}", setting.name());
                    draw_retrying(
                        &id,
                        setting,
                        HousePool {
                            split: house_split,
                            count: cfg.houses_per_split,
                            houses,
                            listed: listed.as_deref(),
                        },
                        dataset,
                        expert,
                        |attempt| {
                            splitmix(splitmix(cfg.seed, si as u64), splitmix(k as u64, attempt))
                        },
                    )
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
                    let reasons: Vec<String> =
                        counts.0.iter().map(|(k, v)| format!("{k}: {v}")).collect();
                    return Err(PolicyError::Episodes(format!(
                        "could not draw a satisfiable {setting} episode in {DRAW_ATTEMPTS} attempts (skipped so far: {})",
                        if reasons.is_empty() {
                            "none; no house of the split is loaded".to_owned()
                        } else {
                            reasons.join("; ")
                        }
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
