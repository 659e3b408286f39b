//! A CPU rasteriser: RGB, depth and instance ids per pixel, from the agent's camera.
//!
//! The scene is triangles: floors and ceilings (room polygons), walls as zero-thickness
//! two-sided quads cut around their openings, and every object as the coloured boxes of its
//! [`crate::shapes`]. Each frame transforms the triangles of the objects whose bounding sphere
//! meets the view frustum, clips them at the near plane and rasterises them with a depth
//! buffer (1/z interpolated in screen space, which is exact for perspective). Shading is flat:
//! a fixed light direction, so faces of one box differ in brightness.
//!
//! Camera (AI2-THOR's, as DDN sets it): eye 1.576 m above the floor, vertical field of view
//! 90°, square pixels, positive horizon looks down. Depth is the distance along the camera's
//! forward axis, in metres, as AI2-THOR's depth frames give it.

use ddn_metrics::BBox;
use serde::{Deserialize, Serialize};

use crate::action::Pose;
use crate::error::{Result, SimError};
use crate::geometry::triangulate;
use crate::house::{House, RoomType, Wall};
use crate::shapes::{Tone, colors, parts};

/// The camera's settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Vertical field of view in degrees.
    pub vfov_deg: f32,
    /// Eye height above the floor in metres.
    pub eye_height_m: f32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 300,
            height: 300,
            vfov_deg: 90.0,
            eye_height_m: 1.576,
        }
    }
}

impl CameraConfig {
    /// A camera of `width`×`height` with DDN's other settings.
    pub fn with_size(width: u32, height: u32) -> Self {
        CameraConfig {
            width,
            height,
            ..CameraConfig::default()
        }
    }

    /// Checks the settings.
    pub fn check(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(SimError::Config(format!(
                "image size {}x{} must be within 1..=4096 on each side",
                self.width, self.height
            )));
        }
        if !(10.0..=170.0).contains(&self.vfov_deg) {
            return Err(SimError::Config(format!(
                "vertical field of view {}° must be within 10..=170",
                self.vfov_deg
            )));
        }
        Ok(())
    }
}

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
struct Tri {
    v: [[f32; 3]; 3],
    n: [f32; 3],
    color: [u8; 3],
    id: u16,
    two_sided: bool,
}

/// An oriented box: its eight corners and, per face, the outward normal and shaded colour.
#[derive(Clone, Copy, Debug)]
struct SBox {
    corners: [[f32; 3]; 8],
    normals: [[f32; 3]; 6],
    colors: [[u8; 3]; 6],
}

/// Corner indices of the six faces of an [`SBox`], counter-clockwise seen from outside.
const FACES: [[usize; 4]; 6] = [
    [0, 3, 2, 1],
    [4, 5, 6, 7],
    [0, 4, 7, 3],
    [1, 2, 6, 5],
    [3, 7, 6, 2],
    [0, 1, 5, 4],
];

#[derive(Clone, Copy, Debug)]
struct Group {
    start: u32,
    end: u32,
    box_start: u32,
    box_end: u32,
    id: u16,
    center: [f32; 3],
    radius: f32,
}

/// The triangles of a house, built once and rendered from any pose.
#[derive(Clone, Debug)]
pub struct Scene {
    tris: Vec<Tri>,
    boxes: Vec<SBox>,
    groups: Vec<Group>,
    instances: Vec<Instance>,
    num_objects: usize,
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
    /// ceilings and walls follow; 0 means no instance.
    pub fn build(house: &House) -> Result<Scene> {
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

/// One rendered view.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// RGB, row-major, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Depth along the view axis in metres (infinite where nothing was drawn).
    pub depth: Vec<f32>,
    /// Instance id per pixel (0: none); see [`Scene::instance`].
    pub ids: Vec<u16>,
    /// Ids `1..=objects` are objects.
    pub objects: u16,
}

/// An object's presence in a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// Index into `house.objects`.
    pub object: usize,
    /// Pixels it covers.
    pub pixels: u32,
    /// Its box (half-open pixel extents), AI2-THOR's `instance_detections2D`.
    pub bbox: BBox,
}

impl Frame {
    /// An empty frame of the camera's size.
    pub fn new(cam: &CameraConfig) -> Frame {
        let n = (cam.width * cam.height) as usize;
        Frame {
            width: cam.width,
            height: cam.height,
            rgb: vec![0; 3 * n],
            depth: vec![f32::INFINITY; n],
            ids: vec![0; n],
            objects: 0,
        }
    }

