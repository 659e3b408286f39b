//! Small objects on receptacles, with ProcTHOR's probabilities: what stands on which
//! furniture, where on its top face.

use ddn_dataset::ObjectType;
use rand::{Rng, RngExt};

use super::walkway::aabb_overlap;
use super::{Builder, Geometry};
use crate::house::{RoomType, Support};
use crate::tables::Tables;

impl Builder<'_> {
    /// Puts small objects on a receptacle, with ProcTHOR's probabilities.
    pub(super) fn decorate(&mut self, parent: usize, rng: &mut impl Rng) {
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
}
