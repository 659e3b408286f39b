//! The A* expert that imitation learning copies: the shortest action sequence from a start
//! pose to a pose from which a satisfying object has at least one pixel in the frame and its
//! centre within 1.5 m (planar), then Done.
//!
//! The official DDN trajectory-collection code was never released; this replaces it. The
//! search runs over poses (x, z, yaw, horizon) with the six actions at unit cost (Done is
//! the last action, added once a goal pose is reached). The heuristic is the breadth-first
//! number of MoveAheads from the pose's position to the nearest position within 1.5 m of a
//! target: every goal pose stands on such a position and every action moves at most one
//! MoveAhead, so it never overestimates (a test checks A* against a plain breadth-first
//! search). Whether a pose sees a target is decided by rendering its instance ids with the
//! expert's camera (64×64 by default, cheaper than the agent's 300×300; the judge uses the
//! agent's frame), after a cheap frustum test on the target's bounding sphere.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

use ddn_metrics::BBox;
use serde::{Deserialize, Serialize};

use crate::action::{Action, LATTICE_M, Pose};
use crate::embedded::PreparedHouse;
use crate::error::Result;
use crate::render::{CameraConfig, Renderer};
use crate::sim::VISIBILITY_M;

/// Settings of the expert.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertConfig {
    /// The camera of the goal test.
    pub camera: CameraConfig,
    /// Most actions in a plan, Done included (DDN's step limit).
    pub max_steps: u32,
    /// Most poses expanded before the search gives up.
    pub max_expansions: usize,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            camera: CameraConfig::with_size(64, 64),
            max_steps: crate::sim::MAX_STEPS,
            max_expansions: 400_000,
        }
    }
}

/// An expert trajectory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// The actions, ending with Done.
    pub actions: Vec<Action>,
    /// The poses: the start, then one after each action before Done.
    pub poses: Vec<Pose>,
    /// The target object (index into `house.objects`) seen at the end.
    pub target: usize,
    /// Its box in the expert's (64×64) frame at the end.
    pub target_box: BBox,
    /// Planar path length in metres (0.25 m per MoveAhead).
    pub path_m: f32,
}

/// Why no plan exists.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoPlan {
    /// The start is not on free floor.
    BadStart,
    /// No target object has a reachable position within 1.5 m.
    NoReachableTarget,
    /// Positions are reachable but no pose there sees a target (for example, every egg is in
    /// the fridge).
    NeverVisible,
    /// Every goal is further than the step limit.
    TooFar,
}

/// Work counters of an expert, for reports and tuning.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExpertStats {
    /// Searches run.
    pub searches: u64,
    /// Poses expanded.
    pub expansions: u64,
    /// Goal tests that rendered a frame.
    pub renders: u64,
}

/// The A* expert, with its goal-test renderer.
#[derive(Clone, Debug)]
pub struct Expert {
    cfg: ExpertConfig,
    stats: ExpertStats,
    renderer: Renderer,
    tan_h: f32,
    tan_v: f32,
}

type Key = (i32, i32, u8, i8);

/// A fast, deterministic hasher for small integer keys (the multiply-rotate of rustc's
/// FxHash): SipHash was a tenth of the search time.
#[derive(Default, Clone, Copy)]
struct Fx(u64);

impl std::hash::Hasher for Fx {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(u64::from(*b));
        }
    }
    fn write_u8(&mut self, i: u8) {
        self.write_u64(u64::from(i));
    }
    fn write_i8(&mut self, i: i8) {
        self.write_u64(i as u64);
    }
    fn write_i32(&mut self, i: i32) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

type FxMap<K, V> = HashMap<K, V, std::hash::BuildHasherDefault<Fx>>;

/// Search bookkeeping: best cost and the (state, action) it came from.
type Parents = FxMap<Key, (u32, Option<(Key, Action)>)>;

