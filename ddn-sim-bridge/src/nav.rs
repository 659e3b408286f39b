//! Where the agent can stand and move: the 0.05 m lattice, collision-checked once per house.
//!
//! A lattice node is *free* when it lies on a floor and the agent's disk (radius 0.2 m)
//! touches no blocking wall part and no blocking object footprint. A MoveAhead from a free
//! node is allowed when the destination is free and the capsule's sweep — the segment
//! between the two centres, inflated by the radius — touches nothing: all or nothing, no
//! sliding (AI2-THOR's rule). The test is a symmetric function of the segment, so a move is
//! allowed exactly when its reverse is. Each node stores twelve bits, one per yaw, so a step
//! is a table lookup.

use std::collections::VecDeque;

use crate::action::{LATTICE_M, MOVE_DELTAS, Pose, YAWS};
use crate::error::Result;
use crate::geometry::{
    Obb, P2, point_in_polygon, point_segment_distance, segment_segment_distance,
};
use crate::house::{AGENT_RADIUS_M, House};

enum Obstacle {
    Segment(P2, P2),
    Box(Obb),
}

impl Obstacle {
    fn point_distance(&self, p: P2) -> f32 {
        match self {
            Obstacle::Segment(a, b) => point_segment_distance(p, *a, *b),
            Obstacle::Box(o) => o.point_distance(p),
        }
    }

    fn segment_distance(&self, a: P2, b: P2) -> f32 {
        match self {
            Obstacle::Segment(c, d) => segment_segment_distance(a, b, *c, *d),
            Obstacle::Box(o) => o.segment_distance(a, b),
        }
    }

    /// (min x, min z, max x, max z).
    fn aabb(&self) -> [f32; 4] {
        match self {
            Obstacle::Segment(a, b) => [
                a[0].min(b[0]),
                a[1].min(b[1]),
                a[0].max(b[0]),
                a[1].max(b[1]),
            ],
            Obstacle::Box(o) => {
                let r = o.bounding_radius();
                [
                    o.center[0] - r,
                    o.center[1] - r,
                    o.center[0] + r,
                    o.center[1] + r,
                ]
            }
        }
    }
}

/// The navigable lattice of one house.
#[derive(Clone, Debug)]
pub struct NavGrid {
    /// Lattice tick of column 0 / row 0.
    ox: i32,
    oz: i32,
    w: usize,
    h: usize,
    /// Bit `k` of a node: MoveAhead at yaw index `k` is allowed; bit 15: the node is free.
    bits: Vec<u16>,
}

const FREE: u16 = 1 << 15;
const BUCKET_M: f32 = 0.5;

impl NavGrid {
    /// Collision-checks every lattice node and move of `house`.
    ///
    /// The lattice is sized by the house, so a house outside [`crate::limits`] (which
    /// [`House::validate`] rejects) is not built: it gets an empty lattice with no free node,
    /// which callers already treat as "no free floor". [`NavGrid::try_build`] says why.
    pub fn build(house: &House) -> NavGrid {
        NavGrid::try_build(house).unwrap_or_else(|_| NavGrid {
            ox: 0,
            oz: 0,
            w: 1,
            h: 1,
            bits: vec![0],
        })
    }

    /// [`NavGrid::build`], or the error of [`House::check_limits`] for a house outside the
    /// limits (before anything is allocated).
    pub fn try_build(house: &House) -> Result<NavGrid> {
        house.check_limits()?;
        Ok(NavGrid::build_within_limits(house, true))
    }

