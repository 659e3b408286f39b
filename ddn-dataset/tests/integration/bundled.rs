//! The bundled dataset meets the rules its docs promise.

use std::collections::HashSet;

use ddn_dataset::{DatasetStats, NUM_OBJECT_TYPES, ObjectType, Split, official};

#[test]
fn bundled_meets_the_specification() {
    let ds = ddn_dataset::bundled().unwrap();
    assert!(ds.quirks().is_empty(), "{:?}", ds.quirks());
    let stats = DatasetStats::of(&ds);
    assert!(stats.instructions >= 600, "{}", stats.instructions);
    assert_eq!(stats.types_used, NUM_OBJECT_TYPES);
    for (t, n) in &stats.instructions_per_type {
        assert!(*n >= 10, "{t} satisfies only {n} demands");
    }
    assert!(
        (2.0..=2.6).contains(&stats.mean_types_per_instruction),
        "{}",
        stats.mean_types_per_instruction
    );
    assert!(
        (6.0..=10.0).contains(&stats.mean_words_per_instruction),
        "{}",
        stats.mean_words_per_instruction
    );
    // Ten LG names per demand, and many everyday objects outside the vocabulary.
    for d in ds.demands() {
        assert_eq!(d.lg.len(), 10, "{:?}", d.text);
        assert!(d.text.starts_with('I'), "not first person: {:?}", d.text);
    }
    assert!(stats.lg_outside_vocabulary > stats.lg_distinct / 2);
    // The paper's proportions, and no demand in two splits.
    let sizes: Vec<usize> = Split::ALL
        .iter()
        .map(|s| ds.splits().get(*s).len())
        .collect();
    assert_eq!(sizes[..2], [200, 300]);
    assert_eq!(sizes.iter().sum::<usize>(), ds.demands().len());
    let rest = ds.demands().len() - 500;
    assert_eq!(sizes[2], rest * 7 / 10);
    assert_eq!(sizes[3], rest / 10);
    let mut seen = HashSet::new();
    for s in Split::ALL {
        for id in ds.splits().get(s) {
            assert!(seen.insert(*id), "{id:?} in two splits");
        }
    }
}

#[test]
fn bundled_is_deterministic_and_pinned() {
    let a = ddn_dataset::bundled().unwrap();
    let b = ddn_dataset::bundled().unwrap();
    assert_eq!(a, b);
    // The split is drawn from a fixed seed; if a dependency update changes the draw, this
    // test says so before published numbers silently move.
    let first: Vec<u32> = a.splits().get(Split::Unseen)[..5]
        .iter()
        .map(|i| i.0)
        .collect();
    assert_eq!(first, PINNED_UNSEEN_PREFIX, "the bundled split changed");
}

const PINNED_UNSEEN_PREFIX: [u32; 5] = [2, 10, 14, 20, 29];

#[test]
fn bundled_sentences_are_original() {
    let Some(dir) = crate::official_dir() else {
        return;
    };
    let (official, _) = official::load(&dir).unwrap();
    let theirs: HashSet<String> = official
        .demands()
        .iter()
        .map(|d| d.text.trim().to_lowercase())
        .collect();
    let ours = ddn_dataset::bundled().unwrap();
    let copied: Vec<&str> = ours
        .demands()
        .iter()
        .filter(|d| theirs.contains(&d.text.trim().to_lowercase()))
        .map(|d| d.text.as_str())
        .collect();
    assert!(
        copied.is_empty(),
        "copied from the official files: {copied:?}"
    );
}

#[test]
fn bundled_exports_in_the_official_layout() {
    let ds = ddn_dataset::bundled().unwrap();
    let out = tempfile::tempdir().unwrap();
    let files = official::export(&ds, out.path()).unwrap();
    assert_eq!(files.len(), 10);
    let (back, report) = official::load(out.path()).unwrap();
    assert!(report.quirks.is_empty(), "{:?}", report.quirks);
    assert_eq!(back.demands(), ds.demands());
    assert_eq!(back.splits(), ds.splits());
    // answer.json is the inverse, by construction and by the loader's check.
    let inv = back.inverse();
    assert!(inv.demands_of(ObjectType::Cup).len() >= 10);
}
