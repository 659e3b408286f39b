//! Facts about ProcTHOR's objects, as compact tables derived from ProcTHOR's databases by
//! `scripts/derive_procthor_tables.py` (asset extents, where each type is placed, what stands
//! on what). The tables are compiled in; the databases themselves are not part of ddn.

use std::collections::HashMap;
use std::sync::OnceLock;

use ddn_dataset::{NUM_OBJECT_TYPES, ObjectType};

use crate::house::RoomType;

const ASSETS_TSV: &str = include_str!("../data/assets.tsv");
const PLACEMENT_TSV: &str = include_str!("../data/placement.tsv");
const RECEPTACLES_TSV: &str = include_str!("../data/receptacles.tsv");

/// Which part of ProcTHOR's asset split an asset belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum AssetSplit {
    /// Training assets.
    Train,
    /// Validation assets.
    Val,
    /// Test assets.
    Test,
    /// No split recorded.
    Any,
}

/// One ProcTHOR asset: its id, type and full bounding-box extents at yaw 0.
#[derive(Clone, Debug, PartialEq)]
pub struct Asset {
    /// ProcTHOR's `assetId`, e.g. `Alarm_Clock_1`.
    pub id: String,
    /// Its object type.
    pub object_type: ObjectType,
    /// Full extents (x, y, z) in metres.
    pub size: [f32; 3],
    /// The asset split.
    pub split: AssetSplit,
}

/// Where ProcTHOR places a type (placement-annotations.json).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Placement {
    /// Frequency per room type (kitchen, living room, bedroom, bathroom): 0 never,
    /// 1 sometimes, 2 often; `None` for structure (doors, windows).
    pub rooms: [Option<u8>; 4],
    /// Placed in a corner.
    pub corner: Option<bool>,
    /// Placed in the middle of a room.
    pub middle: Option<bool>,
    /// Placed along an edge (against a wall).
    pub edge: Option<bool>,
    /// Stands on the floor.
    pub floor: bool,
    /// Hangs on a wall.
    pub wall: bool,
    /// Can be picked up (small objects, placed on receptacles).
    pub pickupable: bool,
    /// Part of the building (doors, windows).
    pub structure: bool,
    /// Several may stand in one room.
    pub multiple: bool,
}

impl Placement {
    /// The frequency of the type in `room` (0, 1 or 2).
    pub fn in_room(&self, room: RoomType) -> u8 {
        self.rooms[room.index()].unwrap_or(0)
    }
}

/// All tables, parsed once.
#[derive(Debug)]
pub struct Tables {
    assets: Vec<Asset>,
    by_id: HashMap<String, usize>,
    by_type: Vec<Vec<usize>>,
    typical: Vec<[f32; 3]>,
    placement: Vec<Placement>,
    on: Vec<Vec<(ObjectType, f32)>>,
}

fn rows(text: &'static str) -> impl Iterator<Item = Vec<&'static str>> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| l.split('\t').collect())
}

fn parse_type(s: &str) -> ObjectType {
    // The tables are generated from ProcTHOR's databases, whose 109 types are DDN's; a
    // mismatch is a defect of the build, caught by this crate's tests.
    ObjectType::parse(s).unwrap_or_else(|e| panic!("compiled-in ProcTHOR table: {e}"))
}

fn num(s: &str) -> f32 {
    s.parse()
        .unwrap_or_else(|_| panic!("compiled-in ProcTHOR table: bad number {s:?}"))
}

fn opt_bool(s: &str) -> Option<bool> {
    match s {
        "1" => Some(true),
        "0" => Some(false),
        _ => None,
    }
}