impl Expert {
    /// An expert with `cfg`.
    pub fn new(cfg: ExpertConfig) -> Result<Expert> {
        let renderer = Renderer::new(cfg.camera)?;
        let tan_v = (cfg.camera.vfov_deg.to_radians() / 2.0).tan();
        let tan_h = tan_v * cfg.camera.width as f32 / cfg.camera.height as f32;
        Ok(Expert {
            stats: ExpertStats::default(),
            renderer,
            cfg,
            tan_h,
            tan_v,
        })
    }

    /// The settings.
    pub fn config(&self) -> &ExpertConfig {
        &self.cfg
    }

    /// Work done so far.
    pub fn stats(&self) -> ExpertStats {
        self.stats
    }

    /// Whether `targets` could be in the view of `pose` (bounding spheres against the
    /// frustum, generously).
    fn may_see(&self, prepared: &PreparedHouse, pose: &Pose, targets: &[usize]) -> bool {
        may_see(
            self.cfg.camera.eye_height_m,
            self.tan_h,
            self.tan_v,
            prepared,
            pose,
            targets,
        )
    }
    /// The first target (and its box) with pixels in the view of `pose`, if any is within
    /// 1.5 m (planar) and visible.
    pub fn sees(
        &mut self,
        prepared: &PreparedHouse,
        pose: &Pose,
        targets: &[usize],
    ) -> Option<(usize, BBox)> {
        let near: Vec<usize> = targets
            .iter()
            .copied()
            .filter(|&t| {
                let o = &prepared.house.objects[t];
                let (dx, dz) = (o.center[0] - pose.x(), o.center[2] - pose.z());
                (dx * dx + dz * dz).sqrt() <= VISIBILITY_M
            })
            .collect();
        if near.is_empty() || !self.may_see(prepared, pose, &near) {
            return None;
        }
        self.stats.renders += 1;
        // Render only where the near targets can appear.
        let mut rect = [i32::MAX, i32::MAX, i32::MIN, i32::MIN];
        let mut full = false;
        for &t in &near {
            match self.renderer.object_rect(&prepared.scene, pose, t) {
                Some(q) if q[0] > q[2] || q[1] > q[3] => {}
                Some(q) => {
                    rect = [
                        rect[0].min(q[0]),
                        rect[1].min(q[1]),
                        rect[2].max(q[2]),
                        rect[3].max(q[3]),
                    ];
                }
                None => full = true,
            }
        }
        if full {
            rect = [0, 0, i32::MAX, i32::MAX];
        } else if rect[0] > rect[2] || rect[1] > rect[3] {
            return None;
        }
        // Ids only, inside the targets' rectangle: outside it no target can have a pixel.
        // Instance id k + 1 is object k; stop at the first target pixel in raster order.
        let window = self.renderer.render_ids(&prepared.scene, pose, rect);
        let hit = window
            .pixels()
            .find_map(|(_, _, id)| near.iter().copied().find(|&t| id as usize == t + 1))?;
        window.detection(hit as u16 + 1).map(|d| (hit, d.bbox))
    }