    /// Every object with at least one pixel, with its pixel count and box, in object order.
    pub fn detections(&self) -> Vec<Detection> {
        let n = self.objects as usize;
        // (pixels, min x, min y, max x, max y)
        let mut acc = vec![(0u32, u32::MAX, u32::MAX, 0u32, 0u32); n + 1];
        let w = self.width as usize;
        for (row, line) in self.ids.chunks_exact(w).enumerate() {
            for (col, &id) in line.iter().enumerate() {
                let id = id as usize;
                if id == 0 || id > n {
                    continue;
                }
                let a = &mut acc[id];
                a.0 += 1;
                a.1 = a.1.min(col as u32);
                a.2 = a.2.min(row as u32);
                a.3 = a.3.max(col as u32);
                a.4 = a.4.max(row as u32);
            }
        }
        acc.iter()
            .enumerate()
            .skip(1)
            .filter(|(_, a)| a.0 > 0)
            .map(|(id, a)| Detection {
                object: id - 1,
                pixels: a.0,
                bbox: BBox::from_inclusive(a.1, a.2, a.3, a.4),
            })
            .collect()
    }
}

/// Renders scenes; holds the scratch buffers so frames allocate nothing.
#[derive(Clone, Debug)]
pub struct Renderer {
    cam: CameraConfig,
    inv_z: Vec<f32>,
    focal: f32,
    order: Vec<(f32, u32)>,
    tiles: Vec<f32>,
    tiles_valid: bool,
    occlusion: bool,
    scissor: [i32; 4],
}

const NEAR: f32 = 0.05;
const EDGE_EPS: f32 = 1e-5;
/// Side of an occlusion tile in pixels.
const TILE: usize = 16;

impl Renderer {
    /// A renderer for `cam`.
    pub fn new(cam: CameraConfig) -> Result<Renderer> {
        cam.check()?;
        let focal = (cam.height as f32 / 2.0) / (cam.vfov_deg.to_radians() / 2.0).tan();
        Ok(Renderer {
            cam,
            inv_z: vec![0.0; (cam.width * cam.height) as usize],
            focal,
            order: Vec::new(),
            tiles: Vec::new(),
            tiles_valid: false,
            occlusion: true,
            scissor: [0, 0, cam.width as i32 - 1, cam.height as i32 - 1],
        })
    }

    /// Turns occlusion culling on (the default) or off. Culling only skips groups whose every
    /// pixel would fail the depth test, so frames are identical either way; off is for
    /// checking exactly that, and for timing it.
    pub fn set_occlusion_culling(&mut self, on: bool) {
        self.occlusion = on;
    }

    /// The camera.
    pub fn camera(&self) -> &CameraConfig {
        &self.cam
    }