    /// `shortcut`: skip the sweep test of moves whose ends are far from every obstacle (off
    /// only to check that it changes nothing).
    fn build_within_limits(house: &House, shortcut: bool) -> NavGrid {
        let r = AGENT_RADIUS_M;
        let mut obstacles: Vec<Obstacle> = Vec::new();
        for w in &house.walls {
            for (a, b) in w.blocking_segments() {
                obstacles.push(Obstacle::Segment(a, b));
            }
        }
        for o in house.objects.iter().filter(|o| o.blocks()) {
            obstacles.push(Obstacle::Box(o.footprint()));
        }
        let [x0, z0, x1, z1] = house.bounds();
        let ox = (x0 / LATTICE_M).floor() as i32;
        let oz = (z0 / LATTICE_M).floor() as i32;
        let w = ((x1 / LATTICE_M).ceil() as i32 - ox + 1).max(1) as usize;
        let h = ((z1 / LATTICE_M).ceil() as i32 - oz + 1).max(1) as usize;

        // Buckets of obstacles, each obstacle inflated by the radius plus one move.
        let bw = ((x1 - x0) / BUCKET_M).ceil() as usize + 1;
        let bh = ((z1 - z0) / BUCKET_M).ceil() as usize + 1;
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); bw * bh];
        let reach = r + 0.25 + 0.01;
        let bucket_of = |x: f32, z: f32| -> (usize, usize) {
            (
                (((x - x0) / BUCKET_M).floor().max(0.0) as usize).min(bw - 1),
                (((z - z0) / BUCKET_M).floor().max(0.0) as usize).min(bh - 1),
            )
        };
        for (i, ob) in obstacles.iter().enumerate() {
            let [ax, az, bx, bz] = ob.aabb();
            let (c0, r0) = bucket_of(ax - reach, az - reach);
            let (c1, r1) = bucket_of(bx + reach, bz + reach);
            for rr in r0..=r1 {
                for cc in c0..=c1 {
                    buckets[rr * bw + cc].push(i as u32);
                }
            }
        }

        let mut bits = vec![0u16; w * h];
        // Floors: mark nodes inside a room polygon, room by room over its bounding box.
        let mut on_floor = vec![false; w * h];
        // Each free node's distance to the nearest obstacle of its bucket.
        let mut clearance = vec![0.0f32; w * h];
        for room in &house.rooms {
            let (mut rx0, mut rz0, mut rx1, mut rz1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
            for p in &room.polygon {
                rx0 = rx0.min(p[0]);
                rz0 = rz0.min(p[1]);
                rx1 = rx1.max(p[0]);
                rz1 = rz1.max(p[1]);
            }
            let c0 = ((rx0 / LATTICE_M).floor() as i32 - ox).max(0) as usize;
            let c1 = (((rx1 / LATTICE_M).ceil() as i32 - ox).max(0) as usize).min(w - 1);
            let r0 = ((rz0 / LATTICE_M).floor() as i32 - oz).max(0) as usize;
            let r1 = (((rz1 / LATTICE_M).ceil() as i32 - oz).max(0) as usize).min(h - 1);
            for row in r0..=r1 {
                for col in c0..=c1 {
                    let p = [
                        (ox + col as i32) as f32 * LATTICE_M,
                        (oz + row as i32) as f32 * LATTICE_M,
                    ];
                    if point_in_polygon(p, &room.polygon) {
                        on_floor[row * w + col] = true;
                    }
                }
            }
        }
        // The agent's whole disk must be on a floor, not only its centre: probe the floor
        // lattice at the radius (0.2 m = 4 ticks along the axes; (3, 3) ticks ≈ 0.21 m on the
        // diagonals). Walls usually settle it; this catches floors without walls.
        const RIM: [(i32, i32); 8] = [
            (4, 0),
            (-4, 0),
            (0, 4),
            (0, -4),
            (3, 3),
            (3, -3),
            (-3, 3),
            (-3, -3),
        ];
        let floor_at = |c: i32, r: i32| {
            c >= 0
                && r >= 0
                && (c as usize) < w
                && (r as usize) < h
                && on_floor[r as usize * w + c as usize]
        };
        for row in 0..h {
            for col in 0..w {
                if !on_floor[row * w + col]
                    || !RIM
                        .iter()
                        .all(|(dc, dr)| floor_at(col as i32 + dc, row as i32 + dr))
                {
                    continue;
                }
                let p = [
                    (ox + col as i32) as f32 * LATTICE_M,
                    (oz + row as i32) as f32 * LATTICE_M,
                ];
                let (bc, br) = bucket_of(p[0], p[1]);
                let c = buckets[br * bw + bc]
                    .iter()
                    .map(|&i| obstacles[i as usize].point_distance(p))
                    .fold(f32::INFINITY, f32::min);
                clearance[row * w + col] = c;
                if c >= r {
                    bits[row * w + col] = FREE;
                }
            }
        }
        // Moves: the six yaws 0°..150°; the other six are their reverses. A move whose two
        // ends both clear every obstacle by `sure` is clear without the sweep test: a point
        // within r of the segment lies within √(r² + (move / 2)²) of an end (every move is
        // 0.25 m), and an obstacle missing from an end's bucket is farther than
        // `reach` > `sure` from it. The 0.01 m margin dwarfs rounding, so the bits are those
        // of the sweep test.
        let sure = (r * r + 0.25 * crate::action::MOVE_M * crate::action::MOVE_M).sqrt() + 0.01;
        debug_assert!(sure < reach);
        debug_assert!(MOVE_DELTAS.iter().all(|(dx, dz)| dx * dx + dz * dz == 25));
        for row in 0..h {
            for col in 0..w {
                if bits[row * w + col] & FREE == 0 {
                    continue;
                }
                let a = [
                    (ox + col as i32) as f32 * LATTICE_M,
                    (oz + row as i32) as f32 * LATTICE_M,
                ];
                let (bc, br) = bucket_of(a[0], a[1]);
                for (k, (dx, dz)) in MOVE_DELTAS.iter().enumerate().take(YAWS / 2) {
                    let (c2, r2) = (col as i64 + *dx as i64, row as i64 + *dz as i64);
                    if c2 < 0 || r2 < 0 || c2 >= w as i64 || r2 >= h as i64 {
                        continue;
                    }
                    let j = r2 as usize * w + c2 as usize;
                    if bits[j] & FREE == 0 {
                        continue;
                    }
                    let b = [a[0] + *dx as f32 * LATTICE_M, a[1] + *dz as f32 * LATTICE_M];
                    let clear =
                        (shortcut && clearance[row * w + col] >= sure && clearance[j] >= sure)
                            || buckets[br * bw + bc]
                                .iter()
                                .all(|&i| obstacles[i as usize].segment_distance(a, b) >= r);
                    if clear {
                        bits[row * w + col] |= 1 << k;
                        bits[j] |= 1 << (k + YAWS / 2);
                    }
                }
            }
        }
        NavGrid { ox, oz, w, h, bits }
    }

    fn index(&self, ix: i32, iz: i32) -> Option<usize> {
        let c = ix - self.ox;
        let r = iz - self.oz;
        (c >= 0 && r >= 0 && (c as usize) < self.w && (r as usize) < self.h)
            .then(|| r as usize * self.w + c as usize)
    }

    /// Whether the agent may stand at lattice position (`ix`, `iz`).
    pub fn is_free(&self, ix: i32, iz: i32) -> bool {
        self.index(ix, iz).is_some_and(|i| self.bits[i] & FREE != 0)
    }

    /// Whether MoveAhead at yaw index `yaw` from (`ix`, `iz`) succeeds.
    #[inline]
    pub fn can_move(&self, ix: i32, iz: i32, yaw: u8) -> bool {
        self.index(ix, iz)
            .is_some_and(|i| self.bits[i] & (1 << (yaw as usize % YAWS)) != 0)
    }

    /// Number of free nodes.
    pub fn free_count(&self) -> usize {
        self.bits.iter().filter(|b| **b & FREE != 0).count()
    }

    /// Lattice size (columns, rows) and origin tick.
    pub fn extent(&self) -> (usize, usize, i32, i32) {
        (self.w, self.h, self.ox, self.oz)
    }

    /// Move counts from `start` to every node (breadth-first over MoveAhead edges; rotations
    /// are free for distance), `u32::MAX` where unreachable. All moves are 0.25 m, so the
    /// geodesic distance in metres is the count × 0.25.
    pub fn distances_from(&self, ix: i32, iz: i32) -> Distances {
        self.distances_to([(ix, iz)])
    }

    /// Multi-source distances: move counts from the nearest of `sources` (lattice ticks).
    pub fn distances_to(&self, sources: impl IntoIterator<Item = (i32, i32)>) -> Distances {
        let mut d = vec![u32::MAX; self.w * self.h];
        let mut q = VecDeque::new();
        for (ix, iz) in sources {
            if let Some(s) = self
                .index(ix, iz)
                .filter(|&i| self.bits[i] & FREE != 0 && d[i] != 0)
            {
                d[s] = 0;
                q.push_back(s);
            }
        }
        // Edges are symmetric, so distances *to* the sources equal distances from them.
        while let Some(i) = q.pop_front() {
            let (c, r) = ((i % self.w) as i32, (i / self.w) as i32);
            for (k, (dx, dz)) in MOVE_DELTAS.iter().enumerate() {
                if self.bits[i] & (1 << k) == 0 {
                    continue;
                }
                let j = (r + dz) as usize * self.w + (c + dx) as usize;
                if d[j] == u32::MAX {
                    d[j] = d[i] + 1;
                    q.push_back(j);
                }
            }
        }
        Distances {
            ox: self.ox,
            oz: self.oz,
            w: self.w,
            h: self.h,
            moves: d,
        }
    }

    /// Whether `pose` stands on a free node.
    pub fn admits(&self, pose: &Pose) -> bool {
        self.is_free(pose.ix, pose.iz)
    }
}

