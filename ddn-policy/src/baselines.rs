//! Baselines: random, the A*-following oracle, and frontier-based exploration with an
//! oracle recognizer (FBE*).

use std::collections::VecDeque;

use ddn_metrics::BBox;
use ddn_sim_bridge::action::{LOOK_DEG, YAWS};
use ddn_sim_bridge::{Action, CameraConfig, Frame, Observation, Pose, VISIBILITY_M};

use crate::error::PolicyError;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::agent::{Agent, Oracle, Task};

/// Uniform over the six actions; at Done, a box chosen uniformly among the instances with
/// pixels in the frame. Seeded: the same seed gives the same episode.
#[derive(Clone, Debug)]
pub struct RandomAgent {
    rng: ChaCha8Rng,
}

impl RandomAgent {
    /// A random agent drawing from its own ChaCha8 stream.
    pub fn new(seed: u64) -> RandomAgent {
        RandomAgent {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Agent for RandomAgent {
    type Error = PolicyError;
    fn name(&self) -> &str {
        "random"
    }
    fn reset(&mut self, _task: &Task<'_>) -> Result<(), PolicyError> {
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        Ok(Action::ALL[self.rng.random_range(0..Action::ALL.len())])
    }
    fn select_box(
        &mut self,
        _obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        let det = frame.detections();
        Ok((!det.is_empty()).then(|| det[self.rng.random_range(0..det.len())].bbox))
    }
    fn uses_frames(&self) -> bool {
        false
    }
}

/// What a starred baseline keeps of the oracle facts: the house and the targets, to
/// recognise a target in view and name its box.
#[derive(Clone, Debug, Default)]
struct Recognizer {
    house: Option<std::sync::Arc<ddn_sim_bridge::House>>,
    targets: Vec<usize>,
}

impl Recognizer {
    /// Takes the facts of `task`, or the error that says the runner gave none; returns them
    /// for the rest of the agent's reset.
    fn reset<'a>(
        &mut self,
        task: &Task<'a>,
        agent: &'static str,
    ) -> Result<Oracle<'a>, PolicyError> {
        let oracle = task.oracle.ok_or(PolicyError::NoOracle(agent))?;
        self.house = Some(oracle.house.clone());
        self.targets = oracle.targets.to_vec();
        Ok(oracle)
    }

    /// The box a recognizer names: the target detection with most pixels among the targets
    /// within 1.5 m (planar) of the agent.
    fn target_box(&self, pose: &Pose, frame: &Frame) -> Option<BBox> {
        let house = self.house.as_deref()?;
        frame
            .detections()
            .into_iter()
            .filter(|d| self.targets.contains(&d.object))
            .filter(|d| {
                let o = &house.objects[d.object];
                let (dx, dz) = (o.center[0] - pose.x(), o.center[2] - pose.z());
                (dx * dx + dz * dz).sqrt() <= VISIBILITY_M
            })
            .max_by_key(|d| (d.pixels, std::cmp::Reverse(d.object)))
            .map(|d| d.bbox)
    }
}

/// Follows the A* expert's actions and names the true box: the upper bound (privileged).
#[derive(Clone, Debug, Default)]
pub struct OracleAgent {
    plan: VecDeque<Action>,
    recognizer: Recognizer,
}

impl OracleAgent {
    /// A new oracle.
    pub fn new() -> OracleAgent {
        OracleAgent::default()
    }
}

impl Agent for OracleAgent {
    type Error = PolicyError;
    fn name(&self) -> &str {
        "oracle"
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        let oracle = self.recognizer.reset(task, "oracle")?;
        self.plan = oracle.expert_actions.iter().copied().collect();
        Ok(())
    }
    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        Ok(self.plan.pop_front().unwrap_or(Action::Done))
    }
    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(self.recognizer.target_box(&obs.pose, frame))
    }
    fn uses_frames(&self) -> bool {
        false
    }
    fn privileged(&self) -> bool {
        true
    }
}

const CELL_M: f32 = 0.1;
const GRID: usize = 400; // 40 m × 40 m around the start
const UNKNOWN: u8 = 0;
const FREE: u8 = 1;
const OCCUPIED: u8 = 2;