    /// Renders `scene` from `pose` into `frame` (which must have the camera's size).
    pub fn render(&mut self, scene: &Scene, pose: &Pose, frame: &mut Frame) {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        if frame.rgb.len() != 3 * w * h {
            *frame = Frame::new(&self.cam);
        }
        frame.objects = scene.num_objects as u16;
        frame.rgb.fill(0);
        frame.ids.fill(0);
        self.inv_z.fill(0.0);

        let eye = [pose.x(), self.cam.eye_height_m, pose.z()];
        let (fwd, right, up) = pose.camera_axes();
        let f = self.focal;
        let (hw, hh) = (w as f32 / 2.0, h as f32 / 2.0);
        // Half-angle tangents of the frustum, for sphere culling.
        let tx = hw / f;
        let ty = hh / f;
        let kx = (1.0 + tx * tx).sqrt();
        let ky = (1.0 + ty * ty).sqrt();
        let to_cam = |p: [f32; 3]| {
            let d = [p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]];
            [
                d[0] * right[0] + d[1] * right[1] + d[2] * right[2],
                d[0] * up[0] + d[1] * up[1] + d[2] * up[2],
                d[0] * fwd[0] + d[1] * fwd[1] + d[2] * fwd[2],
            ]
        };
        // Cull groups by their bounding spheres, then draw near ones first so that the depth
        // test rejects most hidden pixels before they are written.
        let mut order = std::mem::take(&mut self.order);
        order.clear();
        for (k, g) in scene.groups.iter().enumerate() {
            let c = to_cam(g.center);
            let r = g.radius;
            if c[2] < NEAR - r
                || c[0] - tx * c[2] > r * kx
                || -c[0] - tx * c[2] > r * kx
                || c[1] - ty * c[2] > r * ky
                || -c[1] - ty * c[2] > r * ky
            {
                continue;
            }
            order.push(((c[2] - r).max(0.0), k as u32));
        }
        order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // Occlusion culling on 16×16 tiles: after the near groups are drawn, each tile keeps
        // the farthest 1/z it holds; a later group whose bounding sphere projects only onto
        // tiles that are everywhere nearer than the sphere's nearest point is hidden.
        let mut next_refresh = 0usize;
        self.tiles_valid = false;
        for (rank, &(key, k)) in order.iter().enumerate() {
            if rank == next_refresh {
                if rank > 0 && self.occlusion {
                    self.refresh_tiles();
                    self.tiles_valid = true;
                }
                next_refresh = (rank * 2).max(8);
            }
            let g = &scene.groups[k as usize];
            if key > NEAR && self.hidden(to_cam(g.center), g.radius) {
                continue;
            }
            for b in &scene.boxes[g.box_start as usize..g.box_end as usize] {
                // Eight corners to camera space once; up to three faces face the eye.
                let cc = b.corners.map(to_cam);
                for (f, face) in FACES.iter().enumerate() {
                    let n = b.normals[f];
                    let p0 = b.corners[face[0]];
                    let d = [eye[0] - p0[0], eye[1] - p0[1], eye[2] - p0[2]];
                    if d[0] * n[0] + d[1] * n[1] + d[2] * n[2] <= 0.0 {
                        continue;
                    }
                    for tri in [[face[0], face[1], face[2]], [face[0], face[2], face[3]]] {
                        self.clip_and_raster(
                            frame,
                            [cc[tri[0]], cc[tri[1]], cc[tri[2]]],
                            b.colors[f],
                            g.id,
                        );
                    }
                }
            }
            for t in &scene.tris[g.start as usize..g.end as usize] {
                if !t.two_sided {
                    let d = [eye[0] - t.v[0][0], eye[1] - t.v[0][1], eye[2] - t.v[0][2]];
                    if d[0] * t.n[0] + d[1] * t.n[1] + d[2] * t.n[2] <= 0.0 {
                        continue;
                    }
                }
                let cv = [to_cam(t.v[0]), to_cam(t.v[1]), to_cam(t.v[2])];
                self.clip_and_raster(frame, cv, t.color, t.id);
            }
        }
        self.order = order;
        for (d, iz) in frame.depth.iter_mut().zip(&self.inv_z) {
            *d = if *iz > 0.0 { 1.0 / iz } else { f32::INFINITY };
        }
    }

    /// Recomputes each tile's farthest 1/z (0 where a pixel is still empty).
    fn refresh_tiles(&mut self) {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
        self.tiles.clear();
        self.tiles.resize(tw * th, f32::INFINITY);
        for y in 0..h {
            let row = &self.inv_z[y * w..(y + 1) * w];
            let trow = &mut self.tiles[(y / TILE) * tw..(y / TILE + 1) * tw];
            for (t, chunk) in trow.iter_mut().zip(row.chunks(TILE)) {
                let m = chunk.iter().copied().fold(f32::INFINITY, f32::min);
                *t = t.min(m);
            }
        }
    }

    /// The pixel rectangle [x0, y0, x1, y1] (inclusive, clamped; empty when x0 > x1) that a
    /// camera-space sphere can cover, or `None` when it reaches the near plane.
    fn rect_of(&self, c: [f32; 3], r: f32) -> Option<[i32; 4]> {
        let z = c[2] - r;
        if z <= NEAR {
            return None;
        }
        let (w, h) = (self.cam.width as i32, self.cam.height as i32);
        let (hw, hh, f) = (w as f32 / 2.0, h as f32 / 2.0, self.focal);
        // The sphere lies in the box c ± r; over z in [z, zmax] the ratio u/z is smallest at
        // the nearest depth when u < 0 and at the farthest when u ≥ 0 (and the other way for
        // the largest), which bounds its projection conservatively.
        let zmax = c[2] + r;
        let lo = |u: f32| if u < 0.0 { u / z } else { u / zmax };
        let hi = |u: f32| if u > 0.0 { u / z } else { u / zmax };
        Some([
            floor_i(hw + f * lo(c[0] - r)).max(0),
            floor_i(hh - f * hi(c[1] + r)).max(0),
            ceil_i(hw + f * hi(c[0] + r)).min(w - 1),
            ceil_i(hh - f * lo(c[1] - r)).min(h - 1),
        ])
    }

    /// The pixel rectangle a world-space sphere can cover from `pose` (see
    /// [`Renderer::render_scissored`]); `None` when it reaches the camera's near plane.
    pub fn sphere_rect(&self, pose: &Pose, center: [f32; 3], radius: f32) -> Option<[i32; 4]> {
        let eye = [pose.x(), self.cam.eye_height_m, pose.z()];
        let (fwd, right, up) = pose.camera_axes();
        let d = [center[0] - eye[0], center[1] - eye[1], center[2] - eye[2]];
        let dot = |a: [f32; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        self.rect_of([dot(right), dot(up), dot(fwd)], radius)
    }

    /// Renders only the pixels inside `rect` ([x0, y0, x1, y1], inclusive); the rest of the
    /// frame is left empty. Every pixel inside is exactly what [`Renderer::render`] gives.
    pub fn render_scissored(
        &mut self,
        scene: &Scene,
        pose: &Pose,
        frame: &mut Frame,
        rect: [i32; 4],
    ) {
        let full = [0, 0, self.cam.width as i32 - 1, self.cam.height as i32 - 1];
        self.scissor = [
            rect[0].max(0),
            rect[1].max(0),
            rect[2].min(full[2]),
            rect[3].min(full[3]),
        ];
        self.render(scene, pose, frame);
        self.scissor = full;
    }

    /// Whether a sphere (camera-space centre `c`, radius `r`) is behind what the tiles
    /// already hold, or outside the scissor.
    fn hidden(&self, c: [f32; 3], r: f32) -> bool {
        let Some([x0, y0, x1, y1]) = self.rect_of(c, r) else {
            return false;
        };
        let [sx0, sy0, sx1, sy1] = self.scissor;
        let (x0, y0, x1, y1) = (x0.max(sx0), y0.max(sy0), x1.min(sx1), y1.min(sy1));
        if x0 > x1 || y0 > y1 {
            return true;
        }
        if !self.tiles_valid {
            return false;
        }
        let near_iz = 1.0 / (c[2] - r);
        let tw = (self.cam.width as usize).div_ceil(TILE);
        let (tx0, tx1, ty0, ty1) = (
            x0 as usize / TILE,
            x1 as usize / TILE,
            y0 as usize / TILE,
            y1 as usize / TILE,
        );
        (ty0..=ty1).all(|ty| {
            self.tiles[ty * tw + tx0..=ty * tw + tx1]
                .iter()
                .all(|&t| t > near_iz)
        })
    }

    /// Clips a camera-space triangle at the near plane, projects it and rasterises it.
    #[inline]
    fn clip_and_raster(&mut self, frame: &mut Frame, cv: [[f32; 3]; 3], color: [u8; 3], id: u16) {
        if cv[0][2] < NEAR && cv[1][2] < NEAR && cv[2][2] < NEAR {
            return;
        }
        let mut poly = [[0.0f32; 3]; 4];
        let n = clip_near(&cv, &mut poly);
        if n < 3 {
            return;
        }
        let (hw, hh, f) = (
            self.cam.width as f32 / 2.0,
            self.cam.height as f32 / 2.0,
            self.focal,
        );
        let mut s = [[0.0f32; 3]; 4];
        for k in 0..n {
            let iz = 1.0 / poly[k][2];
            s[k] = [hw + f * poly[k][0] * iz, hh - f * poly[k][1] * iz, iz];
        }
        for k in 1..n - 1 {
            self.raster(frame, [s[0], s[k], s[k + 1]], color, id);
        }
    }

    /// Rasterises one screen-space triangle (x, y, 1/z per vertex). For each row it solves
    /// the three edge inequalities for the span of pixel centres inside, so no pixel outside
    /// the triangle is visited; 1/z is stepped along the span.
    #[inline]
    fn raster(&mut self, frame: &mut Frame, v: [[f32; 3]; 3], color: [u8; 3], id: u16) {
        let (w, h) = (self.cam.width as i32, self.cam.height as i32);
        let area =
            (v[1][0] - v[0][0]) * (v[2][1] - v[0][1]) - (v[1][1] - v[0][1]) * (v[2][0] - v[0][0]);
        if area.abs() < 1e-12 {
            return;
        }
        let [sx0, sy0, sx1, sy1] = self.scissor;
        let min_y = ceil_i(v[0][1].min(v[1][1]).min(v[2][1]) - 0.5).max(sy0);
        let max_y = floor_i(v[0][1].max(v[1][1]).max(v[2][1]) - 0.5)
            .min(sy1)
            .min(h - 1);
        if min_y > max_y {
            return;
        }
        let inv_area = 1.0 / area;
        // Barycentric weight of the vertex opposite edge (a, b): e(x, y) = A x + B y + C,
        // normalised so that the three are ≥ 0 inside and sum to 1.
        let edge = |a: [f32; 3], b: [f32; 3]| {
            let (dx, dy) = ((b[0] - a[0]) * inv_area, (b[1] - a[1]) * inv_area);
            (-dy, dx, dy * a[0] - dx * a[1])
        };
        let e = [edge(v[1], v[2]), edge(v[2], v[0]), edge(v[0], v[1])];
        // 1/z is affine in screen space: iz(x, y) = Σ w_k z_k.
        let za = e[0].0 * v[0][2] + e[1].0 * v[1][2] + e[2].0 * v[2][2];
        let zb = e[0].1 * v[0][2] + e[1].1 * v[1][2] + e[2].1 * v[2][2];
        let zc = e[0].2 * v[0][2] + e[1].2 * v[1][2] + e[2].2 * v[2][2];
        let wmax = w - 1;
        let inv_a = e.map(|(a, _, _)| if a != 0.0 { 1.0 / a } else { 0.0 });
        for y in min_y..=max_y {
            let py = y as f32 + 0.5;
            // Intersect the three half-lines in x (pixel centre at x + 0.5).
            let (mut lo, mut hi) = (sx0, wmax.min(sx1));
            let mut empty = false;
            for ((a, b, c), ia) in e.iter().zip(inv_a) {
                let r = b * py + c + EDGE_EPS;
                if *a > 0.0 {
                    lo = lo.max(ceil_i(-r * ia - 0.5));
                } else if *a < 0.0 {
                    hi = hi.min(floor_i(-r * ia - 0.5));
                } else if r < 0.0 {
                    empty = true;
                }
            }
            if empty || lo > hi {
                continue;
            }
            let (x0, x1) = (lo as usize, hi as usize);
            let row = y as usize * w as usize;
            let mut iz = za * (x0 as f32 + 0.5) + zb * py + zc;
            let zbuf = &mut self.inv_z[row + x0..=row + x1];
            let ids = &mut frame.ids[row + x0..=row + x1];
            let rgb = &mut frame.rgb[3 * (row + x0)..3 * (row + x1 + 1)];
            for ((zb_px, id_px), px) in zbuf
                .iter_mut()
                .zip(ids.iter_mut())
                .zip(rgb.chunks_exact_mut(3))
            {
                if iz > *zb_px {
                    *zb_px = iz;
                    *id_px = id;
                    px.copy_from_slice(&color);
                }
                iz += za;
            }
        }
    }
}

