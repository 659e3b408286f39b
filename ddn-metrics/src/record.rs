//! What one finished episode left behind, and the DDN rules that judge it.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::bbox::BBox;

/// The four evaluation settings of the paper: seen or unseen houses × seen or unseen
/// instructions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Setting {
    /// Training houses, training instructions.
    SeenHouseSeenInstruction,
    /// Training houses, held-out instructions.
    SeenHouseUnseenInstruction,
    /// Held-out houses, training instructions.
    UnseenHouseSeenInstruction,
    /// Held-out houses, held-out instructions.
    UnseenHouseUnseenInstruction,
}

impl Setting {
    /// The four settings in the paper's column order.
    pub const ALL: [Setting; 4] = [
        Setting::SeenHouseSeenInstruction,
        Setting::SeenHouseUnseenInstruction,
        Setting::UnseenHouseSeenInstruction,
        Setting::UnseenHouseUnseenInstruction,
    ];

    /// The machine name (`seen-house-seen-instruction`, …).
    pub const fn name(self) -> &'static str {
        match self {
            Setting::SeenHouseSeenInstruction => "seen-house-seen-instruction",
            Setting::SeenHouseUnseenInstruction => "seen-house-unseen-instruction",
            Setting::UnseenHouseSeenInstruction => "unseen-house-seen-instruction",
            Setting::UnseenHouseUnseenInstruction => "unseen-house-unseen-instruction",
        }
    }

    /// The column heading of the paper's tables ("Seen house / unseen instr.").
    pub const fn label(self) -> &'static str {
        match self {
            Setting::SeenHouseSeenInstruction => "Seen house / seen instr.",
            Setting::SeenHouseUnseenInstruction => "Seen house / unseen instr.",
            Setting::UnseenHouseSeenInstruction => "Unseen house / seen instr.",
            Setting::UnseenHouseUnseenInstruction => "Unseen house / unseen instr.",
        }
    }
}

impl fmt::Display for Setting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One object as the judge sees it at the end of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectFact {
    /// The simulator's object id (e.g. `Mug|surface|6|33`).
    pub object_id: String,
    /// Its type as the simulator names it (`Mug`).
    pub object_type: String,
    /// Planar (x, z) distance from the agent to the object's centre, in metres.
    pub distance_m: f32,
    /// Whether the object has at least one pixel in the final frame.
    pub in_frame: bool,
    /// Its box in the final frame, when it has pixels there.
    pub bbox: Option<BBox>,
}

/// What a finished episode left behind: everything the DDN rules need and nothing they
/// do not.
///
/// `objects` must hold at least every object whose type matches a satisfying type under the
/// [`TypeMatch`] rule that will judge the record; other objects are ignored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode's id in its fixed episode list.
    pub episode_id: String,
    /// Its evaluation setting.
    pub setting: Setting,
    /// The evaluation seed it ran under.
    pub seed: u64,
    /// The demand instruction.
    pub demand: String,
    /// The object types that satisfy the demand (WG mapping).
    pub satisfying_types: Vec<String>,
    /// Whether the agent chose Done (rather than running out of steps).
    pub called_done: bool,
    /// Actions taken, Done included.
    pub steps: u32,
    /// Objects at the end of the episode.
    pub objects: Vec<ObjectFact>,
    /// The box the agent named at Done.
    pub predicted_box: Option<BBox>,
    /// The agent's planar (x, z) positions, start first, one per pose change.
    pub path: Vec<[f32; 2]>,
    /// Shortest planar path length from the start to a success pose, in metres.
    pub shortest_path_m: f32,
    /// Why the episode could not be run to its end, when the simulator failed (an external
    /// simulator that died or hung): it counts as a failure of the agent, and a rerun with
    /// `--retry-failed` runs it again. Absent for every episode that ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
}

impl EpisodeRecord {
    /// Planar length of the agent's path, in metres.
    pub fn path_length_m(&self) -> f32 {
        self.path
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
            .sum()
    }
}

/// How an object's type is matched against the demand's satisfying types.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TypeMatch {
    /// Exact names: the correct semantics, and the default.
    #[default]
    Exact,
    /// The official DDN code's rule, for comparisons with its numbers only: an object matches
    /// when a satisfying type's name is a *substring* of its type, so `Chair` also accepts an
    /// `ArmChair`, `Pot` a `Potato` and `Pen` a `Pencil`.
    OfficialSubstring,
}

impl TypeMatch {
    /// Whether an object of type `object_type` counts as satisfying type `target`.
    pub fn matches(self, object_type: &str, target: &str) -> bool {
        match self {
            TypeMatch::Exact => object_type == target,
            TypeMatch::OfficialSubstring => object_type.contains(target),
        }
    }
}

/// The DDN success rules with their thresholds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Judge {
    /// Largest planar centre distance for navigation success (1.5 m in DDN).
    pub max_distance_m: f32,
    /// IoU that a selected box must exceed (0.5 in DDN).
    pub iou_threshold: f32,
    /// How object types are matched.
    pub type_match: TypeMatch,
}

impl Default for Judge {
    fn default() -> Self {
        Judge::DDN
    }
}

/// The three per-episode scores.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeScore {
    /// Navigation success (0 or 1).
    pub navigation: bool,
    /// Selection success (0 or 1).
    pub selection: bool,
    /// Success weighted by path length, in `[0, 1]`.
    pub spl: f32,
}

