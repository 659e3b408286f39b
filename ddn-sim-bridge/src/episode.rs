//! Episodes: a house, a start pose and a demand, with the facts the judge needs.
//!
//! The sampler follows the official DDN environment: a random reachable start position,
//! a yaw in {0°, 90°, 180°, 270°} and a horizon in {-30°, 0°, 30°}, and a demand drawn from
//! the instruction split among those whose satisfying objects are in the house. Unlike the
//! official evaluation, which samples anew on every run, episodes here are drawn once from a
//! seed and serialised, so every agent is judged on the same ones; each carries its A*
//! expert plan, whose path length is the ℓ of SPL. Unsatisfiable draws (no demand of the
//! split is satisfiable in the house, or no pose sees a satisfying object) are skipped and
//! counted by reason.
//!
//! The shortest path of SPL is the lattice geodesic the A* expert follows, not AI2-THOR's
//! `GetShortestPath`: that returns NavMesh corners the grid agent cannot follow (ai2thor
//! issues #825, #830, #1054), so its lengths are shorter than any path the agent can take and
//! SPL computed with them is biased low. With the lattice geodesic, an agent that follows the
//! expert scores SPL 1.

use std::collections::BTreeMap;

use ddn_dataset::{Dataset, DemandId, ObjectType, Split};
use ddn_metrics::Setting;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::action::{Action, Pose};
use crate::embedded::PreparedHouse;
use crate::expert::{Expert, NoPlan};
use crate::generator::HouseSplit;
use crate::house::House;
use crate::sim::HouseRef;

/// One episode of a fixed evaluation list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Unique within its list: `<setting>/<index>`.
    pub id: String,
    /// The setting it belongs to.
    pub setting: Setting,
    /// The house.
    pub house: HouseRef,
    /// Start pose.
    pub start: Pose,
    /// The demand instruction.
    pub demand: String,
    /// The object types that satisfy it.
    pub satisfying_types: Vec<ObjectType>,
    /// Ids of the objects in the house that satisfy it.
    pub targets: Vec<String>,
    /// The A* expert's actions (ending with Done).
    pub expert_actions: Vec<Action>,
    /// The expert's planar path length: SPL's shortest path, metres.
    pub shortest_path_m: f32,
}

/// The house split and instruction split of a setting.
pub fn setting_splits(s: Setting) -> (HouseSplit, Split) {
    match s {
        Setting::SeenHouseSeenInstruction => (HouseSplit::Train, Split::Seen),
        Setting::SeenHouseUnseenInstruction => (HouseSplit::Train, Split::Unseen),
        Setting::UnseenHouseSeenInstruction => (HouseSplit::Test, Split::Seen),
        Setting::UnseenHouseUnseenInstruction => (HouseSplit::Test, Split::Unseen),
    }
}

/// Why a draw was skipped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Skip {
    /// No demand of the split has a satisfying object in the house.
    NoDemandInHouse,
    /// The start position could not be drawn (no free floor).
    NoStart,
    /// The expert found no plan.
    Expert(NoPlan),
}

/// Indices of the objects of `house` that satisfy demand `d`.
pub fn targets_of(house: &House, types: &[ObjectType]) -> Vec<usize> {
    house
        .objects
        .iter()
        .enumerate()
        .filter(|(_, o)| types.contains(&o.object_type))
        .map(|(i, _)| i)
        .collect()
}

/// Draws one episode in `prepared` (the house `house`) for `setting`; `rng` decides the
/// start and the demand. The demands are those of the setting's instruction split in
/// `dataset`.
pub fn draw_episode(
    id: String,
    setting: Setting,
    house: HouseRef,
    prepared: &PreparedHouse,
    dataset: &Dataset,
    expert: &mut Expert,
    rng: &mut impl Rng,
) -> Result<Episode, Skip> {
    let (_, split) = setting_splits(setting);
    let house_ref = house;
    let house = &prepared.house;
    let present = house.object_types();
    let candidates: Vec<DemandId> = dataset
        .splits()
        .get(split)
        .iter()
        .copied()
        .filter(|d| {
            dataset
                .demand(*d)
                .objects
                .iter()
                .any(|t| present.binary_search(t).is_ok())
        })
        .collect();
    if candidates.is_empty() {
        return Err(Skip::NoDemandInHouse);
    }
    let demand = dataset.demand(candidates[rng.random_range(0..candidates.len())]);
    // A random free position of the largest reachable area: draw a free node, then keep it
    // only if it reaches at least half of the free floor (rules out closets cut off by
    // furniture).
    let (w, h, ox, oz) = prepared.nav.extent();
    let free = prepared.nav.free_count();
    let mut start = None;
    for _ in 0..200 {
        let (ix, iz) = (
            ox + rng.random_range(0..w as i32),
            oz + rng.random_range(0..h as i32),
        );
        if prepared.nav.is_free(ix, iz) && prepared.nav.distances_from(ix, iz).count() * 2 >= free {
            start = Some((ix, iz));
            break;
        }
    }
    let Some((ix, iz)) = start else {
        return Err(Skip::NoStart);
    };
    let yaw = [0u8, 3, 6, 9][rng.random_range(0..4)];
    let horizon = [-30i8, 0, 30][rng.random_range(0..3)];
    let pose = Pose {
        ix,
        iz,
        yaw,
        horizon,
    };
    let targets = targets_of(house, &demand.objects);
    let plan = expert
        .plan(prepared, pose, &targets)
        .map_err(Skip::Expert)?;
    Ok(Episode {
        id,
        setting,
        house: house_ref,
        start: pose,
        demand: demand.text.clone(),
        satisfying_types: demand.objects.clone(),
        targets: targets
            .iter()
            .map(|&t| house.objects[t].id.clone())
            .collect(),
        expert_actions: plan.actions,
        shortest_path_m: plan.path_m,
    })
}

/// Counts of skipped draws by reason, for reports.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SkipCounts(pub BTreeMap<String, usize>);

impl SkipCounts {
    /// Counts one skip.
    pub fn add(&mut self, s: Skip) {
        let name = match s {
            Skip::NoDemandInHouse => "no demand satisfiable in the house".to_owned(),
            Skip::NoStart => "no start position".to_owned(),
            Skip::Expert(NoPlan::BadStart) => "start not on free floor".to_owned(),
            Skip::Expert(NoPlan::NoReachableTarget) => {
                "no satisfying object reachable within 1.5 m".to_owned()
            }
            Skip::Expert(NoPlan::NeverVisible) => {
                "satisfying objects never in view within 1.5 m".to_owned()
            }
            Skip::Expert(NoPlan::TooFar) => "nearest goal beyond the step limit".to_owned(),
        };
        *self.0.entry(name).or_insert(0) += 1;
    }

    /// Total skips.
    pub fn total(&self) -> usize {
        self.0.values().sum()
    }
}
