//! The scene: a house as triangles (floors, ceilings, walls cut around their openings) and
//! oriented boxes (each object's [`crate::shapes`]), in groups with bounding spheres so the
//! renderer can cull whole instances.

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::geometry::triangulate;
use crate::house::{House, RoomType, Wall};
use crate::shapes::{Tone, colors, parts};

/// What an instance id in the segmentation refers to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Instance {
    /// `house.objects[i]`.
    Object(usize),
    /// The floor of `house.rooms[i]`.
    Floor(usize),
    /// The ceiling of `house.rooms[i]`.
    Ceiling(usize),
    /// `house.walls[i]`.
    Wall(usize),
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Tri {
    pub(super) v: [[f32; 3]; 3],
    pub(super) n: [f32; 3],
    pub(super) color: [u8; 3],
    pub(super) id: u16,
    pub(super) two_sided: bool,
}

/// An oriented box: its eight corners and, per face, the outward normal and shaded colour.
#[derive(Clone, Copy, Debug)]
pub(super) struct SBox {
    pub(super) corners: [[f32; 3]; 8],
    pub(super) normals: [[f32; 3]; 6],
    pub(super) colors: [[u8; 3]; 6],
}

/// Corner indices of the six faces of an [`SBox`], counter-clockwise seen from outside.
pub(super) const FACES: [[usize; 4]; 6] = [
    [0, 3, 2, 1],
    [4, 5, 6, 7],
    [0, 4, 7, 3],
    [1, 2, 6, 5],
    [3, 7, 6, 2],
    [0, 1, 5, 4],
];

#[derive(Clone, Copy, Debug)]
pub(super) struct Group {
    pub(super) start: u32,
    pub(super) end: u32,
    pub(super) box_start: u32,
    pub(super) box_end: u32,
    pub(super) id: u16,
    pub(super) center: [f32; 3],
    pub(super) radius: f32,
}

/// The triangles of a house, built once and rendered from any pose.
#[derive(Clone, Debug)]
pub struct Scene {
    pub(super) tris: Vec<Tri>,
    pub(super) boxes: Vec<SBox>,
    pub(super) groups: Vec<Group>,
    pub(super) instances: Vec<Instance>,
    pub(super) num_objects: usize,
}

const LIGHT: [f32; 3] = [0.35, 0.8, 0.48];

fn shade(c: [u8; 3], n: [f32; 3], two_sided: bool) -> [u8; 3] {
    let d = n[0] * LIGHT[0] + n[1] * LIGHT[1] + n[2] * LIGHT[2];
    // A two-sided face is lit on whichever side the light falls.
    let l = if two_sided { d.abs() } else { d.max(0.0) };
    let k = 0.55 + 0.45 * l;
    [
        (c[0] as f32 * k) as u8,
        (c[1] as f32 * k) as u8,
        (c[2] as f32 * k) as u8,
    ]
}

fn darker(c: [u8; 3]) -> [u8; 3] {
    [c[0] / 2 + 10, c[1] / 2 + 10, c[2] / 2 + 10]
}