/// Move counts over the lattice from a breadth-first search.
#[derive(Clone, Debug)]
pub struct Distances {
    ox: i32,
    oz: i32,
    w: usize,
    h: usize,
    moves: Vec<u32>,
}

impl Distances {
    /// Moves to reach (`ix`, `iz`), if reachable.
    pub fn moves(&self, ix: i32, iz: i32) -> Option<u32> {
        let c = ix - self.ox;
        let r = iz - self.oz;
        if c < 0 || r < 0 || c as usize >= self.w || r as usize >= self.h {
            return None;
        }
        let d = self.moves[r as usize * self.w + c as usize];
        (d != u32::MAX).then_some(d)
    }

    /// Every reachable node as (ix, iz, moves).
    pub fn reachable(&self) -> impl Iterator<Item = (i32, i32, u32)> + '_ {
        self.moves
            .iter()
            .enumerate()
            .filter(|(_, d)| **d != u32::MAX)
            .map(|(i, d)| {
                (
                    self.ox + (i % self.w) as i32,
                    self.oz + (i / self.w) as i32,
                    *d,
                )
            })
    }

    /// Number of reachable nodes.
    pub fn count(&self) -> usize {
        self.moves.iter().filter(|d| **d != u32::MAX).count()
    }
}

/// Whether planar point `p` is inside some room of `house` (used by samplers).
pub fn on_floor(house: &House, p: P2) -> bool {
    house.rooms.iter().any(|r| point_in_polygon(p, &r.polygon))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generator::{GeneratorConfig, generate_house};

    #[test]
    fn the_move_shortcut_changes_no_bit() {
        for seed in 0..6 {
            let house = generate_house(seed, &GeneratorConfig::default()).unwrap();
            let fast = NavGrid::build_within_limits(&house, true);
            let swept = NavGrid::build_within_limits(&house, false);
            assert!(fast.free_count() > 100, "house {seed}");
            assert_eq!(fast.bits, swept.bits, "house {seed}");
        }
    }
}
