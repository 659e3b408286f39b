//! The `Simulator` trait and its vocabulary: where an episode happens ([`HouseRef`]), how it
//! starts ([`EpisodeStart`]), what the agent perceives ([`Observation`], with the [`Frame`])
//! and what an action did ([`StepOutcome`]), and the per-object facts the judge reads
//! ([`ObjectView`]).
//!
//! A simulator is bound to one house when it is made (the evaluation runner asks a factory
//! `Fn(&HouseRef) -> Result<S, S::Error>` for one per episode), so the trait never carries a
//! house: the embedded simulator takes a [`crate::PreparedHouse`], the AI2-THOR bridge a scene.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

use ddn_dataset::ObjectType;
use ddn_metrics::{BBox, ObjectFact};
use serde::{Deserialize, Serialize};

use crate::action::{Action, Pose};
use crate::frame::Frame;
use crate::house::House;

/// DDN's step limit.
pub const MAX_STEPS: u32 = 100;
/// AI2-THOR's `visibilityDistance` in DDN, and DDN's success distance, metres.
pub const VISIBILITY_M: f32 = 1.5;

/// Which house an episode happens in.
///
/// Written as one string in episode lists and on the command line: `seed:42` (a house of the
/// embedded generator), `file:houses/train_4.json` (a ProcTHOR house JSON file),
/// `procthor:train/12` (house 12 of a ProcTHOR dataset split, the paper's way of naming its
/// houses; the split's file is given when the list is used, see
/// [`crate::load_house_lines`]) or `scene:FloorPlan1` (a scene that an external simulator
/// knows by name).
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum HouseRef {
    /// A house of the embedded generator, by seed (see [`crate::HouseSplit`]).
    Seed(u64),
    /// A ProcTHOR house JSON file.
    File(PathBuf),
    /// House `index` (0-based line) of the ProcTHOR dataset split `split` (`train`, `val`,
    /// `test`, or the stem of any JSON-lines house file).
    Procthor {
        /// The split's name.
        split: String,
        /// The house's index in it.
        index: usize,
    },
    /// A scene id for an external simulator.
    Scene(String),
}

impl HouseRef {
    /// The generator seed, for [`HouseRef::Seed`].
    pub fn seed(&self) -> Option<u64> {
        match self {
            HouseRef::Seed(s) => Some(*s),
            _ => None,
        }
    }
}

impl fmt::Display for HouseRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            HouseRef::Seed(s) => write!(f, "seed:{s}"),
            HouseRef::File(p) => write!(f, "file:{}", p.display()),
            HouseRef::Procthor { split, index } => write!(f, "procthor:{split}/{index}"),
            HouseRef::Scene(s) => write!(f, "scene:{s}"),
        }
    }
}

/// A string that is not a [`HouseRef`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "{0:?} is not a house reference: expected seed:N (N a whole number), file:PATH, procthor:SPLIT/INDEX or scene:ID"
)]
pub struct BadHouseRef(pub String);

impl FromStr for HouseRef {
    type Err = BadHouseRef;
    fn from_str(s: &str) -> Result<HouseRef, BadHouseRef> {
        let bad = || BadHouseRef(s.to_owned());
        let (kind, rest) = s.split_once(':').ok_or_else(bad)?;
        match kind {
            "seed" => rest.parse().map(HouseRef::Seed).map_err(|_| bad()),
            "file" if !rest.is_empty() => Ok(HouseRef::File(rest.into())),
            "procthor" => {
                let (split, index) = rest.rsplit_once('/').ok_or_else(bad)?;
                if split.is_empty() || split.contains(':') {
                    return Err(bad());
                }
                Ok(HouseRef::Procthor {
                    split: split.to_owned(),
                    index: index.parse().map_err(|_| bad())?,
                })
            }
            "scene" if !rest.is_empty() => Ok(HouseRef::Scene(rest.to_owned())),
            _ => Err(bad()),
        }
    }
}

impl Serialize for HouseRef {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for HouseRef {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<HouseRef, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// How an episode starts, in the simulator's house.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeStart {
    /// The agent's starting pose.
    pub pose: Pose,
    /// Steps before the episode is truncated (DDN: 100).
    pub max_steps: u32,
}

/// What the agent perceives after a reset or a step. Owned and cheap to clone: the frame is
/// shared, so an agent may keep observations without copying pixels.
#[derive(Clone, Debug)]
pub struct Observation {
    /// The agent's pose.
    pub pose: Pose,
    /// Actions taken so far.
    pub steps: u32,
    /// The rendered frame, when the simulator rendered one.
    pub frame: Option<Arc<Frame>>,
    /// Whether the last action did what it says (AI2-THOR's `lastActionSuccess`): a blocked
    /// move or a look past the limit fails and leaves the pose unchanged. True after a reset.
    pub last_action_success: bool,
}

/// The result of one action.
#[derive(Clone, Debug)]
pub struct StepOutcome {
    /// The observation after the action (its `last_action_success` says whether it worked).
    pub observation: Observation,
    /// The action taken.
    pub action: Action,
    /// The agent chose Done.
    pub done: bool,
    /// The step limit was reached without Done.
    pub truncated: bool,
}

impl StepOutcome {
    /// Whether the action did what it says (see [`Observation::last_action_success`]).
    pub fn success(&self) -> bool {
        self.observation.last_action_success
    }
}

/// An object as seen from the current pose: the facts both AI2-THOR's metadata and DDN's
/// judge use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectView {
    /// Index into `house.objects`.
    pub object: usize,
    /// The object's id.
    pub object_id: String,
    /// Its type.
    pub object_type: ObjectType,
    /// Planar (x, z) distance from the agent to the object's centre, metres.
    pub planar_distance_m: f32,
    /// Distance from the camera to the object's centre, metres.
    pub camera_distance_m: f32,
    /// Pixels of the object in the current frame.
    pub pixels: u32,
    /// Its box in the current frame, when it has pixels.
    pub bbox: Option<BBox>,
}