    /// Plans from `start` to a pose that sees one of `targets` (indices into
    /// `house.objects`), by A*.
    ///
    /// Looks commute with moves and turns (they change neither position nor yaw), so an
    /// optimal plan can do its looks last: the search runs over (position, yaw) only, and
    /// reaching one costs its path plus the looks to the nearest horizon that sees a target.
    /// It stops when no open state can beat the best plan found.
    pub fn plan(
        &mut self,
        prepared: &PreparedHouse,
        start: Pose,
        targets: &[usize],
    ) -> std::result::Result<Plan, NoPlan> {
        self.stats.searches += 1;
        let nav = &prepared.nav;
        if !nav.admits(&start) {
            return Err(NoPlan::BadStart);
        }
        // Objects shut inside a solid part of their parent (eggs in a fridge) can never have
        // a pixel: leave them out, and stop at once if nothing else is left.
        let visible_targets: Vec<usize> = targets
            .iter()
            .copied()
            .filter(|&t| !enclosed(&prepared.house, t))
            .collect();
        if visible_targets.is_empty() {
            return Err(NoPlan::NeverVisible);
        }
        let targets = &visible_targets[..];
        let h_moves = self.goal_distances(prepared, start, targets)?;
        let budget = self.cfg.max_steps.saturating_sub(1);
        let (eye_h, tan_h, tan_v) = (self.cfg.camera.eye_height_m, self.tan_h, self.tan_v);
        let horizons: Vec<i8> = {
            let mut v = vec![-30i8, 0, 30, 60];
            v.sort_by_key(|h| ((*h as i32 - start.horizon as i32).abs(), *h));
            v
        };
        let looks = |h: i8| (h as i32 - start.horizon as i32).unsigned_abs() / 30;
        let h = |ix: i32, iz: i32, yaw: u8| -> u32 {
            match h_moves.moves(ix, iz) {
                Some(0) => {
                    let any = horizons.iter().any(|&hz| {
                        may_see(
                            eye_h,
                            tan_h,
                            tan_v,
                            prepared,
                            &Pose {
                                ix,
                                iz,
                                yaw,
                                horizon: hz,
                            },
                            targets,
                        )
                    });
                    u32::from(!any)
                }
                Some(m) => m,
                None => u32::MAX / 4,
            }
        };
        type K3 = (i32, i32, u8);
        let mut g: FxMap<K3, (u32, Option<(K3, Action)>)> = FxMap::default();
        let mut open = BinaryHeap::new();
        let s0 = (start.ix, start.iz, start.yaw);
        g.insert(s0, (0, None));
        open.push(Reverse((h(s0.0, s0.1, s0.2), Reverse(0u32), s0)));
        let mut best: Option<(u32, K3, i8, usize, BBox)> = None;
        let mut expansions = 0usize;
        while let Some(Reverse((f, Reverse(gc), k))) = open.pop() {
            if g.get(&k).is_some_and(|e| e.0 < gc) {
                continue;
            }
            if best.as_ref().is_some_and(|b| f >= b.0) || f > budget {
                break;
            }
            // Terminal: the cheapest horizon from here that sees a target.
            if h_moves.moves(k.0, k.1) == Some(0) {
                for &hz in &horizons {
                    let cost = gc + looks(hz);
                    if cost > budget || best.as_ref().is_some_and(|b| cost >= b.0) {
                        break;
                    }
                    let pose = Pose {
                        ix: k.0,
                        iz: k.1,
                        yaw: k.2,
                        horizon: hz,
                    };
                    if let Some((t, bb)) = self.sees(prepared, &pose, targets) {
                        best = Some((cost, k, hz, t, bb));
                        break;
                    }
                }
            }
            expansions += 1;
            self.stats.expansions += 1;
            if expansions > self.cfg.max_expansions {
                break;
            }
            let pose = Pose {
                ix: k.0,
                iz: k.1,
                yaw: k.2,
                horizon: start.horizon,
            };
            for a in [Action::MoveAhead, Action::RotateLeft, Action::RotateRight] {
                if a == Action::MoveAhead && !nav.can_move(k.0, k.1, k.2) {
                    continue;
                }
                let Some(n) = pose.after(a) else { continue };
                let nk = (n.ix, n.iz, n.yaw);
                let ng = gc + 1;
                if g.get(&nk).is_none_or(|e| ng < e.0) {
                    g.insert(nk, (ng, Some((k, a))));
                    let f = ng + h(nk.0, nk.1, nk.2);
                    if f <= budget {
                        open.push(Reverse((f, Reverse(ng), nk)));
                    }
                }
            }
        }
        let Some((_, end, hz, target, bbox)) = best else {
            return Err(
                if expansions > self.cfg.max_expansions || h(s0.0, s0.1, s0.2) > budget {
                    NoPlan::TooFar
                } else {
                    NoPlan::NeverVisible
                },
            );
        };
        // Walk back the (position, yaw) path, then append the looks and Done.
        let mut actions = Vec::new();
        let mut k = end;
        while let Some((prev, a)) = g.get(&k).and_then(|e| e.1) {
            actions.push(a);
            k = prev;
        }
        actions.reverse();
        let mut poses = vec![start];
        let mut p = start;
        for a in &actions {
            p = p.after(*a).unwrap_or(p);
            poses.push(p);
        }
        while p.horizon != hz {
            let a = if p.horizon < hz {
                Action::LookDown
            } else {
                Action::LookUp
            };
            p = p.after(a).unwrap_or(p);
            actions.push(a);
            poses.push(p);
        }
        let moves = actions.iter().filter(|a| **a == Action::MoveAhead).count();
        actions.push(Action::Done);
        Ok(Plan {
            actions,
            poses,
            target,
            target_box: bbox,
            path_m: moves as f32 * crate::action::MOVE_M,
        })
    }

