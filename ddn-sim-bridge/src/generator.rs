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

use std::collections::HashMap;

use ddn_dataset::ObjectType;
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::house::{AGENT_RADIUS_M, Hole, HoleKind, House, Object, Room, RoomType, Support, Wall};
use crate::tables::{AssetSplit, Tables};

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

    fn asset_split(self) -> AssetSplit {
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
    /// Smallest grid cell, metres.
    pub min_cell_m: f32,
    /// Largest grid cell, metres.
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
    fn check(&self) -> Result<()> {
        let bad = |m: &str| Err(SimError::Config(m.to_owned()));
        if self.min_rooms == 0 || self.min_rooms > self.max_rooms || self.max_rooms > 10 {
            return bad("rooms must satisfy 1 <= min_rooms <= max_rooms <= 10");
        }
        if !(1.0..=4.0).contains(&self.min_cell_m) || self.max_cell_m < self.min_cell_m {
            return bad("cell sizes must satisfy 1 <= min_cell_m <= max_cell_m");
        }
        if self.door_width_m + 0.2 > self.min_cell_m {
            return bad("door_width_m must leave 0.1 m of wall on each side of a cell");
        }
        Ok(())
    }
}

/// A rectangle of grid cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    x: i32,
    z: i32,
    w: i32,
    h: i32,
}

impl Rect {
    fn overlaps(&self, o: &Rect) -> bool {
        self.x < o.x + o.w && o.x < self.x + self.w && self.z < o.z + o.h && o.z < self.z + self.h
    }
    fn cells(&self) -> impl Iterator<Item = (i32, i32)> + '_ {
        (self.z..self.z + self.h).flat_map(move |z| (self.x..self.x + self.w).map(move |x| (x, z)))
    }
}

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

/// The point a fraction `u` of the way from `p` to `q`.
fn along(p: [f32; 2], q: [f32; 2], u: f32) -> [f32; 2] {
    [p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])]
}

fn snap05(m: f32) -> f32 {
    (m * 20.0).round() / 20.0
}

fn sample_room_count(rng: &mut impl Rng, cfg: &GeneratorConfig) -> usize {
    // ProcTHOR-10K skews towards small houses; these weights give a mean of about 4.6 rooms.
    const W: [f32; 10] = [0.10, 0.14, 0.14, 0.13, 0.12, 0.10, 0.08, 0.07, 0.06, 0.06];
    let lo = cfg.min_rooms;
    let hi = cfg.max_rooms;
    let total: f32 = W[lo - 1..hi].iter().sum();
    let mut x = rng.random_range(0.0..total);
    for (k, w) in W.iter().enumerate().take(hi).skip(lo - 1) {
        if x < *w {
            return k + 1;
        }
        x -= w;
    }
    hi
}

/// Room types in attachment order and their parents.
fn room_plan(n: usize, rng: &mut impl Rng) -> Vec<(RoomType, Option<usize>)> {
    use RoomType::*;
    if n == 1 {
        let t = [LivingRoom, Kitchen, Bedroom][rng.random_range(0..3)];
        return vec![(t, None)];
    }
    let mut plan = vec![(LivingRoom, None), (Kitchen, Some(0))];
    let mut bedrooms = Vec::new();
    while plan.len() < n {
        let k = plan.len();
        // Alternate bedrooms and bathrooms; a bathroom opens onto a bedroom or the hall.
        let want_bath =
            k >= 3 && plan.iter().filter(|p| p.0 == Bathroom).count() * 2 < bedrooms.len() + 1;
        if want_bath {
            let parent = if !bedrooms.is_empty() && rng.random_bool(0.6) {
                bedrooms[rng.random_range(0..bedrooms.len())]
            } else {
                0
            };
            plan.push((Bathroom, Some(parent)));
        } else {
            let parent = if !bedrooms.is_empty() && rng.random_bool(0.25) {
                bedrooms[rng.random_range(0..bedrooms.len())]
            } else {
                0
            };
            bedrooms.push(k);
            plan.push((Bedroom, Some(parent)));
        }
    }
    plan
}

fn room_shape(t: RoomType, n: usize, rng: &mut impl Rng) -> (i32, i32) {
    use RoomType::*;
    let pick = |rng: &mut dyn FnMut() -> usize, opts: &[(i32, i32)]| opts[rng() % opts.len()];
    let mut r = || rng.random_range(0..1000usize);
    match (t, n) {
        (_, 1) => pick(&mut r, &[(2, 2), (2, 3), (3, 2), (3, 3)]),
        (LivingRoom, _) => pick(&mut r, &[(2, 2), (2, 3), (3, 2), (3, 3), (2, 2)]),
        (Kitchen, _) => pick(&mut r, &[(1, 2), (2, 1), (2, 2), (2, 2)]),
        (Bedroom, _) => pick(&mut r, &[(1, 2), (2, 1), (2, 2), (2, 2)]),
        (Bathroom, _) => pick(&mut r, &[(1, 1), (1, 1), (1, 2), (2, 1)]),
    }
}