impl Scene {
    /// Builds the triangles of `house`. Instance ids: object `i` is `i + 1`; floors,
    /// ceilings and walls follow; 0 means no instance. A house outside [`crate::limits`] is
    /// an error ([`House::check_limits`]), raised before anything is built.
    pub fn build(house: &House) -> Result<Scene> {
        house.check_limits()?;
        let mut s = Scene {
            tris: Vec::new(),
            boxes: Vec::new(),
            groups: Vec::new(),
            instances: Vec::new(),
            num_objects: house.objects.len(),
        };
        let total = house.objects.len() + 2 * house.rooms.len() + house.walls.len();
        if total >= u16::MAX as usize {
            return Err(SimError::InvalidHouse {
                origin: house.name.clone(),
                element: "objects".into(),
                message: format!("{total} instances; at most 65,534 can be rendered"),
            });
        }
        for (i, o) in house.objects.iter().enumerate() {
            s.begin(Instance::Object(i));
            let (main, accent) = colors(o.object_type);
            let (y0, _) = o.y_range();
            let (sn, cs) = o.yaw_deg.to_radians().sin_cos();
            let ax = [cs, 0.0, -sn];
            let az = [sn, 0.0, cs];
            for part in parts(o.object_type) {
                let c = match part.tone {
                    Tone::Main => main,
                    Tone::Dark => darker(main),
                    Tone::Accent => accent,
                };
                let lo = [
                    (part.min[0] - 0.5) * o.size[0],
                    y0 + part.min[1] * o.size[1],
                    (part.min[2] - 0.5) * o.size[2],
                ];
                let hi = [
                    (part.max[0] - 0.5) * o.size[0],
                    y0 + part.max[1] * o.size[1],
                    (part.max[2] - 0.5) * o.size[2],
                ];
                s.push_box(o.center, ax, az, lo, hi, c);
            }
            s.end();
        }
        for (i, r) in house.rooms.iter().enumerate() {
            let (floor_c, ceil_c) = match r.room_type {
                RoomType::Kitchen => ([150, 140, 120], [236, 236, 230]),
                RoomType::LivingRoom => ([135, 100, 70], [240, 238, 232]),
                RoomType::Bedroom => ([160, 120, 90], [238, 236, 240]),
                RoomType::Bathroom => ([190, 195, 200], [240, 242, 244]),
            };
            // Floors and ceilings are cut into 1 m cells, each its own group, so that the
            // occlusion test can drop the parts of other rooms hidden behind walls.
            let pieces = floor_cells(&r.polygon);
            for (inst, y, n, c) in [
                (Instance::Floor(i), 0.0, [0.0, 1.0, 0.0], floor_c),
                (
                    Instance::Ceiling(i),
                    house.ceiling_m,
                    [0.0, -1.0, 0.0],
                    ceil_c,
                ),
            ] {
                let id = s.begin(inst);
                for (k, cell) in pieces.iter().enumerate() {
                    if k > 0 {
                        s.split(id);
                    }
                    for t in cell {
                        let p = |q: [f32; 2]| [q[0], y, q[1]];
                        s.push_tri([p(t[0]), p(t[1]), p(t[2])], n, c, id, true);
                    }
                }
                s.end();
            }
        }
        for (i, w) in house.walls.iter().enumerate() {
            let id = s.begin(Instance::Wall(i));
            // Pale walls, a little darker low down to show the floor line.
            for [t0, t1, y0, y1] in wall_pieces(w) {
                let a = w.at(t0);
                let b = w.at(t1);
                let q = [
                    [a[0], y0, a[1]],
                    [b[0], y0, b[1]],
                    [b[0], y1, b[1]],
                    [a[0], y1, a[1]],
                ];
                let d = [w.b[0] - w.a[0], w.b[1] - w.a[1]];
                let len = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-6);
                let n = [-d[1] / len, 0.0, d[0] / len];
                let c = if y1 <= 0.12 {
                    [150, 145, 140]
                } else {
                    [222, 218, 210]
                };
                s.push_tri([q[0], q[1], q[2]], n, c, id, true);
                s.push_tri([q[0], q[2], q[3]], n, c, id, true);
            }
            s.end();
        }
        Ok(s)
    }

    fn begin(&mut self, inst: Instance) -> u16 {
        self.instances.push(inst);
        let id = self.instances.len() as u16;
        self.open_group(id);
        id
    }

    fn open_group(&mut self, id: u16) {
        self.groups.push(Group {
            start: self.tris.len() as u32,
            end: self.tris.len() as u32,
            box_start: self.boxes.len() as u32,
            box_end: self.boxes.len() as u32,
            id,
            center: [0.0; 3],
            radius: 0.0,
        });
    }

    /// Closes the open group and opens another for the same instance.
    fn split(&mut self, id: u16) {
        self.end();
        self.open_group(id);
    }

    fn end(&mut self) {
        let Some(g) = self.groups.last_mut() else {
            return;
        };
        g.end = self.tris.len() as u32;
        g.box_end = self.boxes.len() as u32;
        let tris = &self.tris[g.start as usize..g.end as usize];
        let boxes = &self.boxes[g.box_start as usize..g.box_end as usize];
        let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
        let corners = boxes.iter().flat_map(|b| b.corners.iter());
        for v in tris.iter().flat_map(|t| t.v.iter()).chain(corners) {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        if tris.is_empty() && boxes.is_empty() {
            return;
        }
        g.center = [
            (lo[0] + hi[0]) / 2.0,
            (lo[1] + hi[1]) / 2.0,
            (lo[2] + hi[2]) / 2.0,
        ];
        g.radius = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2))
            .sqrt()
            / 2.0;
    }

    fn push_tri(&mut self, v: [[f32; 3]; 3], n: [f32; 3], c: [u8; 3], id: u16, two_sided: bool) {
        self.tris.push(Tri {
            v,
            n,
            color: shade(c, n, two_sided),
            id,
            two_sided,
        });
    }

    /// Adds a box spanning `lo`..`hi` in the frame (`ax`, up, `az`) centred at `c` (y is
    /// absolute) to the open group.
    fn push_box(
        &mut self,
        c: [f32; 3],
        ax: [f32; 3],
        az: [f32; 3],
        lo: [f32; 3],
        hi: [f32; 3],
        col: [u8; 3],
    ) {
        let w = |x: f32, y: f32, z: f32| {
            [
                c[0] + x * ax[0] + z * az[0],
                y,
                c[2] + x * ax[2] + z * az[2],
            ]
        };
        let p = [
            w(lo[0], lo[1], lo[2]),
            w(hi[0], lo[1], lo[2]),
            w(hi[0], hi[1], lo[2]),
            w(lo[0], hi[1], lo[2]),
            w(lo[0], lo[1], hi[2]),
            w(hi[0], lo[1], hi[2]),
            w(hi[0], hi[1], hi[2]),
            w(lo[0], hi[1], hi[2]),
        ];
        let neg = |v: [f32; 3]| [-v[0], -v[1], -v[2]];
        // Same order as FACES: back, front, left, right, top, bottom.
        let normals = [neg(az), az, neg(ax), ax, [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]];
        let colors = normals.map(|n| shade(col, n, false));
        self.boxes.push(SBox {
            corners: p,
            normals,
            colors,
        });
    }

    /// What instance id `id` (≥ 1) refers to.
    pub fn instance(&self, id: u16) -> Option<Instance> {
        (id as usize)
            .checked_sub(1)
            .and_then(|i| self.instances.get(i).copied())
    }

    /// Number of objects (ids `1..=n` are objects).
    pub fn num_objects(&self) -> usize {
        self.num_objects
    }

    /// Number of triangles.
    pub fn num_triangles(&self) -> usize {
        self.tris.len()
    }
}

