//! The A* expert: optimal (equal to breadth-first search), and its plans work in the
//! simulator.

use std::sync::Arc;

use ddn_sim_bridge::{
    Action, EmbeddedSim, EpisodeStart, Expert, ExpertConfig, GeneratorConfig, PreparedHouse,
    SimConfig, Simulator, generate_house, targets_of,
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
        let mut sim = EmbeddedSim::new(
            SimConfig {
                render: false,
                ..SimConfig::default()
            },
            prepared.clone(),
        )
        .unwrap();
        sim.reset(&EpisodeStart {
            pose: start,
            max_steps: 100,
        })
        .unwrap();
        for (k, a) in plan.actions[..plan.actions.len() - 1].iter().enumerate() {
            let out = sim.step(*a).unwrap();
            assert!(
                out.success(),
                "house {seed}: expert action {k} ({a}) failed"
            );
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

#[test]
fn enclosed_objects_never_show_a_pixel() {
    use ddn_sim_bridge::expert::enclosed;
    let cfg = GeneratorConfig::default();
    let (mut enclosed_seen, mut checked) = (0, 0);
    for seed in 0..30u64 {
        let house = Arc::new(generate_house(seed, &cfg).unwrap());
        let inside: Vec<usize> = (0..house.objects.len())
            .filter(|&i| enclosed(&house, i))
            .collect();
        for &i in &inside {
            let parent = house.objects[i]
                .parent
                .map(|p| house.objects[p].object_type);
            assert!(parent.is_some(), "an enclosed object has a parent");
        }
        enclosed_seen += inside.len();
        if inside.is_empty() {
            continue;
        }
        // Walk the house: no frame ever shows an enclosed object.
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        let start = ddn_sim_bridge::conformance::a_start(&house).unwrap().pose;
        let mut sim = EmbeddedSim::new(
            SimConfig {
                camera: ddn_sim_bridge::CameraConfig::with_size(96, 96),
                render: false,
            },
            prepared,
        )
        .unwrap();
        sim.reset(&EpisodeStart {
            pose: start,
            max_steps: 10_000,
        })
        .unwrap();
        for k in 0..150 {
            let a = [
                Action::MoveAhead,
                Action::MoveAhead,
                Action::RotateRight,
                Action::LookDown,
                Action::MoveAhead,
                Action::LookUp,
            ][k % 6];
            if !sim.step(a).unwrap().success() {
                sim.step(Action::RotateLeft).unwrap();
            }
            for v in sim.object_views().unwrap() {
                if inside.contains(&v.object) {
                    assert_eq!(
                        v.pixels, 0,
                        "house {seed}: enclosed {} shows {} pixels",
                        v.object_id, v.pixels
                    );
                    checked += 1;
                }
            }
        }
        // Pillows on beds and plates on tables are not enclosed.
        for (i, o) in house.objects.iter().enumerate() {
            if matches!(
                o.object_type,
                ddn_dataset::ObjectType::Pillow | ddn_dataset::ObjectType::Plate
            ) {
                assert!(!enclosed(&house, i), "{}", o.id);
            }
        }
    }
    assert!(
        enclosed_seen > 0 && checked > 0,
        "no enclosed objects found ({enclosed_seen}, {checked})"
    );
}