/// ⌊x⌋ as an integer, saturating, without a call into libm (the default x86-64 target has
/// no rounding instruction, and `f32::floor` showed up as 7 % of a frame).
#[inline]
fn floor_i(x: f32) -> i32 {
    let t = x as i32;
    t - i32::from((t as f32) > x)
}

/// ⌈x⌉ as an integer, saturating.
#[inline]
fn ceil_i(x: f32) -> i32 {
    let t = x as i32;
    t + i32::from((t as f32) < x)
}

/// Clips a camera-space triangle against z = NEAR; writes the polygon into `out` and
/// returns its vertex count (0, 3 or 4).
fn clip_near(v: &[[f32; 3]; 3], out: &mut [[f32; 3]; 4]) -> usize {
    let mut n = 0;
    for k in 0..3 {
        let a = v[k];
        let b = v[(k + 1) % 3];
        let ain = a[2] >= NEAR;
        let bin = b[2] >= NEAR;
        if ain {
            out[n] = a;
            n += 1;
        }
        if ain != bin {
            let t = (NEAR - a[2]) / (b[2] - a[2]);
            out[n] = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), NEAR];
            n += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_clipping() {
        let mut out = [[0.0; 3]; 4];
        let all_in = [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]];
        assert_eq!(clip_near(&all_in, &mut out), 3);
        let one_out = [[0.0, 0.0, -1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]];
        assert_eq!(clip_near(&one_out, &mut out), 4);
        assert!(out.iter().all(|p| p[2] >= NEAR - 1e-6));
        let all_out = [[0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 1.0, -2.0]];
        assert_eq!(clip_near(&all_out, &mut out), 0);
    }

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

    #[test]
    fn integer_rounding() {
        for x in [-2.5f32, -1.0, -0.2, 0.0, 0.3, 1.0, 7.999, 1e9, -1e9] {
            assert_eq!(floor_i(x), x.floor() as i32, "{x}");
            assert_eq!(ceil_i(x), x.ceil() as i32, "{x}");
        }
    }

    #[test]
    fn camera_config_is_checked() {
        assert!(CameraConfig::with_size(0, 10).check().is_err());
        assert!(
            CameraConfig {
                vfov_deg: 200.0,
                ..CameraConfig::default()
            }
            .check()
            .is_err()
        );
        assert!(CameraConfig::default().check().is_ok());
    }
}
