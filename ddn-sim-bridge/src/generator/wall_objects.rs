//! Objects on walls: light switches beside doors, paintings, bathroom fittings and the
//! shower curtain, each on a real wall piece with nothing in front.

use ddn_dataset::ObjectType;
use rand::{Rng, RngExt};

use super::{Builder, Geometry};
use crate::house::{RoomType, Support};
use crate::tables::Tables;

impl Builder<'_> {
    pub(super) fn wall_objects(
        &mut self,
        room: usize,
        rt: RoomType,
        b: [f32; 4],
        rng: &mut impl Rng,
    ) {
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
