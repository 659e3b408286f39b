//! The walkway rule: the free floor of a room, at the agent's radius, stays connected and
//! reaches every door, whatever is placed in it.

use crate::house::AGENT_RADIUS_M;

/// An axis-aligned footprint in metres: (min x, min z, max x, max z).
pub(super) type Aabb = [f32; 4];

/// Whether two footprints come closer than `margin`.
pub(super) fn aabb_overlap(a: &Aabb, b: &Aabb, margin: f32) -> bool {
    a[0] < b[2] + margin && b[0] < a[2] + margin && a[1] < b[3] + margin && b[1] < a[3] + margin
}

/// The floor of one room while objects are placed on it: its bounds, the zones in front of
/// its doors that must stay reachable, and the footprints placed so far.
pub(super) struct RoomFloor {
    /// Index of the room in `house.rooms`.
    pub(super) room: usize,
    /// The room's rectangle.
    pub(super) bounds: Aabb,
    /// The door zones (the first `reserved`), then every footprint placed.
    placed: Vec<Aabb>,
    reserved: usize,
}

impl RoomFloor {
    /// An empty floor whose `door_zones` must stay connected to the rest of the room.
    pub(super) fn new(room: usize, bounds: Aabb, door_zones: Vec<Aabb>) -> RoomFloor {
        RoomFloor {
            room,
            bounds,
            reserved: door_zones.len(),
            placed: door_zones,
        }
    }

    /// The door zones and the footprints placed so far.
    pub(super) fn placed(&self) -> &[Aabb] {
        &self.placed
    }

    /// Adds footprint `fp` if the room stays walkable with it; reports whether it did.
    pub(super) fn reserve(&mut self, fp: Aabb) -> bool {
        self.placed.push(fp);
        if walkable(self.bounds, &self.placed, self.reserved) {
            true
        } else {
            self.placed.pop();
            false
        }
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
