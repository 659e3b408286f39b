//! Integration tests of ddn-metrics: the laws of IoU, SPL and aggregation (proptest).

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use ddn_metrics::{BBox, EpisodeRecord, Judge, ObjectFact, Setting, Summary, TypeMatch};
use proptest::prelude::*;

fn arb_box() -> impl Strategy<Value = BBox> {
    (0.0f32..300.0, 0.0f32..300.0, 0.0f32..300.0, 0.0f32..300.0)
        .prop_map(|(a, b, c, d)| BBox::new(a, b, c, d))
}

fn arb_record() -> impl Strategy<Value = EpisodeRecord> {
    (
        any::<bool>(),
        prop::collection::vec(
            (
                prop::sample::select(vec!["Chair", "ArmChair", "Cup", "Pot", "Potato"]),
                0.0f32..4.0,
                any::<bool>(),
                arb_box(),
            ),
            0..6,
        ),
        prop::option::of(arb_box()),
        prop::collection::vec((-5.0f32..5.0, -5.0f32..5.0), 1..30),
        0.0f32..10.0,
        0usize..4,
        0u64..3,
    )
        .prop_map(
            |(done, objects, predicted_box, path, shortest, setting, seed)| EpisodeRecord {
                episode_id: "p".into(),
                setting: Setting::ALL[setting],
                seed,
                demand: "I want to sit.".into(),
                satisfying_types: vec!["Chair".into(), "Pot".into()],
                called_done: done,
                steps: path.len() as u32,
                objects: objects
                    .into_iter()
                    .enumerate()
                    .map(|(i, (t, d, in_frame, b))| ObjectFact {
                        object_id: format!("{t}|{i}"),
                        object_type: t.to_owned(),
                        distance_m: d,
                        in_frame,
                        bbox: in_frame.then_some(b),
                    })
                    .collect(),
                predicted_box,
                path: path.into_iter().map(|(x, z)| [x, z]).collect(),
                shortest_path_m: shortest,
                failure: None,
            },
        )
}

proptest! {
    #[test]
    fn iou_laws(a in arb_box(), b in arb_box()) {
        let ab = a.iou(&b);
        prop_assert!((0.0..=1.0).contains(&ab));
        prop_assert_eq!(ab, b.iou(&a));
        if a.area() > 0.0 {
            prop_assert!((a.iou(&a) - 1.0).abs() < 1e-6);
        }
        if a.x1 <= b.x0 || b.x1 <= a.x0 || a.y1 <= b.y0 || b.y1 <= a.y0 {
            prop_assert_eq!(ab, 0.0);
        }
    }

    #[test]
    fn scores_obey_their_definitions(r in arb_record()) {
        for judge in [Judge::DDN, Judge { type_match: TypeMatch::OfficialSubstring, ..Judge::DDN }] {
            let s = judge.score(&r);
            prop_assert!(s.spl >= 0.0 && s.spl <= f32::from(u8::from(s.navigation)) + 1e-6);
            prop_assert!(!s.selection || s.navigation);
            prop_assert!(!s.navigation || r.called_done);
        }
        // Substring matching accepts a superset of what exact matching accepts.
        let exact = Judge::DDN.score(&r);
        let parity = Judge { type_match: TypeMatch::OfficialSubstring, ..Judge::DDN }.score(&r);
        prop_assert!(!exact.navigation || parity.navigation);
        prop_assert!(!exact.selection || parity.selection);
    }

    #[test]
    fn aggregates_are_rates(records in prop::collection::vec(arb_record(), 1..80)) {
        let s = Summary::from_records(&records, Judge::DDN).unwrap();
        let total: u64 = s.per_setting.iter().map(|x| x.episodes).sum();
        prop_assert_eq!(total, records.len() as u64);
        for st in &s.per_setting {
            for v in [st.nsr, st.nspl, st.ssr] {
                prop_assert!((0.0..=1.0).contains(&v.mean));
                prop_assert_eq!(v.std.is_some(), st.seeds.len() > 1);
            }
            prop_assert!(st.nspl.mean <= st.nsr.mean + 1e-9);
            prop_assert!(st.ssr.mean <= st.nsr.mean + 1e-9);
        }
        // Order of the records does not matter.
        let mut rev = records.clone();
        rev.reverse();
        let back = Summary::from_records(&rev, Judge::DDN).unwrap();
        for (a, b) in s.per_seed.iter().zip(&back.per_seed) {
            prop_assert_eq!(a.episodes, b.episodes);
            prop_assert!((a.nsr - b.nsr).abs() < 1e-12 && (a.nspl - b.nspl).abs() < 1e-9);
        }
    }

    #[test]
    fn records_round_trip_through_json(r in arb_record()) {
        let line = serde_json::to_string(&r).unwrap();
        let back: EpisodeRecord = serde_json::from_str(&line).unwrap();
        prop_assert_eq!(back, r);
    }
}
