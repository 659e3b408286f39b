//! Floor furniture: anchors and ProcTHOR's per-room floor statistics placed against walls,
//! in corners or in the middle, and chairs around tables and desks.

use ddn_dataset::ObjectType;
use rand::{Rng, RngExt};

use super::walkway::{RoomFloor, aabb_overlap};
use super::{Builder, Geometry, snap05};
use crate::house::{RoomType, Support};
use crate::tables::Tables;

/// Which way an object is pushed against a wall.
#[derive(Clone, Copy)]
enum Side {
    MinX,
    MaxX,
    MinZ,
    MaxZ,
}

impl Builder<'_> {
    pub(super) fn furnish(&mut self, room: usize, rng: &mut impl Rng) {
        let rt = self.house.rooms[room].room_type;
        let bounds = self.rect_m(&self.rects[room]);
        let tables = Tables::get();
        // Keep the area in front of each door free.
        let door_zones = self
            .doors
            .iter()
            .filter(|d| d.room == room)
            .map(|d| {
                let c = [d.at[0] + d.normal[0] * 0.45, d.at[1] + d.normal[1] * 0.45];
                [c[0] - 0.55, c[1] - 0.55, c[0] + 0.55, c[1] + 0.55]
            })
            .collect();
        let mut floor = RoomFloor::new(room, bounds, door_zones);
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
                if let Some(i) = self.place_floor(&mut floor, t, tries, rng) {
                    self.decorate(i, rng);
                    if matches!(t, ObjectType::DiningTable | ObjectType::Desk) {
                        self.chairs_around(i, &mut floor, rng);
                    }
                }
            }
        }
        self.wall_objects(room, rt, bounds, rng);
    }

    /// Places a floor object of type `t` on `floor` in at most `tries` attempts; returns its
    /// index.
    fn place_floor(
        &mut self,
        floor: &mut RoomFloor,
        t: ObjectType,
        tries: usize,
        rng: &mut impl Rng,
    ) -> Option<usize> {
        let b = floor.bounds;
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
            if floor.placed().iter().any(|p| aabb_overlap(p, &fp, 0.05)) {
                continue;
            }
            if !floor.reserve(fp) {
                continue;
            }
            let g = Geometry {
                center: [cx, size[1] / 2.0, cz],
                size,
                yaw_deg: yaw,
            };
            return Some(self.add(t, floor.room, Some(asset.clone()), g, None, Support::Floor));
        }
        None
    }

    /// Puts chairs around the table (or one in front of the desk) at `table`.
    fn chairs_around(&mut self, table: usize, floor: &mut RoomFloor, rng: &mut impl Rng) {
        let (room, b) = (floor.room, floor.bounds);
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
            let clash = floor
                .placed()
                .iter()
                .any(|p| *p != table_fp && aabb_overlap(p, &cfp, 0.02));
            if !inside || clash {
                continue;
            }
            if !floor.reserve(cfp) {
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
}
