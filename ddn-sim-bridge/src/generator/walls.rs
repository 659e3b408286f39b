//! Walls on every room boundary, a door on each attachment (or an open-plan boundary),
//! windows with blinds on exterior walls, and the door and window objects in the openings.

use std::collections::HashMap;

use ddn_dataset::ObjectType;
use rand::{Rng, RngExt};

use super::{Builder, Geometry, snap05};
use crate::house::{Hole, HoleKind, RoomType, Support, Wall};
use crate::tables::Tables;

pub(super) struct Door {
    pub(super) room: usize,
    /// Centre of the opening and the inward normal of `room`.
    pub(super) at: [f32; 2],
    pub(super) normal: [f32; 2],
}

/// The point a fraction `u` of the way from `p` to `q`.
fn along(p: [f32; 2], q: [f32; 2], u: f32) -> [f32; 2] {
    [p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])]
}

impl Builder<'_> {
    fn room_of_cell(&self, x: i32, z: i32) -> Option<usize> {
        self.rects
            .iter()
            .position(|r| r.cells().any(|c| c == (x, z)))
    }

    /// Walls on every cell edge between two rooms or a room and the outside, doors on one
    /// edge of each attachment, windows on exterior edges.
    pub(super) fn walls(
        &mut self,
        types: &[RoomType],
        parents: &[Option<usize>],
        rng: &mut impl Rng,
    ) {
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
}
