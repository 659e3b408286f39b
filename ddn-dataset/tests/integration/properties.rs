//! Laws that hold for every dataset: proptest.

use std::collections::HashSet;

use ddn_dataset::{Dataset, Demand, DemandId, ObjectType, Split, SplitSizes, Splits};
use proptest::prelude::*;
use rand::SeedableRng;

fn arb_demands() -> impl Strategy<Value = Vec<Demand>> {
    prop::collection::vec(
        (
            prop::collection::btree_set(0usize..ObjectType::ALL.len(), 1..6),
            prop::collection::vec("[a-z]{1,8}( [a-z]{1,8})?", 0..10),
        ),
        1..60,
    )
    .prop_map(|rows| {
        rows.into_iter()
            .enumerate()
            .map(|(i, (types, lg))| Demand {
                text: format!("I need thing number {i}."),
                objects: types.into_iter().map(|t| ObjectType::ALL[t]).collect(),
                lg,
            })
            .collect()
    })
}

proptest! {
    #[test]
    fn random_splits_are_disjoint_and_valid(
        n in 0usize..400,
        seen in 0usize..100,
        unseen in 0usize..100,
        seed in any::<u64>(),
    ) {
        let sizes = SplitSizes { seen, unseen, attribute_per_mille: [700, 100, 200] };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        match Splits::random(n, sizes, &mut rng) {
            Err(_) => prop_assert!(seen + unseen > n),
            Ok(s) => {
                let mut all = HashSet::new();
                for split in Split::ALL {
                    for id in s.get(split) {
                        prop_assert!(id.index() < n);
                        prop_assert!(all.insert(*id));
                    }
                }
                prop_assert_eq!(all.len(), n);
                prop_assert_eq!(s.get(Split::Seen).len(), seen);
                // Same seed, same splits.
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                prop_assert_eq!(Splits::random(n, sizes, &mut rng).unwrap(), s);
            }
        }
    }

    #[test]
    fn inverse_index_is_consistent(demands in arb_demands()) {
        let ds = Dataset::new("p", demands, vec![], Splits::default()).unwrap();
        let inv = ds.inverse();
        for id in ds.ids() {
            for t in ObjectType::ALL {
                prop_assert_eq!(
                    ds.demand(id).is_satisfied_by(t),
                    inv.demands_of(t).contains(&id)
                );
            }
        }
        let total: usize = inv.iter().map(|(_, d)| d.len()).sum();
        prop_assert_eq!(total, ds.num_pairs());
    }

    #[test]
    fn serde_round_trips(demands in arb_demands(), seed in any::<u64>()) {
        let json = serde_json::to_string(&demands).unwrap();
        let back: Vec<Demand> = serde_json::from_str(&json).unwrap();
        prop_assert_eq!(&back, &demands);
        let n = demands.len();
        let sizes = SplitSizes { seen: n / 4, unseen: n / 4, attribute_per_mille: [700, 100, 200] };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let splits = Splits::random(n, sizes, &mut rng).unwrap();
        let json = serde_json::to_string(&splits).unwrap();
        let back: Splits = serde_json::from_str(&json).unwrap();
        prop_assert_eq!(back, splits);
        let _ = DemandId(0);
    }

    #[test]
    fn export_then_load_is_identity(demands in arb_demands(), seed in any::<u64>()) {
        let n = demands.len();
        let sizes = SplitSizes { seen: n / 3, unseen: n / 3, attribute_per_mille: [700, 100, 200] };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let splits = Splits::random(n, sizes, &mut rng).unwrap();
        let ds = Dataset::new("p", demands, vec![], splits).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let exported = ddn_dataset::official::export(&ds, dir.path());
        if let Some(split) = Split::ALL.into_iter().find(|s| ds.splits().get(*s).is_empty()) {
            // The official layout needs every split non-empty: export refuses, naming it.
            let e = exported.unwrap_err().to_string();
            prop_assert!(e.contains(ddn_dataset::official::split_files(split).0), "{}", e);
            return Ok(());
        }
        exported.unwrap();
        let (back, _) = ddn_dataset::official::load(dir.path()).unwrap();
        // LG lists lose exact repeats (case-insensitive) on load, as documented.
        for (a, b) in back.demands().iter().zip(ds.demands()) {
            prop_assert_eq!(&a.text, &b.text);
            prop_assert_eq!(&a.objects, &b.objects);
            let mut seen = HashSet::new();
            let dedup: Vec<&String> = b.lg.iter().filter(|s| seen.insert(s.to_lowercase())).collect();
            prop_assert_eq!(a.lg.iter().collect::<Vec<_>>(), dedup);
        }
        prop_assert_eq!(back.splits(), ds.splits());
    }
}