impl Judge {
    /// DDN's rules: 1.5 m, IoU > 0.5, exact types.
    pub const DDN: Judge = Judge {
        max_distance_m: 1.5,
        iou_threshold: 0.5,
        type_match: TypeMatch::Exact,
    };

    /// Whether `o` makes a Done succeed for a demand satisfied by `satisfying_types`: it has
    /// pixels in the frame, its centre is within `max_distance_m` and its type matches.
    /// The objects whose boxes count for selection success are exactly these.
    pub fn is_target(&self, o: &ObjectFact, satisfying_types: &[String]) -> bool {
        o.in_frame
            && o.distance_m <= self.max_distance_m
            && satisfying_types
                .iter()
                .any(|t| self.type_match.matches(&o.object_type, t))
    }

    fn targets<'a>(&'a self, r: &'a EpisodeRecord) -> impl Iterator<Item = &'a ObjectFact> + 'a {
        r.objects
            .iter()
            .filter(move |o| self.is_target(o, &r.satisfying_types))
    }

    /// Navigation success: Done was called, and some satisfying object has at least one
    /// pixel in the final frame and its centre within `max_distance_m` (planar).
    pub fn navigation_success(&self, r: &EpisodeRecord) -> bool {
        r.called_done && self.targets(r).next().is_some()
    }

    /// Selection success: navigation success, and the predicted box overlaps the box of one
    /// of the objects that made navigation succeed with IoU above `iou_threshold`.
    pub fn selection_success(&self, r: &EpisodeRecord) -> bool {
        let Some(pred) = r.predicted_box.filter(|_| r.called_done) else {
            return false;
        };
        self.targets(r)
            .filter_map(|o| o.bbox)
            .any(|b| pred.iou(&b) > self.iou_threshold)
    }

    /// SPL (Anderson et al. 2018): S · ℓ / max(ℓ, p), with ℓ the shortest and p the taken
    /// planar path length. An episode that starts at a success pose (ℓ = p = 0) scores S.
    pub fn spl(&self, r: &EpisodeRecord, success: bool) -> f32 {
        if !success {
            return 0.0;
        }
        let l = r.shortest_path_m.max(0.0);
        let p = r.path_length_m();
        let denom = l.max(p);
        if denom > 0.0 { l / denom } else { 1.0 }
    }

    /// All three scores of one episode.
    pub fn score(&self, r: &EpisodeRecord) -> EpisodeScore {
        let navigation = self.navigation_success(r);
        EpisodeScore {
            navigation,
            selection: navigation && self.selection_success(r),
            spl: self.spl(r, navigation),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(objects: Vec<ObjectFact>) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: "e0".into(),
            setting: Setting::SeenHouseSeenInstruction,
            seed: 0,
            demand: "I want to sit down.".into(),
            satisfying_types: vec!["Chair".into()],
            called_done: true,
            steps: 5,
            objects,
            predicted_box: Some(BBox::new(10.0, 10.0, 20.0, 20.0)),
            path: vec![[0.0, 0.0], [0.0, 0.25], [0.0, 0.5], [0.25, 0.5]],
            shortest_path_m: 0.5,
            failure: None,
        }
    }

    fn fact(t: &str, d: f32, in_frame: bool) -> ObjectFact {
        ObjectFact {
            object_id: format!("{t}|1"),
            object_type: t.into(),
            distance_m: d,
            in_frame,
            bbox: in_frame.then(|| BBox::new(10.0, 10.0, 20.0, 21.0)),
        }
    }

    #[test]
    fn ddn_rules() {
        let j = Judge::DDN;
        let ok = record(vec![fact("Chair", 1.5, true)]);
        let s = j.score(&ok);
        assert!(s.navigation && s.selection);
        assert!((s.spl - 0.5 / 0.75).abs() < 1e-6);
        assert!(!j.navigation_success(&record(vec![fact("Chair", 1.51, true)])));
        assert!(!j.navigation_success(&record(vec![fact("Chair", 1.0, false)])));
        let mut not_done = ok.clone();
        not_done.called_done = false;
        assert_eq!(j.score(&not_done).spl, 0.0);
        let mut far_box = ok.clone();
        far_box.predicted_box = Some(BBox::new(100.0, 100.0, 120.0, 120.0));
        let s = j.score(&far_box);
        assert!(s.navigation && !s.selection);
    }

    #[test]
    fn substring_parity_accepts_what_exact_rejects() {
        let r = record(vec![fact("ArmChair", 1.0, true)]);
        assert!(!Judge::DDN.navigation_success(&r));
        let parity = Judge {
            type_match: TypeMatch::OfficialSubstring,
            ..Judge::DDN
        };
        assert!(parity.navigation_success(&r));
        assert!(TypeMatch::OfficialSubstring.matches("Potato", "Pot"));
        assert!(TypeMatch::OfficialSubstring.matches("Pencil", "Pen"));
        assert!(!TypeMatch::Exact.matches("Pencil", "Pen"));
    }

    #[test]
    fn start_at_goal_scores_success() {
        let mut r = record(vec![fact("Chair", 1.0, true)]);
        r.path = vec![[1.0, 1.0]];
        r.shortest_path_m = 0.0;
        assert_eq!(Judge::DDN.score(&r).spl, 1.0);
    }
}
