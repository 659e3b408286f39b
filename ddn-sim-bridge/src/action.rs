//! Actions and poses, with DDN's AI2-THOR settings.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Grid step of positions in metres: AI2-THOR's `gridSize` in DDN is 0.25 m for moves, and
/// positions are snapped to a finer 0.05 m lattice after each move.
pub const LATTICE_M: f32 = 0.05;
/// MoveAhead distance in metres.
pub const MOVE_M: f32 = 0.25;
/// MoveAhead distance in lattice ticks.
pub const MOVE_TICKS: i32 = 5;
/// Rotation step in degrees.
pub const ROTATE_DEG: i32 = 30;
/// Look (camera pitch) step in degrees.
pub const LOOK_DEG: i32 = 30;
/// Lowest horizon (looking up), degrees. Positive horizons look down, as in AI2-THOR.
pub const HORIZON_MIN_DEG: i32 = -30;
/// Highest horizon (looking down), degrees.
pub const HORIZON_MAX_DEG: i32 = 60;
/// Number of distinct yaws (360 / 30).
pub const YAWS: usize = 12;

/// The six DDN actions. The discriminants are the official action indices
/// (`bc_train_check.json`: 0 MoveAhead … 5 Done).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Action {
    /// Move 0.25 m forward, all or nothing.
    MoveAhead = 0,
    /// Turn 30° to the left (counter-clockwise seen from above).
    RotateLeft = 1,
    /// Turn 30° to the right.
    RotateRight = 2,
    /// Pitch the camera 30° up.
    LookUp = 3,
    /// Pitch the camera 30° down.
    LookDown = 4,
    /// End the episode, claiming a satisfying object is in view.
    Done = 5,
}

impl Action {
    /// All actions, in index order.
    pub const ALL: [Action; 6] = [
        Action::MoveAhead,
        Action::RotateLeft,
        Action::RotateRight,
        Action::LookUp,
        Action::LookDown,
        Action::Done,
    ];

    /// The official index (0–5).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The action with the official index `i`.
    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }

    /// AI2-THOR's name of the action.
    pub const fn name(self) -> &'static str {
        match self {
            Action::MoveAhead => "MoveAhead",
            Action::RotateLeft => "RotateLeft",
            Action::RotateRight => "RotateRight",
            Action::LookUp => "LookUp",
            Action::LookDown => "LookDown",
            Action::Done => "Done",
        }
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The agent's pose: a position on the 0.05 m lattice, a yaw that is a multiple of 30° and
/// a camera horizon in {-30, 0, 30, 60} degrees.
///
/// Positions are integers in lattice ticks of world coordinates (x = `ix` · 0.05 m), so
/// repeated moves never drift. Yaw 0 faces +z and 90 faces +x (AI2-THOR's `rotation.y`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Pose {
    /// x in lattice ticks.
    pub ix: i32,
    /// z in lattice ticks.
    pub iz: i32,
    /// Yaw index, `0..12`, in steps of 30°.
    pub yaw: u8,
    /// Horizon in degrees: -30, 0, 30 or 60.
    pub horizon: i8,
}

impl Pose {
    /// A pose from metres and degrees, snapped to the lattice (half away from zero), the
    /// yaw rounded to the nearest 30° and the horizon to the nearest allowed value.
    pub fn from_metres(x: f32, z: f32, yaw_deg: f32, horizon_deg: f32) -> Pose {
        let yaw = (yaw_deg / ROTATE_DEG as f32)
            .round()
            .rem_euclid(YAWS as f32) as u8;
        let h = ((horizon_deg / LOOK_DEG as f32).round() as i32 * LOOK_DEG)
            .clamp(HORIZON_MIN_DEG, HORIZON_MAX_DEG);
        Pose {
            ix: snap(x),
            iz: snap(z),
            yaw,
            horizon: h as i8,
        }
    }

    /// x in metres.
    pub fn x(&self) -> f32 {
        self.ix as f32 * LATTICE_M
    }

    /// z in metres.
    pub fn z(&self) -> f32 {
        self.iz as f32 * LATTICE_M
    }

    /// Yaw in degrees, `0..360`.
    pub fn yaw_deg(&self) -> i32 {
        self.yaw as i32 * ROTATE_DEG
    }

    /// Horizon in degrees (positive looks down).
    pub fn horizon_deg(&self) -> i32 {
        self.horizon as i32
    }

    /// The camera's unit axes in world coordinates, (forward, right, up), for this yaw and
    /// horizon (positive horizons pitch the camera down).
    pub fn camera_axes(&self) -> ([f32; 3], [f32; 3], [f32; 3]) {
        let (st, ct) = (self.yaw_deg() as f32).to_radians().sin_cos();
        let (sp, cp) = (self.horizon_deg() as f32).to_radians().sin_cos();
        (
            [st * cp, -sp, ct * cp],
            [ct, 0.0, -st],
            [st * sp, cp, ct * sp],
        )
    }

