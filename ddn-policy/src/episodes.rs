//! Houses and episodes: the prepared houses of a run ([`HouseSet`]), the fixed evaluation
//! lists of the four settings ([`EpisodeLists`]), and the one retrying draw both the lists
//! and expert-trajectory collection use ([`draw_retrying`]).

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, OnceLock};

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

/// Prepared houses by reference: generated up front ([`HouseSet::generate`]) or each on
/// first use ([`HouseSet::lazy`]).
#[derive(Clone, Debug, Default)]
pub struct HouseSet {
    houses: HashMap<HouseRef, PreparedHouse>,
    /// Houses prepared when first asked for: a draw from a pool of 200 validation houses
    /// for 2 episodes touches a handful, and generating a house costs about 30 ms.
    on_demand: HashMap<HouseRef, Arc<OnDemand>>,
}

/// One house of [`HouseSet::lazy`]: its seed, the generator, and the house once prepared
/// (or why it could not be).
#[derive(Debug)]
struct OnDemand {
    seed: u64,
    cfg: GeneratorConfig,
    cell: OnceLock<std::result::Result<PreparedHouse, String>>,
}

impl OnDemand {
    fn get(&self) -> &std::result::Result<PreparedHouse, String> {
        // Generating a house uses no rayon, so a worker waiting here for another one's
        // house cannot be the thread that house's generation waits for.
        self.cell
            .get_or_init(|| prepare(self.seed, &self.cfg).map_err(|e| e.to_string()))
    }
}

/// House `seed` generated with `cfg` and prepared for the simulator.
fn prepare(seed: u64, cfg: &GeneratorConfig) -> Result<PreparedHouse> {
    Ok(PreparedHouse::new(Arc::new(generate_house(seed, cfg)?))?)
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
            .map(|&s| Ok((HouseRef::Seed(s), prepare(s, cfg)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        Ok(HouseSet {
            houses,
            on_demand: HashMap::new(),
        })
    }

    /// The houses `seeds`, each generated and prepared when first asked for (by
    /// [`get`](Self::get), a draw, a simulator), once, by whichever thread asks first. The
    /// same houses as [`generate`](Self::generate), bit for bit, for work that touches few
    /// of many (a handful of validation episodes drawn from 200 houses).
    pub fn lazy(seeds: impl IntoIterator<Item = u64>, cfg: &GeneratorConfig) -> HouseSet {
        let on_demand = seeds
            .into_iter()
            .map(|seed| {
                let d = OnDemand {
                    seed,
                    cfg: cfg.clone(),
                    cell: OnceLock::new(),
                };
                (HouseRef::Seed(seed), Arc::new(d))
            })
            .collect();
        HouseSet {
            houses: HashMap::new(),
            on_demand,
        }
    }

    /// Adds a prepared house under `house`.
    pub fn insert(&mut self, house: HouseRef, prepared: PreparedHouse) {
        self.on_demand.remove(&house);
        self.houses.insert(house, prepared);
    }

    /// The house `house`, prepared now if it is one of [`lazy`](Self::lazy)'s and was not
    /// asked for before; `None` if the set does not hold it (or it could not be generated:
    /// [`require`](Self::require) says why).
    pub fn get(&self, house: &HouseRef) -> Option<&PreparedHouse> {
        match self.houses.get(house) {
            Some(p) => Some(p),
            None => self.on_demand.get(house)?.get().as_ref().ok(),
        }
    }

    fn missing(&self, house: &HouseRef) -> String {
        match self.on_demand.get(house).map(|d| d.get()) {
            Some(Err(e)) => format!("house {house} could not be generated: {e}"),
            _ => format!(
                "house {house} is not among the {} loaded houses",
                self.len()
            ),
        }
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

    /// An embedded simulator in episode `e`'s house, reset to its start (the step limit
    /// [`MAX_STEPS`](ddn_sim_bridge::MAX_STEPS)), and the pose it starts at.
    pub fn simulator_at_start(
        &self,
        e: &Episode,
        cfg: SimConfig,
    ) -> Result<(EmbeddedSim, ddn_sim_bridge::Pose), SimError> {
        let mut sim = self.simulator(&e.house, cfg)?;
        let start = ddn_sim_bridge::Simulator::reset(
            &mut sim,
            &ddn_sim_bridge::EpisodeStart {
                pose: e.start,
                max_steps: ddn_sim_bridge::MAX_STEPS,
            },
        )?;
        Ok((sim, start.pose))
    }

    /// The houses prepared so far: all of [`generate`](Self::generate)'s, those of
    /// [`lazy`](Self::lazy)'s that were asked for.
    pub fn iter(&self) -> impl Iterator<Item = (&HouseRef, &PreparedHouse)> {
        let ready = self
            .on_demand
            .iter()
            .filter_map(|(h, d)| Some((h, d.cell.get()?.as_ref().ok()?)));
        self.houses.iter().chain(ready)
    }

    /// How many houses the set holds, prepared or not.
    pub fn len(&self) -> usize {
        self.houses.len() + self.on_demand.len()
    }

    /// How many of them are prepared.
    pub fn prepared(&self) -> usize {
        self.iter().count()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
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
