//! A 2-D occupancy map of the floor built from depth, and the breadth-first paths over it
//! that frontier exploration walks: what [`FbeAgent`](crate::FbeAgent) builds from the
//! renderer's depth and [`ExploreAgent`](crate::learned::ExploreAgent) from the depth the
//! front end predicts from RGB.
//!
//! The map is a 0.1 m grid of 40 m × 40 m around the episode's start. Each depth sample is
//! lifted to 3-D through the camera; a hit on the floor marks the cells of the ray to it as
//! free, a hit between the floor band and 1.8 m marks its cell as an obstacle (and the ray
//! before it as free). A blocked MoveAhead marks the cell ahead as an obstacle.

use std::collections::VecDeque;

use ddn_sim_bridge::action::{LOOK_DEG, YAWS};
use ddn_sim_bridge::{Action, CameraConfig, Frame, Pose};

/// Side of a cell in metres.
pub const CELL_M: f32 = 0.1;
/// Cells a side (40 m × 40 m around the start).
pub const GRID: usize = 400;
/// Hits higher than this above the floor are not obstacles (they pass over the agent).
pub const OBSTACLE_TOP_M: f32 = 1.8;
/// Depth samples farther than this are not mapped.
pub const MAX_RANGE_M: f32 = 6.0;
/// Paths keep this many cells (0.2 m, the agent's radius) from obstacles.
pub const CLEARANCE: usize = 2;

/// What the map knows of a cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum CellState {
    /// Never seen.
    Unknown = 0,
    /// Seen free.
    Free = 1,
    /// Seen occupied.
    Occupied = 2,
}

/// An occupancy grid (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct OccupancyMap {
    grid: Vec<CellState>,
    origin: [f32; 2],
}

impl Default for OccupancyMap {
    fn default() -> Self {
        OccupancyMap::new()
    }
}

/// The four neighbours of a cell.
const NEIGHBOURS: [(i64, i64); 4] = [(0, 1), (0, -1), (1, 0), (-1, 0)];

impl OccupancyMap {
    /// An empty map around the origin.
    pub fn new() -> OccupancyMap {
        OccupancyMap {
            grid: vec![CellState::Unknown; GRID * GRID],
            origin: [0.0; 2],
        }
    }

    /// Forgets everything and centres the map on `origin` (x, z in metres).
    pub fn reset(&mut self, origin: [f32; 2]) {
        self.grid.iter_mut().for_each(|g| *g = CellState::Unknown);
        self.origin = origin;
    }

    /// The cell (column, row) of a point (x, z), if the map covers it.
    pub fn cell(&self, p: [f32; 2]) -> Option<(usize, usize)> {
        let c = ((p[0] - self.origin[0]) / CELL_M + GRID as f32 / 2.0).floor();
        let r = ((p[1] - self.origin[1]) / CELL_M + GRID as f32 / 2.0).floor();
        (c >= 0.0 && r >= 0.0 && (c as usize) < GRID && (r as usize) < GRID)
            .then_some((c as usize, r as usize))
    }

    /// The centre (x, z) of cell (column `c`, row `r`).
    pub fn centre(&self, c: usize, r: usize) -> [f32; 2] {
        [
            self.origin[0] + (c as f32 - GRID as f32 / 2.0 + 0.5) * CELL_M,
            self.origin[1] + (r as f32 - GRID as f32 / 2.0 + 0.5) * CELL_M,
        ]
    }

    /// What the map knows of the cell holding `p` (unknown outside the map).
    pub fn state(&self, p: [f32; 2]) -> CellState {
        self.cell(p)
            .map_or(CellState::Unknown, |(c, r)| self.grid[r * GRID + c])
    }