    /// Move counts to the nearest position within 1.5 m of a target that the start reaches.
    fn goal_distances(
        &self,
        prepared: &PreparedHouse,
        start: Pose,
        targets: &[usize],
    ) -> std::result::Result<crate::nav::Distances, NoPlan> {
        let nav = &prepared.nav;
        let reach = nav.distances_from(start.ix, start.iz);
        let r_ticks = (VISIBILITY_M / LATTICE_M).ceil() as i32;
        let mut goals_xy = Vec::new();
        for &t in targets {
            let o = &prepared.house.objects[t];
            let (cx, cz) = (
                (o.center[0] / LATTICE_M).round() as i32,
                (o.center[2] / LATTICE_M).round() as i32,
            );
            for iz in cz - r_ticks..=cz + r_ticks {
                for ix in cx - r_ticks..=cx + r_ticks {
                    let (dx, dz) = (
                        ix as f32 * LATTICE_M - o.center[0],
                        iz as f32 * LATTICE_M - o.center[2],
                    );
                    if (dx * dx + dz * dz).sqrt() <= VISIBILITY_M && reach.moves(ix, iz).is_some() {
                        goals_xy.push((ix, iz));
                    }
                }
            }
        }
        if goals_xy.is_empty() {
            return Err(NoPlan::NoReachableTarget);
        }
        Ok(nav.distances_to(goals_xy))
    }

    /// A plain breadth-first search over full poses (x, z, yaw, horizon) with all five
    /// actions and no heuristic: the independent reference the tests hold [`Expert::plan`]
    /// to. Much slower.
    pub fn plan_bfs(
        &mut self,
        prepared: &PreparedHouse,
        start: Pose,
        targets: &[usize],
    ) -> std::result::Result<Plan, NoPlan> {
        self.search(prepared, start, targets)
    }

    fn search(
        &mut self,
        prepared: &PreparedHouse,
        start: Pose,
        targets: &[usize],
    ) -> std::result::Result<Plan, NoPlan> {
        self.stats.searches += 1;
        if !prepared.nav.admits(&start) {
            return Err(NoPlan::BadStart);
        }
        self.goal_distances(prepared, start, targets)?;
        let budget = self.cfg.max_steps.saturating_sub(1);
        let key = |p: &Pose| -> Key { (p.ix, p.iz, p.yaw, p.horizon) };
        let mut g: Parents = FxMap::default();
        let mut frontier = std::collections::VecDeque::from([start]);
        g.insert(key(&start), (0, None));
        while let Some(pose) = frontier.pop_front() {
            let k = key(&pose);
            let gc = g.get(&k).map_or(0, |e| e.0);
            if let Some((target, bbox)) = self.sees(prepared, &pose, targets) {
                return Ok(reconstruct(&g, k, target, bbox));
            }
            if gc >= budget {
                continue;
            }
            for a in [
                Action::MoveAhead,
                Action::RotateLeft,
                Action::RotateRight,
                Action::LookUp,
                Action::LookDown,
            ] {
                if a == Action::MoveAhead && !prepared.nav.can_move(pose.ix, pose.iz, pose.yaw) {
                    continue;
                }
                let Some(n) = pose.after(a) else { continue };
                if let std::collections::hash_map::Entry::Vacant(e) = g.entry(key(&n)) {
                    e.insert((gc + 1, Some((k, a))));
                    frontier.push_back(n);
                }
            }
        }
        Err(NoPlan::NeverVisible)
    }
}