impl Tables {
    fn parse() -> Tables {
        let mut assets = Vec::new();
        for r in rows(ASSETS_TSV) {
            assets.push(Asset {
                id: r[0].to_owned(),
                object_type: parse_type(r[1]),
                size: [num(r[2]), num(r[3]), num(r[4])],
                split: match r.get(5).copied() {
                    Some("train") => AssetSplit::Train,
                    Some("val") => AssetSplit::Val,
                    Some("test") => AssetSplit::Test,
                    _ => AssetSplit::Any,
                },
            });
        }
        let by_id = assets
            .iter()
            .enumerate()
            .map(|(i, a)| (a.id.clone(), i))
            .collect();
        let mut by_type = vec![Vec::new(); NUM_OBJECT_TYPES];
        for (i, a) in assets.iter().enumerate() {
            by_type[a.object_type.index()].push(i);
        }
        // Typical size: the per-axis median over the type's assets.
        let typical = by_type
            .iter()
            .map(|ids| {
                let mut out = [0.3f32; 3];
                for (axis, o) in out.iter_mut().enumerate() {
                    let mut v: Vec<f32> = ids.iter().map(|&i| assets[i].size[axis]).collect();
                    if v.is_empty() {
                        continue;
                    }
                    v.sort_by(f32::total_cmp);
                    *o = v[v.len() / 2];
                }
                out
            })
            .collect();
        let mut placement = vec![Placement::default(); NUM_OBJECT_TYPES];
        for r in rows(PLACEMENT_TSV) {
            let t = parse_type(r[0]);
            let freq = |s: &str| s.parse::<u8>().ok();
            placement[t.index()] = Placement {
                rooms: [freq(r[1]), freq(r[2]), freq(r[3]), freq(r[4])],
                corner: opt_bool(r[5]),
                middle: opt_bool(r[6]),
                edge: opt_bool(r[7]),
                floor: opt_bool(r[8]) == Some(true),
                wall: opt_bool(r[9]) == Some(true),
                pickupable: opt_bool(r[10]) == Some(true),
                structure: opt_bool(r[11]) == Some(true),
                multiple: opt_bool(r[12]) == Some(true),
            };
        }
        let mut on = vec![Vec::new(); NUM_OBJECT_TYPES];
        for r in rows(RECEPTACLES_TSV) {
            on[parse_type(r[0]).index()].push((parse_type(r[1]), num(r[3])));
        }
        Tables {
            assets,
            by_id,
            by_type,
            typical,
            placement,
            on,
        }
    }

    /// The tables (parsed on first use).
    pub fn get() -> &'static Tables {
        static T: OnceLock<Tables> = OnceLock::new();
        T.get_or_init(Tables::parse)
    }

    /// The asset with ProcTHOR id `id`.
    pub fn asset(&self, id: &str) -> Option<&Asset> {
        self.by_id.get(id).map(|&i| &self.assets[i])
    }

    /// All assets of a type.
    pub fn assets_of(&self, t: ObjectType) -> impl Iterator<Item = &Asset> + '_ {
        self.by_type[t.index()].iter().map(|&i| &self.assets[i])
    }

    /// Number of assets of a type.
    pub fn asset_count(&self, t: ObjectType) -> usize {
        self.by_type[t.index()].len()
    }

    /// The `k`-th asset of a type (wrapping), if the type has any.
    pub fn nth_asset(&self, t: ObjectType, k: usize) -> Option<&Asset> {
        let ids = &self.by_type[t.index()];
        (!ids.is_empty()).then(|| &self.assets[ids[k % ids.len()]])
    }

    /// The per-axis median extents of a type's assets: the size used for an unknown asset.
    pub fn typical_size(&self, t: ObjectType) -> [f32; 3] {
        self.typical[t.index()]
    }

    /// Where a type is placed.
    pub fn placement(&self, t: ObjectType) -> &Placement {
        &self.placement[t.index()]
    }

    /// What stands on (or in) receptacle `t`, with the probability of each type appearing.
    pub fn children_of(&self, t: ObjectType) -> &[(ObjectType, f32)] {
        &self.on[t.index()]
    }

    /// Number of assets in the table.
    pub fn num_assets(&self) -> usize {
        self.assets.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_parse_and_cover_the_vocabulary() {
        let t = Tables::get();
        assert_eq!(t.num_assets(), 1653);
        for ty in ObjectType::ALL {
            assert!(t.asset_count(ty) > 0, "{ty} has no asset");
            let s = t.typical_size(ty);
            assert!(s.iter().all(|v| *v > 0.0), "{ty}: {s:?}");
        }
        let a = t.asset("Alarm_Clock_1").unwrap();
        assert_eq!(a.object_type, ObjectType::AlarmClock);
        assert!((a.size[1] - 0.217).abs() < 1e-6);
        assert!(t.placement(ObjectType::Painting).wall);
        assert!(t.placement(ObjectType::Fridge).floor);
        assert_eq!(
            t.placement(ObjectType::Fridge).in_room(RoomType::Kitchen),
            2
        );
        assert!(
            t.children_of(ObjectType::Bed)
                .iter()
                .any(|(c, p)| *c == ObjectType::Pillow && *p > 0.9)
        );
    }
}