/// Frontier-based exploration (Yamauchi 1997) on an occupancy map built from depth, with an
/// oracle recognizer that calls Done as soon as an object satisfying the demand has pixels
/// in the frame within 1.5 m — the paper's FBE*, privileged recognition and all.
///
/// The map is a 0.1 m grid: depth pixels (every 6th row and column) are lifted to 3-D,
/// floor hits and the rays to them mark free cells, hits between 0.05 m and 1.8 m mark
/// obstacles. The agent spins once, then walks a breadth-first path (over free cells at
/// least 0.2 m from any obstacle) to the nearest frontier, a free cell beside unknown ones.
#[derive(Clone, Debug)]
pub struct FbeAgent {
    cam: CameraConfig,
    grid: Vec<u8>,
    origin: [f32; 2],
    recognizer: Recognizer,
    spin: u32,
    last: Option<(Pose, Action)>,
    rng: ChaCha8Rng,
}

impl FbeAgent {
    /// An FBE* agent for frames from `cam`; `seed` breaks ties when no frontier is left.
    pub fn new(cam: CameraConfig, seed: u64) -> FbeAgent {
        FbeAgent {
            cam,
            grid: vec![UNKNOWN; GRID * GRID],
            origin: [0.0; 2],
            recognizer: Recognizer::default(),
            spin: 0,
            last: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn cell(&self, p: [f32; 2]) -> Option<(usize, usize)> {
        let c = ((p[0] - self.origin[0]) / CELL_M + GRID as f32 / 2.0).floor();
        let r = ((p[1] - self.origin[1]) / CELL_M + GRID as f32 / 2.0).floor();
        (c >= 0.0 && r >= 0.0 && (c as usize) < GRID && (r as usize) < GRID)
            .then_some((c as usize, r as usize))
    }

    fn centre(&self, c: usize, r: usize) -> [f32; 2] {
        [
            self.origin[0] + (c as f32 - GRID as f32 / 2.0 + 0.5) * CELL_M,
            self.origin[1] + (r as f32 - GRID as f32 / 2.0 + 0.5) * CELL_M,
        ]
    }

    fn carve(&mut self, from: [f32; 2], to: [f32; 2], end: u8) {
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
                if end == OCCUPIED || self.grid[i] != OCCUPIED {
                    self.grid[i] = end;
                }
                break;
            }
            if self.grid[i] != OCCUPIED {
                self.grid[i] = FREE;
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

    fn integrate(&mut self, pose: &Pose, frame: &Frame) {
        let (w, h) = (frame.width as usize, frame.height as usize);
        let f = (h as f32 / 2.0) / (self.cam.vfov_deg.to_radians() / 2.0).tan();
        let eye = [pose.x(), self.cam.eye_height_m, pose.z()];
        let (fwd, right, up) = pose.camera_axes();
        let step = (w / 50).max(1);
        for v in (0..h).step_by(step) {
            for u in (0..w).step_by(step) {
                let z = frame.depth[v * w + u];
                if !z.is_finite() || z > 6.0 {
                    continue;
                }
                let xc = (u as f32 + 0.5 - w as f32 / 2.0) * z / f;
                let yc = (h as f32 / 2.0 - v as f32 - 0.5) * z / f;
                let p = [
                    eye[0] + xc * right[0] + yc * up[0] + z * fwd[0],
                    eye[1] + xc * right[1] + yc * up[1] + z * fwd[1],
                    eye[2] + xc * right[2] + yc * up[2] + z * fwd[2],
                ];
                let to = [p[0], p[2]];
                if p[1] < 0.05 {
                    self.carve([eye[0], eye[2]], to, FREE);
                } else if p[1] < 1.8 {
                    self.carve([eye[0], eye[2]], to, OCCUPIED);
                }
            }
        }
    }

    /// The first step of a breadth-first path to the nearest frontier, as a waypoint.
    fn frontier_waypoint(&self, pose: &Pose) -> Option<[f32; 2]> {
        let start = self.cell([pose.x(), pose.z()])?;
        // Traversable: free and no obstacle within 2 cells (0.2 m).
        let near_obstacle = |c: usize, r: usize| {
            (r.saturating_sub(2)..=(r + 2).min(GRID - 1)).any(|rr| {
                (c.saturating_sub(2)..=(c + 2).min(GRID - 1))
                    .any(|cc| self.grid[rr * GRID + cc] == OCCUPIED)
            })
        };
        let mut prev = vec![u32::MAX; GRID * GRID];
        let s = start.1 * GRID + start.0;
        prev[s] = s as u32;
        let mut q = VecDeque::from([s]);
        while let Some(i) = q.pop_front() {
            let (c, r) = (i % GRID, i / GRID);
            let far = {
                let p = self.centre(c, r);
                (p[0] - pose.x()).hypot(p[1] - pose.z()) > 0.75
            };
            let frontier = self.grid[i] == FREE
                && [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)]
                    .iter()
                    .any(|(dc, dr)| {
                        let (cc, rr) = (c as i64 + dc, r as i64 + dr);
                        cc >= 0
                            && rr >= 0
                            && (cc as usize) < GRID
                            && (rr as usize) < GRID
                            && self.grid[rr as usize * GRID + cc as usize] == UNKNOWN
                    });
            if frontier && far {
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
            for (dc, dr) in [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)] {
                let (cc, rr) = (c as i64 + dc, r as i64 + dr);
                if cc < 0 || rr < 0 || cc as usize >= GRID || rr as usize >= GRID {
                    continue;
                }
                let j = rr as usize * GRID + cc as usize;
                if prev[j] == u32::MAX
                    && self.grid[j] == FREE
                    && !near_obstacle(cc as usize, rr as usize)
                {
                    prev[j] = i as u32;
                    q.push_back(j);
                }
            }
        }
        None
    }
}

impl Agent for FbeAgent {
    type Error = PolicyError;

    fn name(&self) -> &str {
        "fbe*"
    }

    fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
        self.recognizer.reset(task, "fbe*")?;
        self.grid.iter_mut().for_each(|g| *g = UNKNOWN);
        self.spin = 0;
        self.last = None;
        Ok(())
    }

    fn privileged(&self) -> bool {
        true
    }

    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        let pose = obs.pose;
        if self.last.is_none() {
            self.origin = [pose.x(), pose.z()];
        }
        let Some(frame) = obs.frame.as_deref() else {
            return Ok(Action::RotateRight); // no frames: nothing to map
        };
        // Oracle recognizer.
        if self.recognizer.target_box(&pose, frame).is_some() {
            return Ok(Action::Done);
        }
        self.integrate(&pose, frame);
        // A blocked move marks the cell ahead as an obstacle.
        if let Some((p, Action::MoveAhead)) = self.last
            && p == pose
        {
            let (s, c) = (pose.yaw_deg() as f32).to_radians().sin_cos();
            let ahead = [pose.x() + 0.3 * s, pose.z() + 0.3 * c];
            if let Some((cc, rr)) = self.cell(ahead) {
                self.grid[rr * GRID + cc] = OCCUPIED;
            }
        }
        let action = if pose.horizon_deg() != LOOK_DEG {
            if pose.horizon_deg() < LOOK_DEG {
                Action::LookDown
            } else {
                Action::LookUp
            }
        } else if self.spin < YAWS as u32 {
            self.spin += 1;
            Action::RotateRight
        } else if let Some(wp) = self.frontier_waypoint(&pose) {
            let want = (wp[0] - pose.x())
                .atan2(wp[1] - pose.z())
                .to_degrees()
                .rem_euclid(360.0);
            let k = ((want / 30.0).round() as usize) % YAWS;
            let d = (k + YAWS - pose.yaw as usize) % YAWS;
            match d {
                0 => Action::MoveAhead,
                1..=6 => Action::RotateRight,
                _ => Action::RotateLeft,
            }
        } else {
            [Action::MoveAhead, Action::RotateLeft, Action::RotateRight]
                [self.rng.random_range(0..3)]
        };
        self.last = Some((pose, action));
        Ok(action)
    }

    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, PolicyError> {
        Ok(self.recognizer.target_box(&obs.pose, frame))
    }
}
