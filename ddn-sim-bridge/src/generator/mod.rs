//! A seeded procedural generator of ProcTHOR-like houses.
//!
//! The layout follows ProcTHOR's recipe at a coarser grain: 1–10 rectangular rooms
//! (kitchen, living room, bedrooms, bathrooms) on a grid of square cells 1.6–2.2 m wide,
//! each room attached to a parent room it opens onto; the union is a rectilinear outline.
//! Every attachment gets a door (or, between kitchen and living room, sometimes an
//! open-plan boundary without a wall); exterior walls get windows. Objects follow ProcTHOR's
//! own statistics, compiled into [`crate::tables`]: which types stand in which room type and
//! how often, on the floor (against a wall, in a corner or in the middle) or on a wall, what
//! stands on which receptacle with which probability, and every object's size is the extent of
//! a real ProcTHOR asset of its type, drawn from the asset split of the house's split.
//!
//! Deviations from ProcTHOR, by design: rooms are rectangles (ProcTHOR grows arbitrary
//! rectilinear rooms), and the object placer keeps a walkway from every door to the rest of
//! the room so that no generated room is cut off.

//!
//! The parts, in the order a house is built:
//! - `config`: [`GeneratorConfig`], the seed ranges of the three [`HouseSplit`]s;
//! - `layout`: how many rooms, their types, their rectangles of cells and their parents;
//! - `walls`: walls on every boundary, doors, open-plan boundaries, windows and blinds;
//! - `furniture`: floor objects against walls, in corners and in the middle, chairs around
//!   tables, each kept only if `walkway` says the room stays walkable;
//! - `receptacles`: small objects on furniture;
//! - `wall_objects`: switches, paintings and bathroom fittings on walls.

mod config;
mod furniture;
mod layout;
mod receptacles;
mod walkway;
mod wall_objects;
mod walls;

use std::collections::HashMap;

use ddn_dataset::ObjectType;
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use config::{GeneratorConfig, HouseSplit, SPLIT_SIZE};
use layout::{Rect, layout, sample_room_count};
use walls::Door;

use crate::error::Result;
use crate::house::{House, Object, Room, Support};
use crate::tables::Tables;

/// Generates house `seed` (its split is [`HouseSplit::of_seed`]; seeds outside the three
/// ranges use training assets).
///
/// ```
/// use ddn_sim_bridge::{GeneratorConfig, HouseSplit, generate_house};
/// let cfg = GeneratorConfig::default();
/// let a = generate_house(HouseSplit::Train.seed(7), &cfg)?;
/// let b = generate_house(HouseSplit::Train.seed(7), &cfg)?;
/// assert_eq!(a, b); // same seed, same house
/// assert!(!a.rooms.is_empty() && a.rooms.len() <= 10);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn generate_house(seed: u64, cfg: &GeneratorConfig) -> Result<House> {
    cfg.check()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0dd0_5eed_0000_0000);
    let split = HouseSplit::of_seed(seed).unwrap_or(HouseSplit::Train);
    let cell = snap05(rng.random_range(cfg.min_cell_m..=cfg.max_cell_m));
    let n = sample_room_count(&mut rng, cfg);
    let (types, rects, parents) = layout(n, &mut rng);
    let mut b = Builder {
        cfg,
        cell,
        split,
        house: House {
            name: format!("procthor-gen:{seed}"),
            rooms: Vec::new(),
            walls: Vec::new(),
            objects: Vec::new(),
            ceiling_m: cfg.ceiling_m,
        },
        rects: rects.clone(),
        doors: Vec::new(),
        counters: HashMap::new(),
    };
    for (i, (t, r)) in types.iter().zip(&rects).enumerate() {
        let [x0, z0, x1, z1] = b.rect_m(r);
        b.house.rooms.push(Room {
            id: format!("room|{i}"),
            room_type: *t,
            polygon: vec![[x0, z0], [x1, z0], [x1, z1], [x0, z1]],
        });
    }
    b.walls(&types, &parents, &mut rng);
    for i in 0..rects.len() {
        b.furnish(i, &mut rng);
    }
    b.house.validate()?;
    Ok(b.house)
}

fn snap05(m: f32) -> f32 {
    (m * 20.0).round() / 20.0
}

/// Where an object stands and how big it is.
struct Geometry {
    center: [f32; 3],
    size: [f32; 3],
    yaw_deg: f32,
}

struct Builder<'a> {
    cfg: &'a GeneratorConfig,
    cell: f32,
    split: HouseSplit,
    house: House,
    rects: Vec<Rect>,
    doors: Vec<Door>,
    counters: HashMap<(usize, ObjectType), usize>,
}

impl Builder<'_> {
    fn rect_m(&self, r: &Rect) -> [f32; 4] {
        let c = self.cell;
        [
            r.x as f32 * c,
            r.z as f32 * c,
            (r.x + r.w) as f32 * c,
            (r.z + r.h) as f32 * c,
        ]
    }

    /// Adds an object with the next id of its type in `room` (ProcTHOR's `Type|room|n`, or
    /// `Type|surface|room|n` for objects standing on another); returns its index.
    fn add(
        &mut self,
        t: ObjectType,
        room: usize,
        asset_id: Option<String>,
        g: Geometry,
        parent: Option<usize>,
        support: Support,
    ) -> usize {
        let id = self.next_id(t, room, support == Support::On);
        self.house.objects.push(Object {
            id,
            object_type: t,
            asset_id,
            center: g.center,
            size: g.size,
            yaw_deg: g.yaw_deg,
            room: Some(room),
            parent,
            support,
        });
        self.house.objects.len() - 1
    }

    fn next_id(&mut self, t: ObjectType, room: usize, surface: bool) -> String {
        let n = self.counters.entry((room, t)).or_insert(0);
        *n += 1;
        if surface {
            format!("{t}|surface|{room}|{n}")
        } else {
            format!("{t}|{room}|{n}")
        }
    }

    /// A random asset of `t` from the house's asset split (any split if it has none).
    fn pick_asset(&self, t: ObjectType, rng: &mut impl Rng) -> Option<(String, [f32; 3])> {
        let tables = Tables::get();
        let want = self.split.asset_split();
        let of_split: Vec<_> = tables.assets_of(t).filter(|a| a.split == want).collect();
        let pool: Vec<_> = if of_split.is_empty() {
            tables.assets_of(t).collect()
        } else {
            of_split
        };
        (!pool.is_empty()).then(|| {
            let a = pool[rng.random_range(0..pool.len())];
            (a.id.clone(), a.size)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn houses_are_valid_and_varied() {
        let cfg = GeneratorConfig::default();
        let mut rooms = std::collections::BTreeSet::new();
        for i in 0..40 {
            let h = generate_house(HouseSplit::Train.seed(i), &cfg).unwrap();
            h.validate().unwrap();
            rooms.insert(h.rooms.len());
            assert!(h.rooms.len() <= 10);
            for o in &h.objects {
                if let Some(p) = o.parent {
                    assert!(p < h.objects.len());
                }
            }
        }
        assert!(rooms.len() >= 5, "room counts {rooms:?}");
    }

    #[test]
    fn bad_config_is_an_error() {
        let cfg = GeneratorConfig {
            max_rooms: 11,
            ..GeneratorConfig::default()
        };
        assert!(generate_house(1, &cfg).is_err());
    }
}
