//! The generator's knobs and the three house splits (disjoint seed ranges).

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::limits::MAX_HEIGHT_M;
use crate::tables::AssetSplit;

/// Which houses an index refers to. The three splits are disjoint seed ranges.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HouseSplit {
    /// Training houses (the paper's seen houses): seeds 0 – 999,999.
    Train,
    /// Validation houses: seeds 1,000,000 – 1,999,999.
    Val,
    /// Test houses (the paper's unseen houses): seeds 2,000,000 – 2,999,999.
    Test,
}

/// Houses per split.
pub const SPLIT_SIZE: u64 = 1_000_000;

impl HouseSplit {
    /// The seed of the `i`-th house of the split.
    pub fn seed(self, i: u64) -> u64 {
        self.base() + (i % SPLIT_SIZE)
    }

    fn base(self) -> u64 {
        match self {
            HouseSplit::Train => 0,
            HouseSplit::Val => SPLIT_SIZE,
            HouseSplit::Test => 2 * SPLIT_SIZE,
        }
    }

    /// The split a seed belongs to, if any.
    pub fn of_seed(seed: u64) -> Option<HouseSplit> {
        match seed / SPLIT_SIZE {
            0 => Some(HouseSplit::Train),
            1 => Some(HouseSplit::Val),
            2 => Some(HouseSplit::Test),
            _ => None,
        }
    }

    pub(super) fn asset_split(self) -> AssetSplit {
        match self {
            HouseSplit::Train => AssetSplit::Train,
            HouseSplit::Val => AssetSplit::Val,
            HouseSplit::Test => AssetSplit::Test,
        }
    }
}

/// Knobs of the generator. [`GeneratorConfig::default`] is the one the benchmarks and the
/// fixed episode lists use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeneratorConfig {
    /// Fewest rooms.
    pub min_rooms: usize,
    /// Most rooms.
    pub max_rooms: usize,
    /// Smallest grid cell, metres (1.4 – 3).
    pub min_cell_m: f32,
    /// Largest grid cell, metres (`min_cell_m` – 3).
    pub max_cell_m: f32,
    /// Ceiling (and wall) height, metres.
    pub ceiling_m: f32,
    /// Door opening width, metres.
    pub door_width_m: f32,
    /// Door opening height, metres.
    pub door_height_m: f32,
    /// Probability that the kitchen–living-room boundary is open plan (no wall).
    pub open_plan: f32,
    /// Probability of a window on each exterior wall cell (bathrooms: half of it).
    pub window: f32,
    /// Scale of the receptacle probabilities (1.0: ProcTHOR's).
    pub clutter: f32,
}

impl Default for GeneratorConfig {
    fn default() -> Self {
        GeneratorConfig {
            min_rooms: 1,
            max_rooms: 10,
            min_cell_m: 1.6,
            max_cell_m: 2.2,
            ceiling_m: 2.7,
            door_width_m: 0.9,
            door_height_m: 2.1,
            open_plan: 0.3,
            window: 0.3,
            clutter: 1.45,
        }
    }
}

impl GeneratorConfig {
    /// Checks the knobs, each with its own message.
    pub(super) fn check(&self) -> Result<()> {
        let bad = |m: &str| Err(SimError::Config(m.to_owned()));
        if self.min_rooms == 0 || self.min_rooms > self.max_rooms || self.max_rooms > 10 {
            return bad("rooms must satisfy 1 <= min_rooms <= max_rooms <= 10");
        }
        // A cell of 1.4 m leaves a window of at least 0.8 m with 0.25 m of wall on each
        // side; 3 m keeps the widest possible layout (a row of 21 cells: a living room of 3
        // and nine rooms of 2) within the house extent of crate::limits (64 m).
        if !(MIN_CELL_M..=MAX_CELL_M).contains(&self.min_cell_m)
            || !(self.min_cell_m..=MAX_CELL_M).contains(&self.max_cell_m)
        {
            return bad("cell sizes must satisfy 1.4 <= min_cell_m <= max_cell_m <= 3");
        }
        if !(self.door_width_m > 0.0 && self.door_width_m + 0.2 <= self.min_cell_m) {
            return bad(
                "door_width_m must be positive and leave 0.1 m of wall on each side of a cell",
            );
        }
        if !(self.door_height_m > 0.0
            && self.door_height_m <= self.ceiling_m
            && self.ceiling_m <= MAX_HEIGHT_M)
        {
            return bad("heights must satisfy 0 < door_height_m <= ceiling_m <= 20");
        }
        if !(0.0..=1.0).contains(&self.open_plan) || !(0.0..=1.0).contains(&self.window) {
            return bad("open_plan and window are probabilities, within [0, 1]");
        }
        if !(self.clutter > 0.0 && self.clutter.is_finite()) {
            return bad("clutter must be a positive number");
        }
        Ok(())
    }
}

/// Smallest valid grid cell, metres.
const MIN_CELL_M: f32 = 1.4;
/// Largest valid grid cell, metres.
const MAX_CELL_M: f32 = 3.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint_seed_ranges() {
        assert_eq!(HouseSplit::Train.seed(5), 5);
        assert_eq!(
            HouseSplit::of_seed(HouseSplit::Val.seed(5)),
            Some(HouseSplit::Val)
        );
        assert_eq!(
            HouseSplit::of_seed(HouseSplit::Test.seed(999_999)),
            Some(HouseSplit::Test)
        );
        assert_eq!(HouseSplit::of_seed(3 * SPLIT_SIZE), None);
    }

    #[test]
    fn every_knob_is_checked() {
        let d = GeneratorConfig::default();
        assert!(d.check().is_ok());
        let bad = [
            GeneratorConfig {
                max_rooms: 11,
                ..d.clone()
            },
            GeneratorConfig {
                min_rooms: 0,
                ..d.clone()
            },
            GeneratorConfig {
                max_cell_m: f32::NAN,
                ..d.clone()
            },
            GeneratorConfig {
                max_cell_m: 1e6,
                ..d.clone()
            },
            GeneratorConfig {
                min_cell_m: 1.0,
                door_width_m: 0.5,
                ..d.clone()
            },
            GeneratorConfig {
                door_width_m: f32::NAN,
                ..d.clone()
            },
            GeneratorConfig {
                door_width_m: -1.0,
                ..d.clone()
            },
            GeneratorConfig {
                ceiling_m: 1e30,
                ..d.clone()
            },
            GeneratorConfig {
                door_height_m: 3.0,
                ..d.clone()
            },
            GeneratorConfig {
                open_plan: 2.0,
                ..d.clone()
            },
            GeneratorConfig {
                window: f32::NAN,
                ..d.clone()
            },
            GeneratorConfig {
                clutter: 0.0,
                ..d.clone()
            },
            GeneratorConfig {
                clutter: f32::INFINITY,
                ..d.clone()
            },
        ];
        for cfg in bad {
            assert!(
                matches!(cfg.check(), Err(SimError::Config(_))),
                "accepted {cfg:?}"
            );
        }
    }
}