/// Whether object `i` lies entirely inside one solid part box of its parent, so that no
/// view can show it (the renderer draws every part as a closed box).
pub fn enclosed(house: &crate::house::House, i: usize) -> bool {
    let o = &house.objects[i];
    let Some(p) = o.parent.map(|k| &house.objects[k]) else {
        return false;
    };
    let (y0, _) = p.y_range();
    let (s, c) = p.yaw_deg.to_radians().sin_cos();
    // The child's corners in the parent's unit-cube coordinates.
    let (cs, cc) = o.yaw_deg.to_radians().sin_cos();
    let mut corners = Vec::with_capacity(8);
    for sx in [-0.5f32, 0.5] {
        for sy in [-0.5f32, 0.5] {
            for sz in [-0.5f32, 0.5] {
                let (lx, lz) = (sx * o.size[0], sz * o.size[2]);
                let wx = o.center[0] + lx * cc + lz * cs;
                let wz = o.center[2] - lx * cs + lz * cc;
                let wy = o.center[1] + sy * o.size[1];
                let (dx, dz) = (wx - p.center[0], wz - p.center[2]);
                // Inverse of the parent's rotation: local x = d·(cos, -sin), z = d·(sin, cos).
                let (px, pz) = (dx * c - dz * s, dx * s + dz * c);
                corners.push([
                    px / p.size[0] + 0.5,
                    (wy - y0) / p.size[1],
                    pz / p.size[2] + 0.5,
                ]);
            }
        }
    }
    crate::shapes::parts(p.object_type).iter().any(|part| {
        corners
            .iter()
            .all(|q| (0..3).all(|k| q[k] > part.min[k] && q[k] < part.max[k]))
    })
}

/// Whether one of `targets` could be in the view of `pose` (bounding spheres against the
/// frustum, generously).
fn may_see(
    eye_h: f32,
    tan_h: f32,
    tan_v: f32,
    prepared: &PreparedHouse,
    pose: &Pose,
    targets: &[usize],
) -> bool {
    let eye = [pose.x(), eye_h, pose.z()];
    let (fwd, right, up) = pose.camera_axes();
    targets.iter().any(|&t| {
        let o = &prepared.house.objects[t];
        let d = [
            o.center[0] - eye[0],
            o.center[1] - eye[1],
            o.center[2] - eye[2],
        ];
        let dot = |a: [f32; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        let (x, y, z) = (dot(right), dot(up), dot(fwd));
        let r = 0.5 * (o.size[0].powi(2) + o.size[1].powi(2) + o.size[2].powi(2)).sqrt();
        // A sphere of radius r touches the frustum plane x = tan·z when x − tan·z ≤ r·√(1+tan²).
        let (kx, ky) = ((1.0 + tan_h * tan_h).sqrt(), (1.0 + tan_v * tan_v).sqrt());
        z > -r && x.abs() <= tan_h * z.max(0.0) + r * kx && y.abs() <= tan_v * z.max(0.0) + r * ky
    })
}

fn reconstruct(g: &Parents, end: Key, target: usize, bbox: BBox) -> Plan {
    let mut actions = Vec::new();
    let mut poses = Vec::new();
    let mut k = end;
    loop {
        poses.push(Pose {
            ix: k.0,
            iz: k.1,
            yaw: k.2,
            horizon: k.3,
        });
        match g.get(&k).and_then(|e| e.1) {
            Some((prev, a)) => {
                actions.push(a);
                k = prev;
            }
            None => break,
        }
    }
    actions.reverse();
    poses.reverse();
    let moves = actions.iter().filter(|a| **a == Action::MoveAhead).count();
    actions.push(Action::Done);
    Plan {
        actions,
        poses,
        target,
        target_box: bbox,
        path_m: moves as f32 * crate::action::MOVE_M,
    }
}
