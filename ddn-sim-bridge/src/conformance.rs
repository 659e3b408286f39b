//! A conformance suite for [`Simulator`] implementations: lifecycle, step limit, pose
//! consistency, determinism. The embedded simulator runs it in CI; the AI2-THOR bridge runs
//! the same checks where an AI2-THOR install exists.
//!
//! ```
//! use std::sync::Arc;
//! use ddn_sim_bridge::{conformance, EmbeddedSim, GeneratorConfig, PreparedHouse, SimConfig};
//! let house = Arc::new(ddn_sim_bridge::generate_house(3, &GeneratorConfig::default())?);
//! let start = conformance::a_start(&house)?;
//! let prepared = PreparedHouse::new(house)?;
//! let make = || EmbeddedSim::new(SimConfig::default(), prepared.clone()).expect("sim");
//! let passed = conformance::run_all(make, &start)?;
//! assert_eq!(passed, conformance::CHECKS.len());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::sync::Arc;

use crate::action::{Action, HORIZON_MAX_DEG, HORIZON_MIN_DEG, Pose, YAWS};
use crate::error::{Result as SimResult, SimError};
use crate::house::House;
use crate::sim::{EpisodeStart, Simulator};

/// The names of the checks, in the order [`run_all`] runs them.
pub const CHECKS: [&str; 7] = [
    "step before reset is an error",
    "reset places the agent at the start pose",
    "Done ends the episode",
    "truncation at the step limit",
    "rotations and looks are consistent",
    "moves change the position by 0.25 m or not at all",
    "the same actions give the same poses and views",
];

/// A failed check.
#[derive(Debug, thiserror::Error)]
#[error("conformance check \"{check}\" failed: {message}")]
pub struct ConformanceError {
    /// The check.
    pub check: &'static str,
    /// What went wrong.
    pub message: String,
}

fn fail(check: usize, message: impl Into<String>) -> ConformanceError {
    ConformanceError {
        check: CHECKS[check],
        message: message.into(),
    }
}

/// A start pose for the suite: the first free lattice node of `house`, facing +z, level.
pub fn a_start(house: &Arc<House>) -> SimResult<EpisodeStart> {
    let nav = crate::nav::NavGrid::try_build(house)?;
    let (w, h, ox, oz) = nav.extent();
    for r in 0..h as i32 {
        for c in 0..w as i32 {
            if nav.is_free(ox + c, oz + r) {
                return Ok(EpisodeStart {
                    pose: Pose {
                        ix: ox + c,
                        iz: oz + r,
                        yaw: 0,
                        horizon: 0,
                    },
                    max_steps: crate::sim::MAX_STEPS,
                });
            }
        }
    }
    Err(SimError::InvalidHouse {
        origin: house.name.clone(),
        element: "rooms".into(),
        message: "no free floor".into(),
    })
}