/// Side of a floor cell in metres.
const FLOOR_CELL_M: f32 = 1.0;

/// The floor polygon cut into cells of at most [`FLOOR_CELL_M`]: per cell, its triangles.
///
/// A rectilinear polygon (every ProcTHOR and generated room) is cut along one global grid —
/// its own vertex coordinates plus every metre between them — so neighbouring cells share
/// whole edges and no T-junction can open a crack between them. Any other polygon is left
/// whole, as one cell of its triangulation.
fn floor_cells(poly: &[[f32; 2]]) -> Vec<Vec<[[f32; 2]; 3]>> {
    let n = poly.len();
    let rectilinear = (0..n).all(|k| {
        let (a, b) = (poly[k], poly[(k + 1) % n]);
        a[0] == b[0] || a[1] == b[1]
    });
    if !rectilinear {
        let tris = triangulate(poly);
        return vec![
            tris.iter()
                .map(|t| [poly[t[0]], poly[t[1]], poly[t[2]]])
                .collect(),
        ];
    }
    let lines = |axis: usize| {
        let mut v: Vec<f32> = poly.iter().map(|p| p[axis]).collect();
        v.sort_by(f32::total_cmp);
        v.dedup();
        let mut out = Vec::new();
        for w in v.windows(2) {
            let steps = ((w[1] - w[0]) / FLOOR_CELL_M).ceil().max(1.0) as usize;
            for k in 0..steps {
                out.push(w[0] + (w[1] - w[0]) * k as f32 / steps as f32);
            }
        }
        out.extend(v.last().copied());
        out
    };
    let (xs, zs) = (lines(0), lines(1));
    let mut out = Vec::new();
    for zw in zs.windows(2) {
        for xw in xs.windows(2) {
            let c = [(xw[0] + xw[1]) / 2.0, (zw[0] + zw[1]) / 2.0];
            if crate::geometry::point_in_polygon(c, poly) {
                let (a, b, cc, d) = (
                    [xw[0], zw[0]],
                    [xw[1], zw[0]],
                    [xw[1], zw[1]],
                    [xw[0], zw[1]],
                );
                out.push(vec![[a, b, cc], [a, cc, d]]);
            }
        }
    }
    out
}

/// The rectangles [t0, t1, y0, y1] of a wall that remain around its openings.
fn wall_pieces(w: &Wall) -> Vec<[f32; 4]> {
    let mut out = Vec::new();
    let (l, h) = (w.length(), w.height);
    let mut t = 0.0f32;
    for hole in &w.holes {
        if hole.t0 > t {
            out.push([t, hole.t0, 0.0, h]);
        }
        if hole.y0 > 0.0 {
            out.push([hole.t0, hole.t1, 0.0, hole.y0]);
        }
        if hole.y1 < h {
            out.push([hole.t0, hole.t1, hole.y1, h]);
        }
        t = t.max(hole.t1);
    }
    if t < l {
        out.push([t, l, 0.0, h]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_cells_cover_the_polygon() {
        let l = [
            [0.0, 0.0],
            [2.5, 0.0],
            [2.5, 1.2],
            [1.0, 1.2],
            [1.0, 3.0],
            [0.0, 3.0],
        ];
        let cells = floor_cells(&l);
        let area: f32 = cells
            .iter()
            .flatten()
            .map(|t| crate::geometry::polygon_area(&[t[0], t[1], t[2]]).abs())
            .sum();
        let want = crate::geometry::polygon_area(&l).abs();
        assert!((area - want).abs() < 1e-4, "{area} vs {want}");
        assert!(cells.len() >= 6);
    }
}
