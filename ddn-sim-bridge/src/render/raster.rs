//! The rasteriser: culls groups by bounding sphere and by 16×16-pixel occlusion tiles, and
//! boxes and triangles whose projection misses the scissor; clips at the near plane and fills
//! RGB, depth and ids with a 1/z buffer. Every culling rule only skips what could not have
//! drawn a pixel, so frames keep their bits (`frames_keep_their_bits` pins them).

use super::camera::CameraConfig;
use super::mesh::{FACES, Scene};
use crate::action::Pose;
use crate::error::Result;
use crate::frame::{Detection, Frame, PixelBox};

/// Renders scenes; holds the scratch buffers so frames allocate nothing.
#[derive(Clone, Debug)]
pub struct Renderer {
    cam: CameraConfig,
    inv_z: Vec<f32>,
    focal: f32,
    /// The groups to draw: nearest depth, index, and the rectangle of their sphere.
    order: Vec<(f32, u32, Option<[i32; 4]>)>,
    tiles: Vec<f32>,
    tiles_valid: bool,
    occlusion: bool,
    scissor: [i32; 4],
    /// The ids of [`Renderer::render_ids`].
    ids: Vec<u16>,
}

const NEAR: f32 = 0.05;
const EDGE_EPS: f32 = 1e-5;
/// Side of an occlusion tile in pixels.
const TILE: usize = 16;
/// Rows whose spans the rasteriser solves together.
const ROWS: usize = 8;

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
            ids: Vec::new(),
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
        self.draw::<true>(scene, pose, &mut frame.rgb, &mut frame.ids);
        for (d, iz) in frame.depth.iter_mut().zip(&self.inv_z) {
            *d = if *iz > 0.0 { 1.0 / iz } else { f32::INFINITY };
        }
    }

    /// Renders the instance ids alone, inside `rect` ([x0, y0, x1, y1], inclusive) only:
    /// no colour, no depth, and nothing cleared or read outside the rectangle (rounded out to
    /// whole occlusion tiles). Every id inside is exactly what [`Renderer::render`] gives
    /// there. This is the simulator's visibility test (the expert's goal check), which needs
    /// only whether, and where, an object has pixels near its projection.
    pub fn render_ids(&mut self, scene: &Scene, pose: &Pose, rect: [i32; 4]) -> IdWindow<'_> {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        let rect = self.within_frame(rect);
        let mut ids = std::mem::take(&mut self.ids);
        ids.resize(w * h, 0);
        if rect[0] <= rect[2] && rect[1] <= rect[3] {
            let [x0, y0, x1, y1] = rect.map(|v| v as usize);
            for y in y0..=y1 {
                ids[y * w + x0..=y * w + x1].fill(0);
            }
            // The occlusion tiles read whole tiles: clear those the rectangle meets.
            let (tx0, tx1) = ((x0 / TILE) * TILE, ((x1 / TILE + 1) * TILE).min(w));
            for y in (y0 / TILE) * TILE..((y1 / TILE + 1) * TILE).min(h) {
                self.inv_z[y * w + tx0..y * w + tx1].fill(0.0);
            }
            let full = self.scissor;
            self.scissor = rect;
            self.draw::<false>(scene, pose, &mut [], &mut ids);
            self.scissor = full;
        }
        self.ids = ids;
        IdWindow {
            width: w,
            rect,
            ids: &self.ids,
        }
    }

    /// Draws `scene` from `pose` into the depth buffer, `ids` and (when `RGB`) `rgb`, within
    /// the scissor, which the caller has cleared.
    fn draw<const RGB: bool>(
        &mut self,
        scene: &Scene,
        pose: &Pose,
        rgb: &mut [u8],
        ids: &mut [u16],
    ) {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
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
        // Each group's sphere rectangle is found once, here, for the occlusion test below;
        // a scissor smaller than the frame (the goal test's) also drops, before the sort,
        // the groups whose rectangle misses it, which [`Renderer::hidden`] would skip.
        let [sx0, sy0, sx1, sy1] = self.scissor;
        let partial = self.scissor != [0, 0, w as i32 - 1, h as i32 - 1];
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
            let rect = self.rect_of(c, r);
            if partial
                && rect.is_some_and(|[x0, y0, x1, y1]| {
                    x0.max(sx0) > x1.min(sx1) || y0.max(sy0) > y1.min(sy1)
                })
            {
                continue;
            }
            order.push(((c[2] - r).max(0.0), k as u32, rect));
        }
        order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // Occlusion culling on 16×16 tiles: after the near groups are drawn, each tile keeps
        // the farthest 1/z it holds; a later group whose bounding sphere projects only onto
        // tiles that are everywhere nearer than the sphere's nearest point is hidden.
        let mut next_refresh = 0usize;
        self.tiles_valid = false;
        for (rank, &(key, k, rect)) in order.iter().enumerate() {
            if rank == next_refresh {
                if rank > 0 && self.occlusion {
                    self.refresh_tiles();
                    self.tiles_valid = true;
                }
                next_refresh = (rank * 2).max(8);
            }
            let g = &scene.groups[k as usize];
            // Beyond the near plane the key is the sphere's nearest depth, c_z − r.
            if key > NEAR && self.hidden(rect, key) {
                continue;
            }
            for b in &scene.boxes[g.box_start as usize..g.box_end as usize] {
                // Eight corners to camera space once; up to three faces face the eye.
                let cc = b.corners.map(to_cam);
                if self.off_scissor(&cc) {
                    continue;
                }
                for (f, face) in FACES.iter().enumerate() {
                    let n = b.normals[f];
                    let p0 = b.corners[face[0]];
                    let d = [eye[0] - p0[0], eye[1] - p0[1], eye[2] - p0[2]];
                    if d[0] * n[0] + d[1] * n[1] + d[2] * n[2] <= 0.0 {
                        continue;
                    }
                    for tri in [[face[0], face[1], face[2]], [face[0], face[2], face[3]]] {
                        self.clip_and_raster::<RGB>(
                            rgb,
                            ids,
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
                self.clip_and_raster::<RGB>(rgb, ids, cv, t.color, t.id);
            }
        }
        self.order = order;
    }

    /// Recomputes each tile's farthest 1/z (0 where a pixel is still empty), for the tiles
    /// that meet the scissor only: [`Renderer::hidden`] reads no others.
    ///
    /// A tile's 16 columns are folded element-wise over its rows (fixed-size lanes, so it
    /// vectorises), then across. `inv_z` holds +0 or positive finite values only, so `<`
    /// gives exactly what `f32::min` would.
    fn refresh_tiles(&mut self) {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
        self.tiles.clear();
        self.tiles.resize(tw * th, f32::INFINITY);
        let [sx0, sy0, sx1, sy1] = self.scissor.map(|v| v.max(0) as usize);
        if sx0 > sx1 || sy0 > sy1 {
            return;
        }
        let min = |m: f32, v: f32| if v < m { v } else { m };
        for ty in sy0 / TILE..=(sy1 / TILE).min(th - 1) {
            let rows = ty * TILE..((ty + 1) * TILE).min(h);
            for tx in sx0 / TILE..=(sx1 / TILE).min(tw - 1) {
                let x0 = tx * TILE;
                let m = if x0 + TILE <= w {
                    let mut lanes = [f32::INFINITY; TILE];
                    for y in rows.clone() {
                        let px: &[f32; TILE] = self.inv_z[y * w + x0..y * w + x0 + TILE]
                            .try_into()
                            .expect("a whole tile");
                        for (l, &v) in lanes.iter_mut().zip(px) {
                            *l = min(*l, v);
                        }
                    }
                    lanes.into_iter().fold(f32::INFINITY, min)
                } else {
                    rows.clone()
                        .flat_map(|y| &self.inv_z[y * w + x0..y * w + w])
                        .fold(f32::INFINITY, |m, &v| min(m, v))
                };
                self.tiles[ty * tw + tx] = m;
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

    /// The pixel rectangle ([x0, y0, x1, y1], inclusive, clamped to the frame; empty when
    /// x0 > x1 or y0 > y1) outside which `house.objects[object]` has no pixel from `pose`:
    /// the projection of its boxes' corners, widened by the margin of `misses`. `None`
    /// when a corner reaches the near plane (its faces are clipped there), or when `object`
    /// is not an object of `scene`. Tighter than [`Renderer::sphere_rect`] of the object's
    /// bounding sphere, so a [`Renderer::render_ids`] inside it culls more.
    pub fn object_rect(&self, scene: &Scene, pose: &Pose, object: usize) -> Option<[i32; 4]> {
        if object >= scene.num_objects {
            return None;
        }
        let g = scene.groups.get(object)?;
        debug_assert_eq!(g.id as usize, object + 1);
        if g.start != g.end {
            // Objects are boxes only; a triangle would need its own bound.
            return None;
        }
        let eye = [pose.x(), self.cam.eye_height_m, pose.z()];
        let (fwd, right, up) = pose.camera_axes();
        let to_cam = |p: &[f32; 3]| {
            let d = [p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]];
            let dot = |a: [f32; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
            [dot(right), dot(up), dot(fwd)]
        };
        let corners = scene.boxes[g.box_start as usize..g.box_end as usize]
            .iter()
            .flat_map(|b| b.corners.iter().map(to_cam));
        let (lo, hi) = self.screen_extent(corners)?;
        if lo[0] > hi[0] {
            return Some([0, 0, -1, -1]);
        }
        let slack = |k: usize| edge_slack(lo[k], hi[k]);
        Some(self.within_frame([
            floor_i(lo[0] - slack(0)),
            floor_i(lo[1] - slack(1)),
            ceil_i(hi[0] + slack(0)),
            ceil_i(hi[1] + slack(1)),
        ]))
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
        let full = self.scissor;
        self.scissor = self.within_frame(rect);
        self.render(scene, pose, frame);
        self.scissor = full;
    }

    /// `rect` ([x0, y0, x1, y1], inclusive) clamped to the frame; empty when x0 > x1 or
    /// y0 > y1.
    fn within_frame(&self, rect: [i32; 4]) -> [i32; 4] {
        [
            rect[0].max(0),
            rect[1].max(0),
            rect[2].min(self.cam.width as i32 - 1),
            rect[3].min(self.cam.height as i32 - 1),
        ]
    }

    /// Whether a box (its eight camera-space corners) projects wholly outside the scissor,
    /// with a margin wider than the rasteriser's edge tolerance, so none of its pixels
    /// could be drawn. Boxes that reach the near plane are never skipped.
    fn off_scissor(&self, corners: &[[f32; 3]; 8]) -> bool {
        let Some((lo, hi)) = self.screen_extent(corners.iter().copied()) else {
            return false;
        };
        let [sx0, sy0, sx1, sy1] = self.scissor;
        misses(lo[0], hi[0], sx0, sx1) || misses(lo[1], hi[1], sy0, sy1)
    }

    /// The smallest and largest screen x and y of camera-space points (infinities when
    /// there are none), or `None` when one reaches the near plane.
    fn screen_extent(
        &self,
        points: impl IntoIterator<Item = [f32; 3]>,
    ) -> Option<([f32; 2], [f32; 2])> {
        let (hw, hh, f) = (
            self.cam.width as f32 / 2.0,
            self.cam.height as f32 / 2.0,
            self.focal,
        );
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for c in points {
            if c[2] < NEAR {
                return None;
            }
            let iz = 1.0 / c[2];
            let p = [hw + f * c[0] * iz, hh - f * c[1] * iz];
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        Some((lo, hi))
    }

    /// Whether a sphere (its [`Renderer::rect_of`] rectangle `rect` and nearest depth
    /// `near_z`) is behind what the tiles already hold, or outside the scissor.
    fn hidden(&self, rect: Option<[i32; 4]>, near_z: f32) -> bool {
        let Some([x0, y0, x1, y1]) = rect else {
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
        let near_iz = 1.0 / near_z;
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
    fn clip_and_raster<const RGB: bool>(
        &mut self,
        rgb: &mut [u8],
        ids: &mut [u16],
        cv: [[f32; 3]; 3],
        color: [u8; 3],
        id: u16,
    ) {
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
            self.raster::<RGB>(rgb, ids, [s[0], s[k], s[k + 1]], color, id);
        }
    }

    /// Rasterises one screen-space triangle (x, y, 1/z per vertex). For each row it solves
    /// the three edge inequalities for the span of pixel centres inside, so no pixel outside
    /// the triangle is visited; 1/z is stepped along the span.
    #[inline]
    fn raster<const RGB: bool>(
        &mut self,
        rgb: &mut [u8],
        ids: &mut [u16],
        v: [[f32; 3]; 3],
        color: [u8; 3],
        id: u16,
    ) {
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
        let min_x = v[0][0].min(v[1][0]).min(v[2][0]);
        let max_x = v[0][0].max(v[1][0]).max(v[2][0]);
        if misses(min_x, max_x, sx0, sx1) {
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
        // Each edge bounds the span from the left (A > 0), from the right (A < 0), or, when
        // level (A = 0), keeps or empties whole rows: sorted once per triangle, not per row.
        let mut left = [(0.0f32, 0.0f32, 0.0f32); 3];
        let mut right = [(0.0f32, 0.0f32, 0.0f32); 3];
        let mut level = [(0.0f32, 0.0f32); 3];
        let (mut nl, mut nr, mut nv) = (0, 0, 0);
        for &(a, b, c) in &e {
            if a > 0.0 {
                left[nl] = (b, c, 1.0 / a);
                nl += 1;
            } else if a < 0.0 {
                right[nr] = (b, c, 1.0 / a);
                nr += 1;
            } else {
                level[nv] = (b, c);
                nv += 1;
            }
        }
        let (left, right, level) = (&left[..nl], &right[..nr], &level[..nv]);
        // The spans of ROWS rows at a time: each edge is solved for every row of the batch
        // in one straight loop (no branch, so it vectorises), with the very arithmetic a
        // row at a time would do, and the rows are drawn after.
        let mut y0 = min_y;
        while y0 <= max_y {
            let mut py = [0f32; ROWS];
            for (r, p) in py.iter_mut().enumerate() {
                *p = (y0 + r as i32) as f32 + 0.5;
            }
            let mut keep = [true; ROWS];
            for &(b, c) in level {
                for (k, &p) in keep.iter_mut().zip(&py) {
                    // A row is emptied where `b y + c + eps < 0`; NaN keeps it.
                    let v = b * p + c + EDGE_EPS;
                    *k &= v.is_nan() || v >= 0.0;
                }
            }
            // The span the whole frame would draw starts at `start`; 1/z is stepped from
            // there, so a scissored render gives the very bits of a full one.
            let mut start = [0i32; ROWS];
            let mut end = [wmax.min(sx1); ROWS];
            for &(b, c, ia) in left {
                for (s, &p) in start.iter_mut().zip(&py) {
                    *s = (*s).max(ceil_i(-(b * p + c + EDGE_EPS) * ia - 0.5));
                }
            }
            for &(b, c, ia) in right {
                for (e, &p) in end.iter_mut().zip(&py) {
                    *e = (*e).min(floor_i(-(b * p + c + EDGE_EPS) * ia - 0.5));
                }
            }
            let rows = ((max_y - y0 + 1) as usize).min(ROWS);
            for r in 0..rows {
                if !keep[r] {
                    continue;
                }
                let (start, hi, py) = (start[r], end[r], py[r]);
                let lo = start.max(sx0);
                if lo > hi {
                    continue;
                }
                let y = y0 + r as i32;
                let (x0, x1) = (lo as usize, hi as usize);
                let row = y as usize * w as usize;
                let mut iz = za * (start as f32 + 0.5) + zb * py + zc;
                for _ in start..lo {
                    iz += za;
                }
                let zbuf = &mut self.inv_z[row + x0..=row + x1];
                let ids = &mut ids[row + x0..=row + x1];
                if RGB {
                    let rgb = &mut rgb[3 * (row + x0)..3 * (row + x1 + 1)];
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
                } else {
                    for (zb_px, id_px) in zbuf.iter_mut().zip(ids.iter_mut()) {
                        if iz > *zb_px {
                            *zb_px = iz;
                            *id_px = id;
                        }
                        iz += za;
                    }
                }
            }
            y0 += ROWS as i32;
        }
    }
}

/// The instance ids of a [`Renderer::render_ids`] call, inside its rectangle.
#[derive(Clone, Copy, Debug)]
pub struct IdWindow<'a> {
    width: usize,
    rect: [i32; 4],
    ids: &'a [u16],
}

impl IdWindow<'_> {
    /// The rectangle rendered ([x0, y0, x1, y1], inclusive, within the frame; empty when
    /// x0 > x1 or y0 > y1).
    pub fn rect(&self) -> [i32; 4] {
        self.rect
    }

    /// The ids row by row, in raster order: (x, y, id) for every pixel of the rectangle.
    pub fn pixels(&self) -> impl Iterator<Item = (u32, u32, u16)> + '_ {
        let [x0, y0, x1, y1] = self.rect;
        // No rows when the rectangle has no columns.
        let y_end = if x0 <= x1 { y1 } else { y0 - 1 };
        (y0..=y_end).flat_map(move |y| {
            let start = y as usize * self.width;
            self.ids[start + x0 as usize..=start + x1 as usize]
                .iter()
                .enumerate()
                .map(move |(i, &v)| (x0 as u32 + i as u32, y as u32, v))
        })
    }

    /// The pixels of instance id `id` in the rectangle and their box, as
    /// [`Frame::detections`] gives them (`object` is `id - 1`), or `None` without pixels.
    pub fn detection(&self, id: u16) -> Option<Detection> {
        if id == 0 {
            return None;
        }
        let mut acc = PixelBox::default();
        for (x, y, _) in self.pixels().filter(|p| p.2 == id) {
            acc.add(x, y);
        }
        acc.detection(id as usize - 1)
    }
}

/// Whether a triangle (or box) spanning `lo..hi` on one screen axis can draw no pixel of
/// `s0..=s1` on that axis. A pixel centre may pass the edge tests only a little outside the
/// extent: the tolerance [`EDGE_EPS`] moves each barycentric bound by at most `EDGE_EPS` of
/// the extent, and rounding by a few parts in 10⁷ of the coordinates; the margin here is a
/// pixel plus 10⁻⁴ of both, far wider.
#[inline]
fn misses(lo: f32, hi: f32, s0: i32, s1: i32) -> bool {
    let slack = edge_slack(lo, hi);
    hi + slack < s0 as f32 || lo - slack > s1 as f32 + 1.0
}

/// The margin of [`misses`] for an extent `lo..hi` on one screen axis: a pixel plus 10⁻⁴
/// of the extent and of its farther end.
#[inline]
fn edge_slack(lo: f32, hi: f32) -> f32 {
    1.0 + 1e-4 * ((hi - lo) + lo.abs().max(hi.abs()))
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
    fn integer_rounding() {
        for x in [-2.5f32, -1.0, -0.2, 0.0, 0.3, 1.0, 7.999, 1e9, -1e9] {
            assert_eq!(floor_i(x), x.floor() as i32, "{x}");
            assert_eq!(ceil_i(x), x.ceil() as i32, "{x}");
        }
    }
}