/// Runs every check on simulators made by `make`, from `start` (which must be a reachable
/// pose with horizon 0). Returns the number of checks passed, or the first failure.
pub fn run_all<S, F>(mut make: F, start: &EpisodeStart) -> Result<usize, ConformanceError>
where
    S: Simulator,
    F: FnMut() -> S,
{
    let err = |k: usize| move |e: S::Error| fail(k, format!("unexpected error: {e}"));

    // 0: step before reset.
    let mut sim = make();
    if sim.step(Action::RotateLeft).is_ok() {
        return Err(fail(0, "step succeeded without a reset"));
    }
    if sim.pose().is_some() {
        return Err(fail(0, "a pose exists before reset"));
    }

    // 1: reset.
    let obs = sim.reset(start).map_err(err(1))?;
    if obs.pose != start.pose || obs.steps != 0 || !obs.last_action_success {
        return Err(fail(
            1,
            format!(
                "reset gave {} after {} steps, want {}",
                obs.pose, obs.steps, start.pose
            ),
        ));
    }

    // 2: Done ends the episode.
    let out = sim.step(Action::Done).map_err(err(2))?;
    if !out.done || out.truncated || out.observation.steps != 1 {
        return Err(fail(2, "Done did not report done after one step"));
    }
    if sim.step(Action::RotateLeft).is_ok() {
        return Err(fail(2, "a step after Done succeeded"));
    }

    // 3: truncation.
    let short = EpisodeStart {
        max_steps: 5,
        ..*start
    };
    sim.reset(&short).map_err(err(3))?;
    for k in 1..=5u32 {
        let out = sim.step(Action::RotateRight).map_err(err(3))?;
        if out.done {
            return Err(fail(3, "a rotation reported done"));
        }
        if out.truncated != (k == 5) {
            return Err(fail(
                3,
                format!("truncated = {} at step {k} of 5", out.truncated),
            ));
        }
    }
    if sim.step(Action::RotateRight).is_ok() {
        return Err(fail(3, "a step after truncation succeeded"));
    }

    // 4: rotations and looks.
    sim.reset(start).map_err(err(4))?;
    for _ in 0..YAWS {
        let out = sim.step(Action::RotateLeft).map_err(err(4))?;
        if !out.success() {
            return Err(fail(4, "a rotation failed"));
        }
    }
    if sim.pose() != Some(start.pose) {
        return Err(fail(4, "twelve left turns did not come back to the start"));
    }
    let mut h = start.pose.horizon_deg();
    loop {
        let out = sim.step(Action::LookUp).map_err(err(4))?;
        let now = out.observation.pose.horizon_deg();
        if h - 30 < HORIZON_MIN_DEG {
            if out.success() || now != h {
                return Err(fail(
                    4,
                    format!("LookUp beyond {HORIZON_MIN_DEG}° succeeded"),
                ));
            }
            break;
        }
        if !out.success() || now != h - 30 {
            return Err(fail(4, format!("LookUp from {h}° gave {now}°")));
        }
        h = now;
    }
    loop {
        let out = sim.step(Action::LookDown).map_err(err(4))?;
        let now = out.observation.pose.horizon_deg();
        if h + 30 > HORIZON_MAX_DEG {
            if out.success() || now != h {
                return Err(fail(
                    4,
                    format!("LookDown beyond {HORIZON_MAX_DEG}° succeeded"),
                ));
            }
            break;
        }
        if !out.success() || now != h + 30 {
            return Err(fail(4, format!("LookDown from {h}° gave {now}°")));
        }
        h = now;
    }

    // 5: moves.
    sim.reset(start).map_err(err(5))?;
    let script = move_script();
    for a in &script {
        let before = sim.pose().ok_or_else(|| fail(5, "no pose after reset"))?;
        let out = sim.step(*a).map_err(err(5))?;
        if out.truncated || out.done {
            break;
        }
        let after = out.observation.pose;
        if *a == Action::MoveAhead {
            let d = ((after.x() - before.x()).powi(2) + (after.z() - before.z()).powi(2)).sqrt();
            let ok = if out.success() {
                (d - 0.25).abs() < 1e-4
            } else {
                after == before
            };
            if !ok {
                return Err(fail(
                    5,
                    format!("MoveAhead (success {}) moved {d:.3} m", out.success()),
                ));
            }
        }
    }

    // 6: determinism, across fresh simulators.
    // (poses after each step, (object, pixels) at the end)
    type Trace = (Vec<Pose>, Vec<(usize, u32)>);
    let run = |sim: &mut S| -> Result<Trace, ConformanceError> {
        sim.reset(start).map_err(err(6))?;
        let mut poses = Vec::new();
        for a in &script {
            let out = sim.step(*a).map_err(err(6))?;
            poses.push(out.observation.pose);
            if out.truncated {
                break;
            }
        }
        let views = sim.object_views().map_err(err(6))?;
        Ok((poses, views.iter().map(|v| (v.object, v.pixels)).collect()))
    };
    let a = run(&mut make())?;
    let b = run(&mut make())?;
    if a != b {
        return Err(fail(6, "two simulators diverged on the same actions"));
    }
    Ok(CHECKS.len())
}

/// A fixed walk: mostly forward, turning now and then, for the move checks.
fn move_script() -> Vec<Action> {
    let mut v = Vec::new();
    for k in 0..60 {
        v.push(if k % 7 == 3 {
            Action::RotateRight
        } else if k % 11 == 5 {
            Action::RotateLeft
        } else {
            Action::MoveAhead
        });
    }
    v
}