/// Places the rooms; returns types, rectangles and the parent of each room.
fn layout(n: usize, rng: &mut impl Rng) -> (Vec<RoomType>, Vec<Rect>, Vec<Option<usize>>) {
    let plan = room_plan(n, rng);
    let mut types = Vec::new();
    let mut rects: Vec<Rect> = Vec::new();
    let mut parents = Vec::new();
    for (t, parent) in plan {
        let (w, h) = room_shape(t, n, rng);
        let Some(p) = parent else {
            types.push(t);
            rects.push(Rect { x: 0, z: 0, w, h });
            parents.push(None);
            continue;
        };
        // Try the planned parent, then any room; full size, then 1×1.
        let mut placed = None;
        'outer: for (w, h) in [(w, h), (h, w), (1, 1)] {
            let mut order: Vec<usize> = vec![p];
            order.extend((0..rects.len()).filter(|&i| i != p));
            for q in order {
                let cands = attachments(&rects[q], w, h, &rects);
                if !cands.is_empty() {
                    placed = Some((q, cands[rng.random_range(0..cands.len())]));
                    break 'outer;
                }
            }
        }
        if let Some((q, r)) = placed {
            types.push(t);
            rects.push(r);
            parents.push(Some(q));
        }
    }
    (types, rects, parents)
}

/// Rectangles of size w×h that share at least one cell edge with `parent` and overlap
/// nothing placed.
fn attachments(parent: &Rect, w: i32, h: i32, placed: &[Rect]) -> Vec<Rect> {
    let mut out = Vec::new();
    let p = parent;
    // Left and right of the parent, sliding along z; above and below, sliding along x.
    for z in p.z - h + 1..p.z + p.h {
        out.push(Rect {
            x: p.x - w,
            z,
            w,
            h,
        });
        out.push(Rect {
            x: p.x + p.w,
            z,
            w,
            h,
        });
    }
    for x in p.x - w + 1..p.x + p.w {
        out.push(Rect {
            x,
            z: p.z - h,
            w,
            h,
        });
        out.push(Rect {
            x,
            z: p.z + p.h,
            w,
            h,
        });
    }
    out.retain(|r| !placed.iter().any(|o| o.overlaps(r)));
    out
}

/// An axis-aligned footprint in metres: (min x, min z, max x, max z).
type Aabb = [f32; 4];

fn aabb_overlap(a: &Aabb, b: &Aabb, margin: f32) -> bool {
    a[0] < b[2] + margin && b[0] < a[2] + margin && a[1] < b[3] + margin && b[1] < a[3] + margin
}

/// Where an object stands and how big it is.
struct Geometry {
    center: [f32; 3],
    size: [f32; 3],
    yaw_deg: f32,
}

struct Door {
    room: usize,
    /// Centre of the opening and the inward normal of `room`.
    at: [f32; 2],
    normal: [f32; 2],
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

/// Which way an object is pushed against a wall.
#[derive(Clone, Copy)]
enum Side {
    MinX,
    MaxX,
    MinZ,
    MaxZ,
}

impl<'a> Builder<'a> {
    fn rect_m(&self, r: &Rect) -> [f32; 4] {
        let c = self.cell;
        [
            r.x as f32 * c,
            r.z as f32 * c,
            (r.x + r.w) as f32 * c,
            (r.z + r.h) as f32 * c,
        ]
    }

    fn room_of_cell(&self, x: i32, z: i32) -> Option<usize> {
        self.rects
            .iter()
            .position(|r| r.cells().any(|c| c == (x, z)))
    }

