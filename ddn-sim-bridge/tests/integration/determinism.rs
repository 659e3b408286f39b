//! Same seed, same bits: houses, frames, episodes.

use std::sync::Arc;

use ddn_sim_bridge::{
    Action, EmbeddedSim, GeneratorConfig, HouseSplit, PreparedHouse, SimConfig, Simulator,
    conformance, generate_house,
};

fn fnv(bytes: impl Iterator<Item = u8>) -> u64 {
    let bytes: Vec<u8> = bytes.collect();
    ddn_dataset::hash::fnv1a(ddn_dataset::hash::FNV_OFFSET, &bytes)
}

#[test]
fn same_seed_same_house_same_frames() {
    let cfg = GeneratorConfig::default();
    for seed in [HouseSplit::Train.seed(11), HouseSplit::Test.seed(4)] {
        let a = Arc::new(generate_house(seed, &cfg).unwrap());
        let b = Arc::new(generate_house(seed, &cfg).unwrap());
        assert_eq!(a, b);
        assert_eq!(
            serde_json::to_string(&*a).unwrap(),
            serde_json::to_string(&*b).unwrap()
        );
        let start = conformance::a_start(&a).unwrap();
        let mut hashes = Vec::new();
        for house in [&a, &b] {
            let prepared = PreparedHouse::new(house.clone()).unwrap();
            let mut sim = EmbeddedSim::new(SimConfig::default(), prepared).unwrap();
            sim.reset(&start).unwrap();
            let mut h = Vec::new();
            for k in 0..20 {
                let act = [
                    Action::MoveAhead,
                    Action::RotateRight,
                    Action::LookDown,
                    Action::MoveAhead,
                    Action::LookUp,
                ][k % 5];
                let out = sim.step(act).unwrap();
                let f = out.observation.frame.unwrap();
                h.push((
                    fnv(f.rgb.iter().copied()),
                    fnv(f.depth.iter().flat_map(|d| d.to_le_bytes())),
                    fnv(f.ids.iter().flat_map(|d| d.to_le_bytes())),
                ));
            }
            hashes.push(h);
        }
        assert_eq!(hashes[0], hashes[1]);
    }
}

#[test]
fn different_seeds_differ() {
    let cfg = GeneratorConfig::default();
    let a = generate_house(1, &cfg).unwrap();
    let b = generate_house(2, &cfg).unwrap();
    assert_ne!(a, b);
}
