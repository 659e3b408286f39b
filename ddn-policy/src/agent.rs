//! The agent interface.

use ddn_metrics::BBox;
use ddn_sim_bridge::{Action, Frame, House, Observation};

/// What an agent is told at the start of an episode.
///
/// `demand` is all a real agent may use. `oracle` carries privileged facts for the
/// baselines that the paper marks with *: the expert's actions and which objects satisfy the
/// demand. A learned policy must not read it.
#[derive(Clone, Copy, Debug)]
pub struct Task<'a> {
    /// The demand instruction.
    pub demand: &'a str,
    /// Privileged facts, for oracle baselines only.
    pub oracle: Oracle<'a>,
}

/// Privileged facts about an episode (see [`Task`]).
#[derive(Clone, Copy, Debug)]
pub struct Oracle<'a> {
    /// The house.
    pub house: &'a std::sync::Arc<House>,
    /// Indices (into `house.objects`) of the objects that satisfy the demand.
    pub targets: &'a [usize],
    /// The A* expert's actions, ending with Done.
    pub expert_actions: &'a [Action],
}

/// An agent for DDN: it acts on observations and, at Done, names a box.
pub trait Agent {
    /// A short name for tables.
    fn name(&self) -> &str;

    /// Starts an episode.
    fn reset(&mut self, task: &Task<'_>);

    /// Chooses the next action.
    fn act(&mut self, obs: &Observation<'_>) -> Action;

    /// At Done: the box of the object the agent claims satisfies the demand, in `frame`
    /// (the view at the Done pose).
    fn select_box(&mut self, obs: &Observation<'_>, frame: &Frame) -> Option<BBox>;

    /// Whether [`Agent::act`] needs a rendered frame every step (false: frames only at Done,
    /// which saves the rendering).
    fn uses_frames(&self) -> bool {
        true
    }
}

impl<A: Agent + ?Sized> Agent for Box<A> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn reset(&mut self, task: &Task<'_>) {
        (**self).reset(task)
    }
    fn act(&mut self, obs: &Observation<'_>) -> Action {
        (**self).act(obs)
    }
    fn select_box(&mut self, obs: &Observation<'_>, frame: &Frame) -> Option<BBox> {
        (**self).select_box(obs, frame)
    }
    fn uses_frames(&self) -> bool {
        (**self).uses_frames()
    }
}

impl<A: Agent + ?Sized> Agent for &mut A {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn reset(&mut self, task: &Task<'_>) {
        (**self).reset(task)
    }
    fn act(&mut self, obs: &Observation<'_>) -> Action {
        (**self).act(obs)
    }
    fn select_box(&mut self, obs: &Observation<'_>, frame: &Frame) -> Option<BBox> {
        (**self).select_box(obs, frame)
    }
    fn uses_frames(&self) -> bool {
        (**self).uses_frames()
    }
}