impl ObjectView {
    /// The view of `house.objects[object]` (`o`), its centre at `centre`, seen from a camera
    /// at `eye` (x, height, z): its distances, and the pixels and box the frame gives it.
    pub fn seen_from(
        object: usize,
        o: &crate::house::Object,
        centre: [f32; 3],
        eye: [f32; 3],
        pixels: u32,
        bbox: Option<BBox>,
    ) -> ObjectView {
        let (dx, dy, dz) = (centre[0] - eye[0], centre[1] - eye[1], centre[2] - eye[2]);
        ObjectView {
            object,
            object_id: o.id.clone(),
            object_type: o.object_type,
            planar_distance_m: (dx * dx + dz * dz).sqrt(),
            camera_distance_m: (dx * dx + dy * dy + dz * dz).sqrt(),
            pixels,
            bbox,
        }
    }

    /// AI2-THOR's metadata `visible` flag: in the frame and its centre within
    /// `visibilityDistance` (1.5 m) of the camera.
    pub fn visible(&self) -> bool {
        self.pixels > 0 && self.camera_distance_m <= VISIBILITY_M
    }

    /// DDN's success fact: at least one pixel in the frame and the planar distance to the
    /// centre at most 1.5 m. It differs from [`ObjectView::visible`]: the camera stands
    /// 1.576 m above the floor, so an object on the floor 1.2 m away is 1.97 m from the camera
    /// (not `visible`) but counts for success.
    pub fn in_success_range(&self) -> bool {
        self.pixels > 0 && self.planar_distance_m <= VISIBILITY_M
    }

    /// The judge's view of it (ddn-metrics).
    pub fn fact(&self) -> ObjectFact {
        ObjectFact {
            object_id: self.object_id.clone(),
            object_type: self.object_type.as_str().to_owned(),
            distance_m: self.planar_distance_m,
            in_frame: self.pixels > 0,
            bbox: self.bbox,
        }
    }
}

/// An environment for DDN: plain Rust values in and out, no tensors.
///
/// A simulator is made for one house. Lifecycle: [`Simulator::reset`] starts an episode;
/// [`Simulator::step`] applies actions until Done or the step limit; a step after the end,
/// or before any reset, is an error.
pub trait Simulator {
    /// How this simulator fails (a pipe for AI2-THOR, bad input for the embedded one).
    type Error: std::error::Error + Send + Sync + 'static;

    /// Starts an episode.
    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation, Self::Error>;

    /// Applies one action.
    fn step(&mut self, action: Action) -> Result<StepOutcome, Self::Error>;

    /// The agent's pose (`None` before the first reset).
    fn pose(&self) -> Option<Pose>;

    /// Every object of the house as seen from the current pose, rendering the view if
    /// needed: pixel counts, boxes, distances. Ground truth: for judges, labels and the
    /// starred baselines, never for a learned agent.
    fn object_views(&mut self) -> Result<Vec<ObjectView>, Self::Error>;

    /// The house (object positions and types): ground truth, as for
    /// [`Simulator::object_views`].
    fn house(&self) -> &Arc<House>;

    /// The frame of the current pose, rendered now if the simulator did not render it with
    /// the last step (agents that look only at Done ask for it then).
    fn current_frame(&mut self) -> Result<Arc<Frame>, Self::Error>;
}

impl<S: Simulator + ?Sized> Simulator for &mut S {
    type Error = S::Error;
    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation, Self::Error> {
        (**self).reset(start)
    }
    fn step(&mut self, action: Action) -> Result<StepOutcome, Self::Error> {
        (**self).step(action)
    }
    fn pose(&self) -> Option<Pose> {
        (**self).pose()
    }
    fn object_views(&mut self) -> Result<Vec<ObjectView>, Self::Error> {
        (**self).object_views()
    }
    fn house(&self) -> &Arc<House> {
        (**self).house()
    }
    fn current_frame(&mut self) -> Result<Arc<Frame>, Self::Error> {
        (**self).current_frame()
    }
}

impl<S: Simulator + ?Sized> Simulator for Box<S> {
    type Error = S::Error;
    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation, Self::Error> {
        (**self).reset(start)
    }
    fn step(&mut self, action: Action) -> Result<StepOutcome, Self::Error> {
        (**self).step(action)
    }
    fn pose(&self) -> Option<Pose> {
        (**self).pose()
    }
    fn object_views(&mut self) -> Result<Vec<ObjectView>, Self::Error> {
        (**self).object_views()
    }
    fn house(&self) -> &Arc<House> {
        (**self).house()
    }
    fn current_frame(&mut self) -> Result<Arc<Frame>, Self::Error> {
        (**self).current_frame()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn house_refs_round_trip_as_strings() {
        for r in [
            HouseRef::Seed(2_000_004),
            HouseRef::File("a/b c.json".into()),
            HouseRef::Procthor {
                split: "train".into(),
                index: 12,
            },
            HouseRef::Scene("procthor-10k/train/12".into()),
        ] {
            let s = r.to_string();
            assert_eq!(s.parse::<HouseRef>(), Ok(r.clone()));
            let json = serde_json::to_string(&r).unwrap_or_default();
            assert_eq!(serde_json::from_str::<HouseRef>(&json).ok(), Some(r));
        }
        for bad in [
            "42",
            "seed:x",
            "seed:-1",
            "file:",
            "room:3",
            "procthor:train",
            "procthor:/3",
            "procthor:train/-1",
        ] {
            assert!(bad.parse::<HouseRef>().is_err(), "{bad}");
        }
    }
}
