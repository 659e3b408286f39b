//! The agent interface.

use std::sync::Arc;

use ddn_metrics::BBox;
use ddn_sim_bridge::{Action, Frame, House, Observation};

/// What an agent is told at the start of an episode.
///
/// `demand` is all a real agent may use. `oracle` carries privileged facts for the
/// baselines that the paper marks with *; the runner fills it only for an agent whose
/// [`Agent::privileged`] says so, so a learned policy cannot read it by accident.
#[derive(Clone, Copy, Debug)]
pub struct Task<'a> {
    /// The demand instruction.
    pub demand: &'a str,
    /// Privileged facts, for starred baselines only (`None` for every other agent).
    pub oracle: Option<Oracle<'a>>,
}

/// Privileged facts about an episode (see [`Task`]).
#[derive(Clone, Copy, Debug)]
pub struct Oracle<'a> {
    /// The house.
    pub house: &'a Arc<House>,
    /// Indices (into `house.objects`) of the objects that satisfy the demand.
    pub targets: &'a [usize],
    /// The A* expert's actions, ending with Done.
    pub expert_actions: &'a [Action],
}

/// An agent for DDN: it acts on observations and, at Done, names a box.
///
/// Agents can fail (a learned policy's tensors, a remote model): every method that runs
/// the agent returns its [`Agent::Error`], which the rollout carries to the runner.
pub trait Agent {
    /// How this agent fails.
    type Error: std::error::Error + Send + Sync + 'static;

    /// A short name for tables.
    fn name(&self) -> &str;

    /// Starts an episode.
    fn reset(&mut self, task: &Task<'_>) -> Result<(), Self::Error>;

    /// Chooses the next action.
    fn act(&mut self, obs: &Observation) -> Result<Action, Self::Error>;

    /// At Done: the box of the object the agent claims satisfies the demand, in `frame`
    /// (the view at the Done pose, also in `obs.frame`).
    fn select_box(&mut self, obs: &Observation, frame: &Frame)
    -> Result<Option<BBox>, Self::Error>;

    /// Whether [`Agent::act`] needs a rendered frame every step (false: frames only at Done,
    /// which saves the rendering).
    fn uses_frames(&self) -> bool {
        true
    }

    /// Whether the agent is a privileged baseline that reads [`Task::oracle`] (marked * in
    /// tables). False by default: the runner then gives it no oracle.
    fn privileged(&self) -> bool {
        false
    }
}

impl<A: Agent + ?Sized> Agent for Box<A> {
    type Error = A::Error;
    fn name(&self) -> &str {
        (**self).name()
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), Self::Error> {
        (**self).reset(task)
    }
    fn act(&mut self, obs: &Observation) -> Result<Action, Self::Error> {
        (**self).act(obs)
    }
    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, Self::Error> {
        (**self).select_box(obs, frame)
    }
    fn uses_frames(&self) -> bool {
        (**self).uses_frames()
    }
    fn privileged(&self) -> bool {
        (**self).privileged()
    }
}

impl<A: Agent + ?Sized> Agent for &mut A {
    type Error = A::Error;
    fn name(&self) -> &str {
        (**self).name()
    }
    fn reset(&mut self, task: &Task<'_>) -> Result<(), Self::Error> {
        (**self).reset(task)
    }
    fn act(&mut self, obs: &Observation) -> Result<Action, Self::Error> {
        (**self).act(obs)
    }
    fn select_box(
        &mut self,
        obs: &Observation,
        frame: &Frame,
    ) -> Result<Option<BBox>, Self::Error> {
        (**self).select_box(obs, frame)
    }
    fn uses_frames(&self) -> bool {
        (**self).uses_frames()
    }
    fn privileged(&self) -> bool {
        (**self).privileged()
    }
}
