//! The embedded simulator: conformance, rendering facts, visibility rules.

use std::sync::Arc;

use ddn_sim_bridge::{
    Action, CameraConfig, EmbeddedSim, GeneratorConfig, HouseSplit, PreparedHouse, SimConfig,
    Simulator, conformance, generate_house,
};

#[test]
fn generated_houses_pass_the_conformance_suite() {
    let cfg = GeneratorConfig::default();
    for i in 0..5 {
        let house = Arc::new(generate_house(HouseSplit::Val.seed(i), &cfg).unwrap());
        let start = conformance::a_start(&house).unwrap();
        for render in [true, false] {
            let make = || {
                EmbeddedSim::new(SimConfig {
                    camera: CameraConfig::with_size(64, 64),
                    render,
                })
                .unwrap()
            };
            assert_eq!(
                conformance::run_all(make, &start).unwrap(),
                conformance::CHECKS.len()
            );
        }
    }
}

#[test]
fn frames_have_depth_ids_and_consistent_boxes() {
    let house = Arc::new(generate_house(21, &GeneratorConfig::default()).unwrap());
    let start = conformance::a_start(&house).unwrap();
    let mut sim = EmbeddedSim::new(SimConfig::default()).unwrap();
    sim.reset(&start).unwrap();
    for _ in 0..12 {
        let out = sim.step(Action::RotateRight).unwrap();
        let f = out.observation.frame.unwrap();
        assert_eq!((f.width, f.height), (300, 300));
        // The house is closed: every pixel shows something at a finite, positive depth.
        assert!(f.ids.iter().all(|&i| i != 0));
        assert!(
            f.depth
                .iter()
                .all(|d| d.is_finite() && *d > 0.0 && *d < 30.0)
        );
        for d in f.detections() {
            let b = d.bbox;
            assert!(b.area() >= d.pixels as f32, "box smaller than its pixels");
            assert!(b.x1 <= 300.0 && b.y1 <= 300.0);
        }
    }
}

#[test]
fn visibility_and_success_range_differ_as_documented() {
    // Over a few houses, find objects seen within 1.5 m planar but farther than 1.5 m from
    // the camera (low objects), and check each view against both definitions.
    let cfg = GeneratorConfig::default();
    let mut success_not_visible = 0;
    for i in 0..6 {
        let house = Arc::new(generate_house(HouseSplit::Train.seed(100 + i), &cfg).unwrap());
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        let start = conformance::a_start(&house).unwrap();
        let mut sim = EmbeddedSim::new(SimConfig {
            camera: CameraConfig::with_size(96, 96),
            render: false,
        })
        .unwrap();
        sim.reset_prepared(&prepared, start.pose, 1000).unwrap();
        for k in 0..200 {
            let a = if k % 9 == 4 {
                Action::RotateLeft
            } else if k % 13 == 0 {
                Action::LookDown
            } else {
                Action::MoveAhead
            };
            let out = sim.step(a).unwrap();
            if !out.success && a == Action::MoveAhead {
                sim.step(Action::RotateRight).unwrap();
            }
            if k % 10 != 0 {
                continue;
            }
            for v in sim.object_views().unwrap() {
                assert_eq!(v.visible(), v.pixels > 0 && v.camera_distance_m <= 1.5);
                assert_eq!(
                    v.in_success_range(),
                    v.pixels > 0 && v.planar_distance_m <= 1.5
                );
                assert!(v.planar_distance_m <= v.camera_distance_m + 1e-5);
                assert_eq!(v.pixels > 0, v.bbox.is_some());
                if v.in_success_range() && !v.visible() {
                    success_not_visible += 1;
                }
                let fact = v.fact();
                assert_eq!(fact.in_frame, v.pixels > 0);
            }
        }
    }
    assert!(
        success_not_visible > 0,
        "expected low objects in success range but not AI2-THOR-visible"
    );
}

#[test]
fn blocked_moves_leave_the_pose_unchanged() {
    let house = Arc::new(generate_house(8, &GeneratorConfig::default()).unwrap());
    let start = conformance::a_start(&house).unwrap();
    let mut sim = EmbeddedSim::new(SimConfig {
        camera: CameraConfig::with_size(32, 32),
        render: false,
    })
    .unwrap();
    sim.reset(&start).unwrap();
    // Walk into the nearest wall: eventually a move fails, and the pose stays.
    let mut failed = false;
    for _ in 0..99 {
        let before = sim.pose().unwrap();
        let out = sim.step(Action::MoveAhead).unwrap();
        if !out.success {
            assert_eq!(out.observation.pose, before);
            failed = true;
            break;
        }
    }
    assert!(failed, "never hit a wall in 99 moves");
}