    /// Walls on every cell edge between two rooms or a room and the outside, doors on one
    /// edge of each attachment, windows on exterior edges.
    fn walls(&mut self, types: &[RoomType], parents: &[Option<usize>], rng: &mut impl Rng) {
        let c = self.cell;
        let open_plan: Vec<bool> = (0..types.len())
            .map(|i| {
                parents[i].is_some_and(|p| {
                    let pair = (types[i], types[p]);
                    matches!(
                        pair,
                        (RoomType::Kitchen, RoomType::LivingRoom)
                            | (RoomType::LivingRoom, RoomType::Kitchen)
                    ) && rng.random_bool(f64::from(self.cfg.open_plan))
                })
            })
            .collect();
        // Unit edges: (cell a, room a, room b or None, edge endpoints, inward normal of a).
        struct Edge {
            a: usize,
            b: Option<usize>,
            p: [f32; 2],
            q: [f32; 2],
            n: [f32; 2],
        }
        let mut edges = Vec::new();
        for (i, r) in self.rects.iter().enumerate() {
            for (x, z) in r.cells() {
                let (x0, z0, x1, z1) = (
                    x as f32 * c,
                    z as f32 * c,
                    (x + 1) as f32 * c,
                    (z + 1) as f32 * c,
                );
                let sides = [
                    ((x - 1, z), [x0, z0], [x0, z1], [1.0, 0.0]),
                    ((x + 1, z), [x1, z0], [x1, z1], [-1.0, 0.0]),
                    ((x, z - 1), [x0, z0], [x1, z0], [0.0, 1.0]),
                    ((x, z + 1), [x0, z1], [x1, z1], [0.0, -1.0]),
                ];
                for (nb, p, q, n) in sides {
                    let other = self.room_of_cell(nb.0, nb.1);
                    if other == Some(i) {
                        continue;
                    }
                    // Each shared edge once: from the lower-indexed room.
                    if other.is_some_and(|o| o < i) {
                        continue;
                    }
                    edges.push(Edge {
                        a: i,
                        b: other,
                        p,
                        q,
                        n,
                    });
                }
            }
        }
        // One door per attachment (unless open plan), on a random shared edge.
        let mut door_edge: HashMap<usize, usize> = HashMap::new();
        for (i, parent) in parents.iter().enumerate() {
            let Some(p) = *parent else { continue };
            if open_plan[i] {
                continue;
            }
            let shared: Vec<usize> = edges
                .iter()
                .enumerate()
                .filter(|(_, e)| (e.a == i && e.b == Some(p)) || (e.a == p && e.b == Some(i)))
                .map(|(k, _)| k)
                .collect();
            if !shared.is_empty() {
                door_edge.insert(shared[rng.random_range(0..shared.len())], i);
            }
        }
        let tables = Tables::get();
        for (k, e) in edges.iter().enumerate() {
            let open = e.b.is_some_and(|b| {
                (parents[e.a] == Some(b) && open_plan[e.a])
                    || (parents[b] == Some(e.a) && open_plan[b])
            });
            if open {
                continue;
            }
            let mut holes = Vec::new();
            let len = c;
            if door_edge.contains_key(&k) {
                let w = self.cfg.door_width_m;
                let t0 = snap05((len - w) / 2.0);
                holes.push(Hole {
                    t0,
                    t1: t0 + w,
                    y0: 0.0,
                    y1: self.cfg.door_height_m,
                    kind: HoleKind::Door,
                });
                let at = along(e.p, e.q, (t0 + w / 2.0) / len); // the opening's centre
                self.doors.push(Door {
                    room: e.a,
                    at,
                    normal: e.n,
                });
                if let Some(b) = e.b {
                    self.doors.push(Door {
                        room: b,
                        at,
                        normal: [-e.n[0], -e.n[1]],
                    });
                }
                let t = if rng.random_bool(0.5) {
                    ObjectType::Doorway
                } else {
                    ObjectType::Doorframe
                };
                let asset = self.pick_asset(t, rng);
                let yaw = if e.n[0] != 0.0 { 90.0 } else { 0.0 };
                self.add(
                    t,
                    e.a,
                    asset.as_ref().map(|a| a.0.clone()),
                    Geometry {
                        center: [at[0], self.cfg.door_height_m / 2.0, at[1]],
                        size: [w + 0.1, self.cfg.door_height_m + 0.05, 0.1],
                        yaw_deg: yaw,
                    },
                    None,
                    Support::Structure,
                );
            } else if e.b.is_none() {
                let p = if types[e.a] == RoomType::Bathroom {
                    self.cfg.window / 2.0
                } else {
                    self.cfg.window
                };
                if rng.random_bool(f64::from(p)) {
                    let w = snap05(rng.random_range(0.8..(len - 0.5).min(1.4)));
                    let t0 = snap05((len - w) / 2.0);
                    let (y0, y1) = (0.9, 2.1);
                    holes.push(Hole {
                        t0,
                        t1: t0 + w,
                        y0,
                        y1,
                        kind: HoleKind::Window,
                    });
                    let at = along(e.p, e.q, (t0 + w / 2.0) / len); // the opening's centre
                    let yaw = if e.n[0] != 0.0 { 90.0 } else { 0.0 };
                    let asset = tables.nth_asset(ObjectType::Window, rng.random_range(0..1000));
                    self.add(
                        ObjectType::Window,
                        e.a,
                        asset.map(|a| a.id.clone()),
                        Geometry {
                            center: [at[0], (y0 + y1) / 2.0, at[1]],
                            size: [w, y1 - y0, 0.06],
                            yaw_deg: yaw,
                        },
                        None,
                        Support::Structure,
                    );
                    // Blinds over a window, as often as ProcTHOR puts them in this room type.
                    let f = tables.placement(ObjectType::Blinds).in_room(types[e.a]);
                    if f > 0 && rng.random_bool(if f == 2 { 0.5 } else { 0.25 }) {
                        let n = e.n;
                        let asset = tables
                            .nth_asset(ObjectType::Blinds, 0)
                            .map(|a| a.id.clone());
                        let g = Geometry {
                            center: [at[0] + n[0] * 0.06, 1.75, at[1] + n[1] * 0.06],
                            size: [w + 0.1, 0.7, 0.05],
                            yaw_deg: yaw,
                        };
                        self.add(ObjectType::Blinds, e.a, asset, g, None, Support::Wall);
                    }
                }
            }
            let id = format!(
                "wall|{}|{:.2}|{:.2}|{:.2}|{:.2}",
                e.a, e.p[0], e.p[1], e.q[0], e.q[1]
            );
            self.house.walls.push(Wall {
                id,
                a: e.p,
                b: e.q,
                height: self.cfg.ceiling_m,
                holes,
            });
        }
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

    fn furnish(&mut self, room: usize, rng: &mut impl Rng) {
        let rt = self.house.rooms[room].room_type;
        let bounds = self.rect_m(&self.rects[room]);
        let tables = Tables::get();
        let mut placed: Vec<Aabb> = Vec::new();
        // Keep the area in front of each door free.
        for d in self.doors.iter().filter(|d| d.room == room) {
            let c = [d.at[0] + d.normal[0] * 0.45, d.at[1] + d.normal[1] * 0.45];
            placed.push([c[0] - 0.55, c[1] - 0.55, c[0] + 0.55, c[1] + 0.55]);
        }
        let reserved = placed.len();
        let mut floor_plan: Vec<(ObjectType, u32)> = Vec::new();
        // Anchors first (they need the most room), then ProcTHOR's room statistics.
        let anchors: &[(ObjectType, f64)] = match rt {
            RoomType::Kitchen => &[
                (ObjectType::CounterTop, 1.0),
                (ObjectType::Fridge, 0.95),
                (ObjectType::DiningTable, 0.45),
            ],
            RoomType::LivingRoom => &[
                (ObjectType::Sofa, 0.85),
                (ObjectType::TVStand, 0.7),
                (ObjectType::DiningTable, 0.55),
            ],
            RoomType::Bedroom => &[
                (ObjectType::Bed, 0.97),
                (ObjectType::Dresser, 0.75),
                (ObjectType::Desk, 0.5),
            ],
            RoomType::Bathroom => &[(ObjectType::Toilet, 0.97), (ObjectType::Sink, 0.95)],
        };
        for (t, p) in anchors {
            if rng.random_bool(*p) {
                floor_plan.push((*t, 1));
            }
        }
        for t in ObjectType::ALL {
            let pl = tables.placement(t);
            if !pl.floor || pl.structure || anchors.iter().any(|a| a.0 == t) {
                continue;
            }
            if t == ObjectType::Chair || t == ObjectType::Sink {
                continue; // chairs go with tables and desks; sinks are anchors or on counters
            }
            let f = pl.in_room(rt);
            let p = match f {
                2 => 0.5,
                1 => 0.18,
                _ => continue,
            };
            if rng.random_bool(p) {
                let n = if pl.multiple && rng.random_bool(0.3) {
                    2
                } else {
                    1
                };
                floor_plan.push((t, n));
            }
        }
        let first_small = floor_plan.len().min(anchors.len());
        for (k, (t, n)) in floor_plan.into_iter().enumerate() {
            for _ in 0..n {
                let tries = if k < first_small { 40 } else { 12 };
                if let Some(i) =
                    self.place_floor(room, t, bounds, &mut placed, reserved, tries, rng)
                {
                    self.decorate(i, rng);
                    if matches!(t, ObjectType::DiningTable | ObjectType::Desk) {
                        self.chairs_around(i, room, bounds, &mut placed, reserved, rng);
                    }
                }
            }
        }
        self.wall_objects(room, rt, bounds, rng);
    }

    /// Places a floor object; returns its index.
    #[allow(clippy::too_many_arguments)]
    fn place_floor(
        &mut self,
        room: usize,
        t: ObjectType,
        b: [f32; 4],
        placed: &mut Vec<Aabb>,
        reserved: usize,
        tries: usize,
        rng: &mut impl Rng,
    ) -> Option<usize> {
        let tables = Tables::get();
        let pl = *tables.placement(t);
        let (asset, mut size) = self.pick_asset(t, rng)?;
        if t == ObjectType::CounterTop {
            // Counters run along a wall. ProcTHOR's counter assets are whole kitchen islands
            // and L-shapes; use a straight run of 1.2–2.4 m, 0.65 m deep, 0.92 m high.
            size = [
                snap05(
                    rng.random_range(1.2..2.4f32)
                        .min(b[2] - b[0] - 0.4)
                        .min(b[3] - b[1] - 0.4)
                        .max(0.8),
                ),
                0.92,
                0.65,
            ];
        }
        let modes: Vec<u8> = [(pl.edge, 0u8), (pl.corner, 1), (pl.middle, 2)]
            .iter()
            .filter(|(f, _)| *f == Some(true))
            .map(|(_, m)| *m)
            .collect();
        for _ in 0..tries {
            let mode = if modes.is_empty() {
                0
            } else {
                modes[rng.random_range(0..modes.len())]
            };
            let side = [Side::MinX, Side::MaxX, Side::MinZ, Side::MaxZ][rng.random_range(0..4)];
            // yaw: the object's front (+z local) faces into the room.
            let (yaw, sx, sz) = match side {
                Side::MinZ => (0.0, size[0], size[2]),
                Side::MaxZ => (180.0, size[0], size[2]),
                Side::MinX => (90.0, size[2], size[0]),
                Side::MaxX => (270.0, size[2], size[0]),
            };
            let (w, d) = (b[2] - b[0], b[3] - b[1]);
            if sx > w - 0.1 || sz > d - 0.1 {
                continue;
            }
            let gap = 0.02;
            let along = |lo: f32, hi: f32, s: f32, rng: &mut dyn FnMut(f32, f32) -> f32| {
                rng(lo + s / 2.0 + gap, hi - s / 2.0 - gap)
            };
            let mut u = |a: f32, bb: f32| {
                if a < bb {
                    rng.random_range(a..bb)
                } else {
                    (a + bb) / 2.0
                }
            };
            let (cx, cz) = match (mode, side) {
                (2, _) => (
                    along(b[0] + 0.6, b[2] - 0.6, sx, &mut u),
                    along(b[1] + 0.6, b[3] - 0.6, sz, &mut u),
                ),
                (1, s) => {
                    let left = u(0.0, 1.0) < 0.5;
                    match s {
                        Side::MinZ | Side::MaxZ => (
                            if left {
                                b[0] + sx / 2.0 + gap
                            } else {
                                b[2] - sx / 2.0 - gap
                            },
                            if matches!(s, Side::MinZ) {
                                b[1] + sz / 2.0 + gap
                            } else {
                                b[3] - sz / 2.0 - gap
                            },
                        ),
                        Side::MinX | Side::MaxX => (
                            if matches!(s, Side::MinX) {
                                b[0] + sx / 2.0 + gap
                            } else {
                                b[2] - sx / 2.0 - gap
                            },
                            if left {
                                b[1] + sz / 2.0 + gap
                            } else {
                                b[3] - sz / 2.0 - gap
                            },
                        ),
                    }
                }
                (_, Side::MinZ) => (along(b[0], b[2], sx, &mut u), b[1] + sz / 2.0 + gap),
                (_, Side::MaxZ) => (along(b[0], b[2], sx, &mut u), b[3] - sz / 2.0 - gap),
                (_, Side::MinX) => (b[0] + sx / 2.0 + gap, along(b[1], b[3], sz, &mut u)),
                (_, Side::MaxX) => (b[2] - sx / 2.0 - gap, along(b[1], b[3], sz, &mut u)),
            };
            let fp = [cx - sx / 2.0, cz - sz / 2.0, cx + sx / 2.0, cz + sz / 2.0];
            if placed.iter().any(|p| aabb_overlap(p, &fp, 0.05)) {
                continue;
            }
            if !reserve(b, placed, fp, reserved) {
                continue;
            }
            let g = Geometry {
                center: [cx, size[1] / 2.0, cz],
                size,
                yaw_deg: yaw,
            };
            return Some(self.add(t, room, Some(asset.clone()), g, None, Support::Floor));
        }
        None
    }

    fn chairs_around(
        &mut self,
        table: usize,
        room: usize,
        b: [f32; 4],
        placed: &mut Vec<Aabb>,
        reserved: usize,
        rng: &mut impl Rng,
    ) {
        let t = self.house.objects[table].clone();
        let fp = t.footprint();
        let (hx, hz) = if (t.yaw_deg / 90.0).round() as i32 % 2 == 0 {
            (fp.half[0], fp.half[1])
        } else {
            (fp.half[1], fp.half[0])
        };
        let want = if t.object_type == ObjectType::Desk {
            1
        } else {
            rng.random_range(2..=4)
        };
        let mut sides = vec![
            (0.0f32, -1.0f32, 0.0),
            (0.0, 1.0, 180.0),
            (-1.0, 0.0, 90.0),
            (1.0, 0.0, 270.0),
        ];
        if t.object_type == ObjectType::Desk {
            // The chair goes on the desk's front side.
            let (s, c) = t.yaw_deg.to_radians().sin_cos();
            sides = vec![(s, c, t.yaw_deg + 180.0)];
        }
        let mut n = 0;
        for (dx, dz, yaw) in sides {
            if n >= want {
                break;
            }
            let Some((asset, size)) = self.pick_asset(ObjectType::Chair, rng) else {
                return;
            };
            let off = 0.5f32.max(size[2] / 2.0 + 0.05);
            let cx = t.center[0] + dx * (hx + off - 0.15);
            let cz = t.center[2] + dz * (hz + off - 0.15);
            let (sx, sz) = if dx != 0.0 {
                (size[2], size[0])
            } else {
                (size[0], size[2])
            };
            let cfp = [cx - sx / 2.0, cz - sz / 2.0, cx + sx / 2.0, cz + sz / 2.0];
            let inside = cfp[0] > b[0] + 0.02
                && cfp[1] > b[1] + 0.02
                && cfp[2] < b[2] - 0.02
                && cfp[3] < b[3] - 0.02;
            // Chairs tuck under the table edge: test overlap against everything but it.
            let table_fp = [
                t.center[0] - hx,
                t.center[2] - hz,
                t.center[0] + hx,
                t.center[2] + hz,
            ];
            let clash = placed
                .iter()
                .any(|p| *p != table_fp && aabb_overlap(p, &cfp, 0.02));
            if !inside || clash {
                continue;
            }
            if !reserve(b, placed, cfp, reserved) {
                continue;
            }
            let g = Geometry {
                center: [cx, size[1] / 2.0, cz],
                size,
                yaw_deg: yaw.rem_euclid(360.0),
            };
            self.add(
                ObjectType::Chair,
                room,
                Some(asset),
                g,
                None,
                Support::Floor,
            );
            n += 1;
        }
    }

    /// Puts small objects on a receptacle, with ProcTHOR's probabilities.
    fn decorate(&mut self, parent: usize, rng: &mut impl Rng) {
        let tables = Tables::get();
        let p = self.house.objects[parent].clone();
        let room = p.room.unwrap_or(0);
        let rt = self.house.rooms[room].room_type;
        let mut children: Vec<(ObjectType, f32)> = tables.children_of(p.object_type).to_vec();
        // Tables that ProcTHOR's receptacle list misses.
        match p.object_type {
            ObjectType::TVStand => children.push((ObjectType::Television, 0.85 / self.cfg.clutter)),
            ObjectType::Dresser => children.push((ObjectType::Television, 0.15 / self.cfg.clutter)),
            ObjectType::CounterTop if rt == RoomType::Kitchen => {
                children.retain(|c| c.0 != ObjectType::Sink);
                children.insert(0, (ObjectType::Sink, 1.0 / self.cfg.clutter));
            }
            _ => {}
        }
        let surface_frac = match p.object_type {
            ObjectType::Sofa | ObjectType::ArmChair | ObjectType::Chair => 0.45,
            ObjectType::Bed => 0.5,
            ObjectType::Toilet => 0.55,
            ObjectType::Fridge => 0.4,
            _ => 1.0,
        };
        let top = p.center[1] - p.size[1] / 2.0 + p.size[1] * surface_frac;
        let fp = p.footprint();
        let mut used: Vec<[f32; 4]> = Vec::new();
        for (t, prob) in children {
            let pl = tables.placement(t);
            let any_room = pl.rooms.iter().all(|f| f.unwrap_or(0) == 0);
            if !any_room && pl.in_room(rt) == 0 && t != ObjectType::Sink {
                continue;
            }
            if !rng.random_bool(f64::from((prob * self.cfg.clutter).clamp(0.0, 1.0))) {
                continue;
            }
            let Some((asset, size)) = self.pick_asset(t, rng) else {
                continue;
            };
            // Local placement on the top face, away from the edges.
            let (hx, hz) = (
                fp.half[0] - size[0] / 2.0 - 0.02,
                fp.half[1] - size[2] / 2.0 - 0.02,
            );
            if hx < 0.0 || hz < 0.0 {
                continue;
            }
            let mut done = false;
            for _ in 0..6 {
                let lx = rng.random_range(-hx..=hx);
                // Sinks and TVs sit at the back half, like in ProcTHOR's kitchens and stands.
                let lz = if matches!(t, ObjectType::Television | ObjectType::Faucet) {
                    -hz * 0.6
                } else {
                    rng.random_range(-hz..=hz)
                };
                let r = [
                    lx - size[0] / 2.0,
                    lz - size[2] / 2.0,
                    lx + size[0] / 2.0,
                    lz + size[2] / 2.0,
                ];
                if used.iter().any(|u| aabb_overlap(u, &r, 0.01)) {
                    continue;
                }
                used.push(r);
                let (ax, az) = fp.axes();
                let wx = p.center[0] + lx * ax[0] + lz * az[0];
                let wz = p.center[2] + lx * ax[1] + lz * az[1];
                let cy = if t == ObjectType::Sink {
                    top - size[1] / 2.0 + 0.02
                } else {
                    top + size[1] / 2.0
                };
                let g = Geometry {
                    center: [wx, cy, wz],
                    size,
                    yaw_deg: p.yaw_deg,
                };
                self.add(t, room, Some(asset.clone()), g, Some(parent), Support::On);
                done = true;
                break;
            }
            if done && t == ObjectType::Sink {
                let sink = self.house.objects.len() - 1;
                self.decorate(sink, rng);
            }
        }
    }

    fn wall_objects(&mut self, room: usize, rt: RoomType, b: [f32; 4], rng: &mut impl Rng) {
        let tables = Tables::get();
        let mut list: Vec<(ObjectType, f32, f32)> = Vec::new(); // type, height of centre, probability
        list.push((ObjectType::LightSwitch, 1.25, 0.9));
        match rt {
            RoomType::Bathroom => {
                list.push((ObjectType::ShowerHead, 1.95, 0.85));
                list.push((ObjectType::TowelHolder, 1.2, 0.8));
                list.push((ObjectType::HandTowelHolder, 1.0, 0.7));
                list.push((ObjectType::ToiletPaperHanger, 0.65, 0.75));
            }
            _ => {
                for _ in 0..rng.random_range(1..=3) {
                    list.push((ObjectType::Painting, 1.55, 0.85));
                }
            }
        }
        for (t, y, p) in list {
            if !rng.random_bool(f64::from(p)) {
                continue;
            }
            let Some((asset, mut size)) = self.pick_asset(t, rng) else {
                continue;
            };
            size[2] = size[2].min(0.25);
            // A wall of the room that has no hole at the chosen spot and no object in front.
            // Light switches go 0.75 m beside a door of the room, as in real houses.
            let doors: Vec<([f32; 2], [f32; 2])> = self
                .doors
                .iter()
                .filter(|d| d.room == room)
                .map(|d| (d.at, d.normal))
                .collect();
            for attempt in 0..12 {
                let (cx, cz, yaw) = if t == ObjectType::LightSwitch && !doors.is_empty() {
                    let (at, n) = doors[attempt % doors.len()];
                    let tangent = [n[1], -n[0]];
                    let sgn = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                    let off = size[2] / 2.0 + 0.01;
                    let yaw = (n[0].atan2(n[1]).to_degrees()).rem_euclid(360.0);
                    (
                        at[0] + sgn * 0.75 * tangent[0] + n[0] * off,
                        at[1] + sgn * 0.75 * tangent[1] + n[1] * off,
                        yaw,
                    )
                } else {
                    match rng.random_range(0..4) {
                        0 => (
                            rng.random_range(b[0] + 0.4..b[2] - 0.4),
                            b[1] + size[2] / 2.0 + 0.01,
                            0.0,
                        ),
                        1 => (
                            rng.random_range(b[0] + 0.4..b[2] - 0.4),
                            b[3] - size[2] / 2.0 - 0.01,
                            180.0,
                        ),
                        2 => (
                            b[0] + size[2] / 2.0 + 0.01,
                            rng.random_range(b[1] + 0.4..b[3] - 0.4),
                            90.0,
                        ),
                        _ => (
                            b[2] - size[2] / 2.0 - 0.01,
                            rng.random_range(b[1] + 0.4..b[3] - 0.4),
                            270.0,
                        ),
                    }
                };
                let half = size[0] / 2.0 + 0.1;
                let in_door = self.doors.iter().any(|d| {
                    (d.at[0] - cx).abs() < half + self.cfg.door_width_m / 2.0 + 0.05
                        && (d.at[1] - cz).abs() < half + self.cfg.door_width_m / 2.0 + 0.05
                        && t != ObjectType::LightSwitch
                });
                let on_window = self.house.objects.iter().any(|o| {
                    o.object_type == ObjectType::Window
                        && (o.center[0] - cx).abs() < half + o.size[0] / 2.0
                        && (o.center[2] - cz).abs() < half + o.size[0] / 2.0
                });
                // Only on an actual wall piece (not an open-plan boundary, not a door hole).
                let off_wall = self.house.walls.iter().all(|w| {
                    w.blocking_segments().iter().all(|(a, bb)| {
                        crate::geometry::point_segment_distance([cx, cz], *a, *bb)
                            > size[2] / 2.0 + 0.05
                    })
                });
                // Tall floor furniture in front would hide it.
                let behind_furniture = self.house.objects.iter().any(|o| {
                    o.support == Support::Floor
                        && o.footprint().point_distance([cx, cz]) < 0.15
                        && o.y_range().1 > y - size[1] / 2.0
                });
                if in_door || on_window || off_wall || behind_furniture {
                    continue;
                }
                let g = Geometry {
                    center: [cx, y, cz],
                    size,
                    yaw_deg: yaw,
                };
                let holder = self.add(t, room, Some(asset.clone()), g, None, Support::Wall);
                match t {
                    ObjectType::ShowerHead => {
                        // A curtain in front of the shower head.
                        if let Some((ca, cs)) = self.pick_asset(ObjectType::ShowerCurtain, rng) {
                            let (s, c) = yaw.to_radians().sin_cos();
                            self.add(
                                ObjectType::ShowerCurtain,
                                room,
                                Some(ca),
                                Geometry {
                                    center: [cx + s * 0.75, 1.05, cz + c * 0.75],
                                    size: [cs[0].min(1.2), 1.9, 0.04],
                                    yaw_deg: yaw,
                                },
                                None,
                                Support::Wall,
                            );
                        }
                    }
                    _ if !tables.children_of(t).is_empty() => self.decorate(holder, rng),
                    _ => {}
                }
                break;
            }
        }
    }
}

/// Adds footprint `fp` to `placed` if the room stays walkable with it; reports whether it did.
fn reserve(b: [f32; 4], placed: &mut Vec<Aabb>, fp: Aabb, reserved: usize) -> bool {
    placed.push(fp);
    if walkable(b, placed, reserved) {
        true
    } else {
        placed.pop();
        false
    }
}

/// Whether the free floor of room `b`, at the agent's radius, stays connected: every door
/// zone (the first `reserved` boxes) reaches the largest free area. Checked on a 0.1 m grid.
fn walkable(b: [f32; 4], placed: &[Aabb], reserved: usize) -> bool {
    const STEP: f32 = 0.1;
    let r = AGENT_RADIUS_M + 0.03;
    let nx = ((b[2] - b[0]) / STEP) as usize;
    let nz = ((b[3] - b[1]) / STEP) as usize;
    if nx == 0 || nz == 0 {
        return false;
    }
    let mut free = vec![false; nx * nz];
    for j in 0..nz {
        for i in 0..nx {
            let x = b[0] + (i as f32 + 0.5) * STEP;
            let z = b[1] + (j as f32 + 0.5) * STEP;
            let in_room = x > b[0] + r && x < b[2] - r && z > b[1] + r && z < b[3] - r;
            let clear = placed[reserved..]
                .iter()
                .all(|p| x < p[0] - r || x > p[2] + r || z < p[1] - r || z > p[3] + r);
            free[j * nx + i] = in_room && clear;
        }
    }
    // Flood fill from every free cell; the largest component must hold all door zones
    // and at least a third of the free cells.
    let mut comp = vec![usize::MAX; nx * nz];
    let mut sizes = Vec::new();
    for s in 0..nx * nz {
        if !free[s] || comp[s] != usize::MAX {
            continue;
        }
        let id = sizes.len();
        let mut stack = vec![s];
        comp[s] = id;
        let mut size = 0;
        while let Some(c) = stack.pop() {
            size += 1;
            let (i, j) = (c % nx, c / nx);
            let mut push = |k: usize| {
                if free[k] && comp[k] == usize::MAX {
                    comp[k] = id;
                    stack.push(k);
                }
            };
            if i > 0 {
                push(c - 1)
            }
            if i + 1 < nx {
                push(c + 1)
            }
            if j > 0 {
                push(c - nx)
            }
            if j + 1 < nz {
                push(c + nx)
            }
        }
        sizes.push(size);
    }
    let Some((big, &big_size)) = sizes.iter().enumerate().max_by_key(|(_, s)| **s) else {
        return false;
    };
    let total: usize = sizes.iter().sum();
    if big_size * 3 < total {
        return false;
    }
    // Each door zone must touch the big component.
    placed[..reserved].iter().all(|z| {
        let i0 = (((z[0] - b[0]) / STEP).floor().max(0.0) as usize).min(nx - 1);
        let i1 = (((z[2] - b[0]) / STEP).ceil().max(0.0) as usize).min(nx - 1);
        let j0 = (((z[1] - b[1]) / STEP).floor().max(0.0) as usize).min(nz - 1);
        let j1 = (((z[3] - b[1]) / STEP).ceil().max(0.0) as usize).min(nz - 1);
        (j0..=j1).any(|j| (i0..=i1).any(|i| comp[j * nx + i] == big))
    })
}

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
