//! Layout of rooms: how many, which types, their rectangles of grid cells and which room
//! each opens onto.

use rand::{Rng, RngExt};

use super::GeneratorConfig;
use crate::house::RoomType;

/// A rectangle of grid cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Rect {
    pub(super) x: i32,
    pub(super) z: i32,
    pub(super) w: i32,
    pub(super) h: i32,
}

impl Rect {
    fn overlaps(&self, o: &Rect) -> bool {
        self.x < o.x + o.w && o.x < self.x + self.w && self.z < o.z + o.h && o.z < self.z + self.h
    }
    pub(super) fn cells(&self) -> impl Iterator<Item = (i32, i32)> + '_ {
        (self.z..self.z + self.h).flat_map(move |z| (self.x..self.x + self.w).map(move |x| (x, z)))
    }
}

pub(super) fn sample_room_count(rng: &mut impl Rng, cfg: &GeneratorConfig) -> usize {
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
pub(super) fn layout(
    n: usize,
    rng: &mut impl Rng,
) -> (Vec<RoomType>, Vec<Rect>, Vec<Option<usize>>) {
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
