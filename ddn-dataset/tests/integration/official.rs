//! The loader on the real official files in ../shared.

use ddn_dataset::{ObjectType, Quirk, Split, official};

#[test]
fn official_figures_and_quirks() {
    let Some(dir) = crate::official_dir() else {
        return;
    };
    let (ds, report) = official::load(&dir).unwrap();
    assert_eq!(ds.demands().len(), 2419);
    assert_eq!(report.listed_pairs, 5596);
    assert_eq!(ds.num_pairs(), 5595, "the repeated CounterTop is kept once");
    let used = ObjectType::ALL
        .iter()
        .filter(|t| !ds.inverse().demands_of(**t).is_empty())
        .count();
    assert_eq!(used, 109);
    let sizes: Vec<usize> = Split::ALL
        .iter()
        .map(|s| ds.splits().get(*s).len())
        .collect();
    assert_eq!(sizes, [174, 300, 1692, 241, 485]);

    let count = |f: fn(&Quirk) -> bool| report.quirks.iter().filter(|q| f(q)).count();
    assert!(report.quirks.iter().any(|q| matches!(q,
        Quirk::DuplicateObject { demand, object: ObjectType::CounterTop, location }
            if demand == "I need a workspace." && location.ends_with("instruction.json:476"))));
    assert_eq!(count(|q| matches!(q, Quirk::EmptyLg { .. })), 15);
    assert_eq!(count(|q| matches!(q, Quirk::LgWithoutWg { .. })), 88);
    assert_eq!(ds.lg_orphans().len(), 88);
    let unseen_in_train = count(|q| {
        matches!(
            q,
            Quirk::SplitOverlap {
                first: Split::Unseen,
                second: Split::AttributeTrain,
                ..
            }
        )
    });
    assert_eq!(unseen_in_train, 211);
    assert!(
        report
            .quirks
            .iter()
            .any(|q| matches!(q, Quirk::LgTrimmed { count } if *count > 20_000))
    );
    assert_eq!(count(|q| matches!(q, Quirk::Unassigned { .. })), 1);

    // LG strings are trimmed and carry the ten names.
    let id = ds.find("I want a comfortable chair to sit on.").unwrap();
    let d = ds.demand(id);
    assert_eq!(d.lg.len(), 10);
    assert_eq!(d.lg[0], "Armchair");
    assert!(d.lg.iter().all(|s| s.trim() == s));
    assert_eq!(
        d.objects,
        [ObjectType::ArmChair, ObjectType::Chair, ObjectType::Sofa]
    );
}

#[test]
fn official_export_round_trips() {
    let Some(dir) = crate::official_dir() else {
        return;
    };
    let (ds, _) = official::load(&dir).unwrap();
    let out = tempfile::tempdir().unwrap();
    official::export(&ds, out.path()).unwrap();
    let (back, report) = official::load(out.path()).unwrap();
    assert_eq!(back.demands(), ds.demands());
    assert_eq!(back.splits(), ds.splits());
    assert_eq!(back.lg_orphans(), ds.lg_orphans());
    // The exported copy is clean of the quirks the loader repaired.
    assert!(
        !report
            .quirks
            .iter()
            .any(|q| matches!(q, Quirk::DuplicateObject { .. } | Quirk::LgTrimmed { .. }))
    );
}