    /// Marks the cells on the line from `from` to `to` free, and the last one `end` (an
    /// obstacle stays an obstacle unless `end` is one).
    fn carve(&mut self, from: [f32; 2], to: [f32; 2], end: CellState) {
        let (Some(a), Some(b)) = (self.cell(from), self.cell(to)) else {
            return;
        };
        let (mut x, mut y) = (a.0 as i64, a.1 as i64);
        let (x1, y1) = (b.0 as i64, b.1 as i64);
        let (dx, dy) = ((x1 - x).abs(), -(y1 - y).abs());
        let (sx, sy) = (if x < x1 { 1 } else { -1 }, if y < y1 { 1 } else { -1 });
        let mut err = dx + dy;
        loop {
            let i = y as usize * GRID + x as usize;
            if x == x1 && y == y1 {
                if end == CellState::Occupied || self.grid[i] != CellState::Occupied {
                    self.grid[i] = end;
                }
                break;
            }
            if self.grid[i] != CellState::Occupied {
                self.grid[i] = CellState::Free;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Adds one depth hit `p` (x, y, z in metres, y up from the floor) seen from `eye`
    /// (x, z): a hit below `floor_m` is floor (the ray to it is free), one between
    /// `floor_m` and [`OBSTACLE_TOP_M`] an obstacle; higher ones are ignored.
    pub fn add_hit(&mut self, eye: [f32; 2], p: [f32; 3], floor_m: f32) {
        let to = [p[0], p[2]];
        if p[1] < floor_m {
            self.carve(eye, to, CellState::Free);
        } else if p[1] < OBSTACLE_TOP_M {
            self.carve(eye, to, CellState::Occupied);
        }
    }

    /// Adds depth samples (`u`, `v`, `z`: a point of `view`'s image and its depth along
    /// the view axis in metres), each finite one within `max_range_m` lifted through
    /// `view` and added by [`OccupancyMap::add_hit`] with floor band `floor_m`.
    pub fn add_samples(
        &mut self,
        view: &View,
        samples: impl IntoIterator<Item = (f32, f32, f32)>,
        max_range_m: f32,
        floor_m: f32,
    ) {
        for (u, v, z) in samples {
            if z.is_finite() && z <= max_range_m {
                self.add_hit(view.eye_xz(), view.lift(u, v, z), floor_m);
            }
        }
    }

    /// Adds a camera depth image seen through `view` to the map: every 50th of its width
    /// in rows and columns (every 6th pixel of a 300 px frame), each within
    /// [`MAX_RANGE_M`] ([`OccupancyMap::add_samples`]).
    pub fn add_depth_image(&mut self, view: &View, frame: &Frame, floor_m: f32) {
        let (w, h) = (frame.width as usize, frame.height as usize);
        let step = (w / 50).max(1);
        let samples = (0..h).step_by(step).flat_map(|v| {
            (0..w)
                .step_by(step)
                .map(move |u| (u as f32 + 0.5, v as f32 + 0.5, frame.depth[v * w + u]))
        });
        self.add_samples(view, samples, MAX_RANGE_M, floor_m);
    }

    /// Marks the cell 0.3 m ahead of `pose` as an obstacle (where a MoveAhead was blocked).
    pub fn mark_blocked(&mut self, pose: &Pose) {
        let (s, c) = (pose.yaw_deg() as f32).to_radians().sin_cos();
        let ahead = [pose.x() + 0.3 * s, pose.z() + 0.3 * c];
        if let Some((cc, rr)) = self.cell(ahead) {
            self.grid[rr * GRID + cc] = CellState::Occupied;
        }
    }

    /// Whether an obstacle lies within [`CLEARANCE`] cells of cell (`c`, `r`).
    fn near_obstacle(&self, c: usize, r: usize) -> bool {
        (r.saturating_sub(CLEARANCE)..=(r + CLEARANCE).min(GRID - 1)).any(|rr| {
            (c.saturating_sub(CLEARANCE)..=(c + CLEARANCE).min(GRID - 1))
                .any(|cc| self.grid[rr * GRID + cc] == CellState::Occupied)
        })
    }

    /// Whether cell (`c`, `r`) is free and borders an unknown cell.
    fn is_frontier(&self, c: usize, r: usize) -> bool {
        self.grid[r * GRID + c] == CellState::Free
            && NEIGHBOURS.iter().any(|(dc, dr)| {
                let (cc, rr) = (c as i64 + dc, r as i64 + dr);
                cc >= 0
                    && rr >= 0
                    && (cc as usize) < GRID
                    && (rr as usize) < GRID
                    && self.grid[rr as usize * GRID + cc as usize] == CellState::Unknown
            })
    }

    /// A waypoint about 0.5 m along the breadth-first path from `pose` over traversable
    /// cells (free, or also unknown when `through_unknown`; no obstacle within
    /// [`CLEARANCE`] cells) to the nearest cell for which `goal(c, r, centre)` holds; None
    /// when none is reachable.
    pub fn waypoint(
        &self,
        pose: &Pose,
        through_unknown: bool,
        goal: impl Fn(usize, usize, [f32; 2]) -> bool,
    ) -> Option<[f32; 2]> {
        let start = self.cell([pose.x(), pose.z()])?;
        let mut prev = vec![u32::MAX; GRID * GRID];
        let s = start.1 * GRID + start.0;
        prev[s] = s as u32;
        let mut q = VecDeque::from([s]);
        while let Some(i) = q.pop_front() {
            let (c, r) = (i % GRID, i / GRID);
            if goal(c, r, self.centre(c, r)) {
                // Walk back to the cell about 0.5 m from the start along the path.
                let mut path = vec![i];
                let mut k = i;
                while prev[k] as usize != k {
                    k = prev[k] as usize;
                    path.push(k);
                }
                path.reverse();
                let j = path[path.len().min(6) - 1];
                return Some(self.centre(j % GRID, j / GRID));
            }
            for (dc, dr) in NEIGHBOURS {
                let (cc, rr) = (c as i64 + dc, r as i64 + dr);
                if cc < 0 || rr < 0 || cc as usize >= GRID || rr as usize >= GRID {
                    continue;
                }
                let j = rr as usize * GRID + cc as usize;
                let open = match self.grid[j] {
                    CellState::Free => true,
                    CellState::Unknown => through_unknown,
                    CellState::Occupied => false,
                };
                if prev[j] == u32::MAX && open && !self.near_obstacle(cc as usize, rr as usize) {
                    prev[j] = i as u32;
                    q.push_back(j);
                }
            }
        }
        None
    }

    /// A waypoint toward the nearest frontier more than 0.75 m from `pose` (over free
    /// cells only), as [`OccupancyMap::waypoint`].
    pub fn frontier_waypoint(&self, pose: &Pose) -> Option<[f32; 2]> {
        self.waypoint(pose, false, |c, r, p| {
            self.is_frontier(c, r) && (p[0] - pose.x()).hypot(p[1] - pose.z()) > 0.75
        })
    }

    /// The step toward the nearest frontier ([`OccupancyMap::frontier_waypoint`]); with
    /// none left, a move or turn drawn from `rng`.
    pub fn toward_frontier(&self, pose: &Pose, rng: &mut impl rand::Rng) -> Action {
        use rand::RngExt;
        match self.frontier_waypoint(pose) {
            Some(wp) => steer(pose, wp),
            None => {
                [Action::MoveAhead, Action::RotateLeft, Action::RotateRight][rng.random_range(0..3)]
            }
        }
    }
}

/// A camera at a pose, for lifting the points of its `w` × `h` image to the world: the
/// focal length, the eye and the camera's axes, computed once a frame.
#[derive(Clone, Copy, Debug)]
pub struct View {
    f: f32,
    w: f32,
    h: f32,
    eye: [f32; 3],
    axes: ([f32; 3], [f32; 3], [f32; 3]),
}

impl View {
    /// The view of a camera `cam` at `pose` whose image is `w` × `h` pixels.
    pub fn new(cam: &CameraConfig, pose: &Pose, w: f32, h: f32) -> View {
        View {
            f: (h / 2.0) / (cam.vfov_deg.to_radians() / 2.0).tan(),
            w,
            h,
            eye: [pose.x(), cam.eye_height_m, pose.z()],
            axes: pose.camera_axes(),
        }
    }

    /// The eye's (x, z).
    pub fn eye_xz(&self) -> [f32; 2] {
        [self.eye[0], self.eye[2]]
    }

    /// The point at pixel (`u`, `v`), `z` metres along the view axis, in the world (x, y,
    /// z; y up from the floor).
    pub fn lift(&self, u: f32, v: f32, z: f32) -> [f32; 3] {
        let (fwd, right, up) = self.axes;
        let eye = self.eye;
        let xc = (u - self.w / 2.0) * z / self.f;
        let yc = (self.h / 2.0 - v) * z / self.f;
        [
            eye[0] + xc * right[0] + yc * up[0] + z * fwd[0],
            eye[1] + xc * right[1] + yc * up[1] + z * fwd[1],
            eye[2] + xc * right[2] + yc * up[2] + z * fwd[2],
        ]
    }
}

/// How a frontier explorer starts: the camera to [`LOOK_DEG`] down (one look a step), then
/// one full turn to the right on the spot, counted in `spun`; None once both are done.
pub fn look_around(pose: &Pose, spun: &mut u32) -> Option<Action> {
    if pose.horizon_deg() != LOOK_DEG {
        Some(if pose.horizon_deg() < LOOK_DEG {
            Action::LookDown
        } else {
            Action::LookUp
        })
    } else if *spun < YAWS as u32 {
        *spun += 1;
        Some(Action::RotateRight)
    } else {
        None
    }
}

/// The action that steers an agent at `pose` toward `target` (x, z): MoveAhead when the
/// nearest of the twelve headings points at it, else the shorter turn.
pub fn steer(pose: &Pose, target: [f32; 2]) -> Action {
    let d = heading_offset(pose, target);
    match d {
        0 => Action::MoveAhead,
        1..=6 => Action::RotateRight,
        _ => Action::RotateLeft,
    }
}

/// How many 30° turns to the right (0..12) the heading nearest to `target` is from the
/// agent's.
pub fn heading_offset(pose: &Pose, target: [f32; 2]) -> usize {
    let want = (target[0] - pose.x())
        .atan2(target[1] - pose.z())
        .to_degrees()
        .rem_euclid(360.0);
    let k = ((want / 30.0).round() as usize) % YAWS;
    (k + YAWS - pose.yaw as usize) % YAWS
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_floor_hit_frees_the_ray_and_an_obstacle_blocks_the_path() {
        let mut m = OccupancyMap::new();
        m.reset([0.0, 0.0]);
        let pose = Pose::from_metres(0.0, 0.0, 0.0, 30.0);
        // Floor straight ahead out to 3 m, then a wall across at 2 m.
        for x in -10..=10 {
            m.add_hit([0.0, 0.0], [x as f32 * 0.1, 0.0, 3.0], 0.1);
        }
        assert_eq!(m.state([0.0, 1.0]), CellState::Free);
        assert_eq!(m.state([0.0, 5.0]), CellState::Unknown);
        let ahead = m.frontier_waypoint(&pose).unwrap();
        assert!(ahead[1] > 0.3, "{ahead:?}");
        assert_eq!(steer(&pose, ahead), Action::MoveAhead);
        for x in -30..=30 {
            m.add_hit([0.0, 0.0], [x as f32 * 0.1, 1.0, 2.0], 0.1);
        }
        assert_eq!(m.state([0.0, 2.0]), CellState::Occupied);
        // Over free cells only, nothing beyond the wall is reachable.
        let beyond = |_: usize, _: usize, p: [f32; 2]| p[1] > 2.5;
        assert!(m.waypoint(&pose, false, beyond).is_none());
        // Through unknown cells, around the wall's end, it is.
        assert!(m.waypoint(&pose, true, beyond).is_some());
        // A blocked move marks the cell ahead.
        m.mark_blocked(&pose);
        assert_eq!(m.state([0.0, 0.3]), CellState::Occupied);
    }

    #[test]
    fn looking_around_sets_the_camera_then_turns_once() {
        let mut spun = 0;
        let up = Pose::from_metres(0.0, 0.0, 0.0, 0.0);
        assert_eq!(look_around(&up, &mut spun), Some(Action::LookDown));
        let down = Pose::from_metres(0.0, 0.0, 0.0, 60.0);
        assert_eq!(look_around(&down, &mut spun), Some(Action::LookUp));
        let level = Pose::from_metres(0.0, 0.0, 0.0, 30.0);
        for _ in 0..YAWS {
            assert_eq!(look_around(&level, &mut spun), Some(Action::RotateRight));
        }
        assert_eq!(look_around(&level, &mut spun), None);
        assert_eq!(spun, YAWS as u32);
    }

    #[test]
    fn steering_takes_the_shorter_turn() {
        let pose = Pose::from_metres(0.0, 0.0, 0.0, 0.0);
        assert_eq!(steer(&pose, [0.0, 2.0]), Action::MoveAhead);
        assert_eq!(steer(&pose, [2.0, 0.1]), Action::RotateRight);
        assert_eq!(steer(&pose, [-2.0, 0.1]), Action::RotateLeft);
        assert_eq!(heading_offset(&pose, [0.0, -2.0]), 6);
    }

    #[test]
    fn a_lifted_centre_pixel_lies_along_the_view_axis() {
        let cam = CameraConfig::with_size(100, 100);
        let pose = Pose::from_metres(1.0, 2.0, 90.0, 0.0);
        let p = View::new(&cam, &pose, 100.0, 100.0).lift(50.0, 50.0, 3.0);
        assert!(
            (p[0] - 4.0).abs() < 1e-4 && (p[2] - 2.0).abs() < 1e-4,
            "{p:?}"
        );
        assert!((p[1] - cam.eye_height_m).abs() < 1e-4);
    }
}
