//! The A* expert: optimal (equal to breadth-first search), and its plans work in the
//! simulator.

use std::sync::Arc;

use ddn_sim_bridge::{
    Action, EmbeddedSim, Expert, ExpertConfig, GeneratorConfig, PreparedHouse, SimConfig,
    Simulator, generate_house, targets_of,
};
use rand::{RngExt, SeedableRng};

#[test]
fn a_star_cost_equals_breadth_first_cost() {
    let cfg = GeneratorConfig {
        max_rooms: 2,
        ..GeneratorConfig::default()
    };
    let mut expert = Expert::new(ExpertConfig {
        max_steps: 40,
        ..ExpertConfig::default()
    })
    .unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let mut compared = 0;
    for seed in 0..6u64 {
        let house = Arc::new(generate_house(seed, &cfg).unwrap());
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        let types = house.object_types();
        for _ in 0..3 {
            let t = types[rng.random_range(0..types.len())];
            let targets = targets_of(&house, &[t]);
            let start = ddn_sim_bridge::conformance::a_start(&house).unwrap().pose;
            let a = expert.plan(&prepared, start, &targets);
            let b = expert.plan_bfs(&prepared, start, &targets);
            match (&a, &b) {
                (Ok(pa), Ok(pb)) => {
                    assert_eq!(pa.actions.len(), pb.actions.len(), "house {seed}, {t}");
                    compared += 1;
                }
                (Err(_), Err(_)) => {}
                _ => panic!("house {seed}, {t}: A* {a:?} vs BFS {b:?}"),
            }
        }
    }
    assert!(compared >= 8, "only {compared} plans compared");
}

#[test]
fn expert_plans_reach_a_seen_target_in_the_simulator() {
    let cfg = GeneratorConfig::default();
    let mut expert = Expert::new(ExpertConfig::default()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let (mut ok, mut total) = (0, 0);
    for seed in 10..22u64 {
        let house = Arc::new(generate_house(seed, &cfg).unwrap());
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        let types = house.object_types();
        let t = types[rng.random_range(0..types.len())];
        let targets = targets_of(&house, &[t]);
        let start = ddn_sim_bridge::conformance::a_start(&house).unwrap().pose;
        let Ok(plan) = expert.plan(&prepared, start, &targets) else {
            continue;
        };
        assert_eq!(plan.actions.last(), Some(&Action::Done));
        assert_eq!(plan.poses.len(), plan.actions.len());
        let mut sim = EmbeddedSim::new(SimConfig {
            render: false,
            ..SimConfig::default()
        })
        .unwrap();
        sim.reset_prepared(&prepared, start, 100).unwrap();
        for (k, a) in plan.actions[..plan.actions.len() - 1].iter().enumerate() {
            let out = sim.step(*a).unwrap();
            assert!(out.success, "house {seed}: expert action {k} ({a}) failed");
            assert_eq!(out.observation.pose, plan.poses[k + 1]);
        }
        total += 1;
        let views = sim.object_views().unwrap();
        if views
            .iter()
            .any(|v| targets.contains(&v.object) && v.in_success_range())
        {
            ok += 1;
        }
    }
    assert!(total >= 8, "{total}");
    // The expert's 96×96 goal test and the agent's 300×300 frame agree (a finer frame can
    // only show more pixels of an object the coarse one shows).
    assert_eq!(ok, total);
}