    /// The lattice offset of one MoveAhead at this yaw.
    pub fn move_delta(&self) -> (i32, i32) {
        MOVE_DELTAS[self.yaw as usize % YAWS]
    }

    /// The pose after `action` if nothing blocks it (MoveAhead is not collision-checked
    /// here). Looks beyond the horizon limits return `None`; Done returns the same pose.
    pub fn after(&self, action: Action) -> Option<Pose> {
        let mut p = *self;
        match action {
            Action::MoveAhead => {
                let (dx, dz) = self.move_delta();
                p.ix += dx;
                p.iz += dz;
            }
            Action::RotateLeft => p.yaw = ((self.yaw as usize + YAWS - 1) % YAWS) as u8,
            Action::RotateRight => p.yaw = ((self.yaw as usize + 1) % YAWS) as u8,
            Action::LookUp | Action::LookDown => {
                let d = if action == Action::LookUp {
                    -LOOK_DEG
                } else {
                    LOOK_DEG
                };
                let h = self.horizon as i32 + d;
                if !(HORIZON_MIN_DEG..=HORIZON_MAX_DEG).contains(&h) {
                    return None;
                }
                p.horizon = h as i8;
            }
            Action::Done => {}
        }
        Some(p)
    }
}

impl fmt::Display for Pose {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "(x {:.2} m, z {:.2} m, yaw {}°, horizon {}°)",
            self.x(),
            self.z(),
            self.yaw_deg(),
            self.horizon
        )
    }
}

/// Snaps metres to lattice ticks, rounding half away from zero (values within 10⁻⁴ tick of
/// a half count as ties, so float noise in 0.25 · sin 30° does not decide). Half away from
/// zero is symmetric under negation, so a move and its reverse snap to exact opposites:
/// turning around and moving ahead returns to the start.
pub fn snap(m: f32) -> i32 {
    let t = f64::from(m) * 20.0;
    (t + t.signum() * 1e-4).round() as i32
}

/// The lattice offsets of MoveAhead for the twelve yaws: 0.25 m · (sin θ, cos θ) snapped
/// to 0.05 m. Every entry has length exactly 0.25 m: (0, 5), (3, 4), (4, 3), (5, 0), …
/// (the 30° moves land on a 3-4-5 triangle, since 2.5 ticks rounds away from zero to 3).
pub const MOVE_DELTAS: [(i32, i32); YAWS] = [
    (0, 5),
    (3, 4),
    (4, 3),
    (5, 0),
    (4, -3),
    (3, -4),
    (0, -5),
    (-3, -4),
    (-4, -3),
    (-5, 0),
    (-4, 3),
    (-3, 4),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deltas_match_the_snapped_trigonometry() {
        for (k, d) in MOVE_DELTAS.iter().enumerate() {
            let th = (k as f32 * 30.0).to_radians();
            assert_eq!(
                *d,
                (snap(MOVE_M * th.sin()), snap(MOVE_M * th.cos())),
                "yaw {k}"
            );
            assert_eq!(d.0 * d.0 + d.1 * d.1, 25);
            // Reversing the yaw reverses the move exactly.
            let r = MOVE_DELTAS[(k + 6) % YAWS];
            assert_eq!((r.0, r.1), (-d.0, -d.1));
        }
    }

    #[test]
    fn look_limits_and_rotation() {
        let p = Pose::from_metres(1.0, 2.0, 0.0, 0.0);
        assert_eq!((p.ix, p.iz), (20, 40));
        let up = p.after(Action::LookUp).unwrap();
        assert_eq!(up.horizon, -30);
        assert!(up.after(Action::LookUp).is_none());
        let mut d = p;
        for _ in 0..2 {
            d = d.after(Action::LookDown).unwrap();
        }
        assert_eq!(d.horizon, 60);
        assert!(d.after(Action::LookDown).is_none());
        assert_eq!(p.after(Action::RotateLeft).unwrap().yaw_deg(), 330);
        assert_eq!(p.after(Action::RotateRight).unwrap().yaw_deg(), 30);
        assert_eq!(Pose::from_metres(0.0, 0.0, -90.0, 45.0).yaw_deg(), 270);
        assert_eq!(Action::from_index(5), Some(Action::Done));
    }

    #[test]
    fn snapping_ties_round_away_from_zero() {
        assert_eq!(snap(0.125), 3);
        assert_eq!(snap(-0.125), -3);
        assert_eq!(snap(0.124), 2);
    }
}
