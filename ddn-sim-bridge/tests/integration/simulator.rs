//! The embedded simulator: conformance, rendering facts, visibility rules.

use std::sync::Arc;

use ddn_sim_bridge::{
    Action, CameraConfig, EmbeddedSim, EpisodeStart, GeneratorConfig, HouseSplit, PreparedHouse,
    SimConfig, Simulator, conformance, generate_house,
};

#[test]
fn generated_houses_pass_the_conformance_suite() {
    let cfg = GeneratorConfig::default();
    for i in 0..5 {
        let house = Arc::new(generate_house(HouseSplit::Val.seed(i), &cfg).unwrap());
        let start = conformance::a_start(&house).unwrap();
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        for render in [true, false] {
            let make = || {
                EmbeddedSim::new(
                    SimConfig {
                        camera: CameraConfig::with_size(64, 64),
                        render,
                    },
                    prepared.clone(),
                )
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
    let mut sim = EmbeddedSim::new(
        SimConfig::default(),
        PreparedHouse::new(house.clone()).unwrap(),
    )
    .unwrap();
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
        let mut sim = EmbeddedSim::new(
            SimConfig {
                camera: CameraConfig::with_size(96, 96),
                render: false,
            },
            prepared,
        )
        .unwrap();
        sim.reset(&EpisodeStart {
            max_steps: 1000,
            ..start
        })
        .unwrap();
        for k in 0..200 {
            let a = if k % 9 == 4 {
                Action::RotateLeft
            } else if k % 13 == 0 {
                Action::LookDown
            } else {
                Action::MoveAhead
            };
            let out = sim.step(a).unwrap();
            if !out.success() && a == Action::MoveAhead {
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
    let mut sim = EmbeddedSim::new(
        SimConfig {
            camera: CameraConfig::with_size(32, 32),
            render: false,
        },
        PreparedHouse::new(house.clone()).unwrap(),
    )
    .unwrap();
    sim.reset(&start).unwrap();
    // Walk into the nearest wall: eventually a move fails, and the pose stays.
    let mut failed = false;
    for _ in 0..99 {
        let before = sim.pose().unwrap();
        let out = sim.step(Action::MoveAhead).unwrap();
        if !out.success() {
            assert_eq!(out.observation.pose, before);
            failed = true;
            break;
        }
    }
    assert!(failed, "never hit a wall in 99 moves");
}

#[test]
fn occlusion_culling_changes_no_pixel() {
    use ddn_sim_bridge::{Frame, Renderer};
    for (seed, w, h) in [
        (3u64, 120, 90),
        (44, 64, 64),
        (1_000_017, 300, 300),
        (2_000_009, 160, 120),
    ] {
        let house = Arc::new(generate_house(seed, &GeneratorConfig::default()).unwrap());
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        let start = conformance::a_start(&house).unwrap();
        let cam = CameraConfig::with_size(w, h);
        let mut culled = Renderer::new(cam).unwrap();
        let mut plain = Renderer::new(cam).unwrap();
        plain.set_occlusion_culling(false);
        let (mut a, mut b) = (Frame::new(&cam), Frame::new(&cam));
        let mut sim = EmbeddedSim::new(
            SimConfig {
                camera: cam,
                render: false,
            },
            prepared.clone(),
        )
        .unwrap();
        sim.reset(&EpisodeStart {
            max_steps: 10_000,
            ..start
        })
        .unwrap();
        for k in 0..80 {
            let act = [
                Action::MoveAhead,
                Action::MoveAhead,
                Action::RotateRight,
                Action::LookDown,
                Action::MoveAhead,
                Action::LookUp,
            ][k % 6];
            if !sim.step(act).unwrap().success() && act == Action::MoveAhead {
                sim.step(Action::RotateLeft).unwrap();
            }
            let p = sim.pose().unwrap();
            culled.render(&prepared.scene, &p, &mut a);
            plain.render(&prepared.scene, &p, &mut b);
            let empty: Vec<usize> = (0..b.ids.len()).filter(|&j| b.ids[j] == 0).collect();
            assert!(
                empty.is_empty(),
                "seed {seed}, step {k} at {p}: {} pixels show nothing, first at column {}, row {}",
                empty.len(),
                empty[0] % w as usize,
                empty[0] / w as usize
            );
            let diff = a.ids.iter().zip(&b.ids).filter(|(x, y)| x != y).count();
            assert_eq!(
                diff, 0,
                "seed {seed}, step {k} at {p}: {diff} pixels differ with culling"
            );
            assert_eq!(a, b);
        }
    }
}

/// The types agents and runners share across threads are `Send` and `Sync` (checked when
/// this compiles).
#[test]
fn shared_types_are_send_and_sync() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<EmbeddedSim>();
    send_sync::<PreparedHouse>();
    send_sync::<ddn_sim_bridge::Observation>();
    send_sync::<ddn_sim_bridge::StepOutcome>();
    send_sync::<ddn_sim_bridge::Frame>();
    send_sync::<ddn_sim_bridge::HouseRef>();
    send_sync::<ddn_sim_bridge::Episode>();
    send_sync::<ddn_sim_bridge::Expert>();
    send_sync::<ddn_sim_bridge::SimError>();
}

/// Random reachable poses of a house (every yaw and horizon), from a seeded stream.
fn random_poses(prepared: &PreparedHouse, n: usize, seed: u64) -> Vec<ddn_sim_bridge::Pose> {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (w, h, ox, oz) = prepared.nav.extent();
    let free: Vec<(i32, i32)> = (0..w as i32)
        .flat_map(|x| (0..h as i32).map(move |z| (ox + x, oz + z)))
        .filter(|&(x, z)| prepared.nav.is_free(x, z))
        .collect();
    (0..n)
        .map(|_| {
            let (ix, iz) = free[rng.random_range(0..free.len())];
            ddn_sim_bridge::Pose {
                ix,
                iz,
                yaw: rng.random_range(0..12u8),
                horizon: [-30i8, 0, 30, 60][rng.random_range(0..4)],
            }
        })
        .collect()
}

#[test]
fn scissored_and_id_only_renders_match_the_full_frame_inside_their_rectangle() {
    use ddn_sim_bridge::{Frame, Renderer};
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for (seed, w, h) in [(5u64, 300, 300), (2_000_004, 64, 64), (1_000_002, 97, 61)] {
        let house = Arc::new(generate_house(seed, &GeneratorConfig::default()).unwrap());
        let prepared = PreparedHouse::new(house).unwrap();
        let cam = CameraConfig::with_size(w, h);
        let mut full = Renderer::new(cam).unwrap();
        // One renderer for both partial kinds, so stale state from either would show.
        let mut part = Renderer::new(cam).unwrap();
        let (mut f, mut s) = (Frame::new(&cam), Frame::new(&cam));
        let (wi, hi) = (w as i32, h as i32);
        for (k, pose) in random_poses(&prepared, 40, seed).iter().enumerate() {
            full.render(&prepared.scene, pose, &mut f);
            let x0 = rng.random_range(-8..wi);
            let y0 = rng.random_range(-8..hi);
            let rect = match k % 4 {
                0 => [0, 0, wi - 1, hi - 1],
                1 => [x0, y0, x0 - 1, y0 + 5], // empty
                _ => [
                    x0,
                    y0,
                    x0 + rng.random_range(0..wi),
                    y0 + rng.random_range(0..hi),
                ],
            };
            let inside =
                |x: i32, y: i32| x >= rect[0] && x <= rect[2] && y >= rect[1] && y <= rect[3];
            if k % 2 == 0 {
                part.render_scissored(&prepared.scene, pose, &mut s, rect);
                for y in 0..hi {
                    for x in 0..wi {
                        let j = (y * wi + x) as usize;
                        if inside(x, y) {
                            assert_eq!(
                                (s.ids[j], &s.rgb[3 * j..3 * j + 3], s.depth[j].to_bits()),
                                (f.ids[j], &f.rgb[3 * j..3 * j + 3], f.depth[j].to_bits()),
                                "house {seed}, pose {k} ({pose}), pixel ({x}, {y}) in {rect:?}"
                            );
                        } else {
                            assert_eq!((s.ids[j], s.depth[j]), (0, f32::INFINITY));
                        }
                    }
                }
            }
            let window = part.render_ids(&prepared.scene, pose, rect);
            let r = window.rect();
            let mut seen = std::collections::BTreeMap::<u16, (u32, [u32; 4])>::new();
            let mut count = 0;
            for (x, y, id) in window.pixels() {
                count += 1;
                assert!(
                    inside(x as i32, y as i32),
                    "pixel ({x}, {y}) outside {rect:?}"
                );
                let j = (y * w + x) as usize;
                assert_eq!(
                    id, f.ids[j],
                    "house {seed}, pose {k}, id at ({x}, {y}) in {rect:?}"
                );
                let e = seen.entry(id).or_insert((0, [x, y, x, y]));
                e.0 += 1;
                e.1 = [e.1[0].min(x), e.1[1].min(y), e.1[2].max(x), e.1[3].max(y)];
            }
            let expected = if r[0] > r[2] || r[1] > r[3] {
                0
            } else {
                (r[2] - r[0] + 1) * (r[3] - r[1] + 1)
            };
            assert_eq!(count, expected, "the window covers its clamped rectangle");
            for (&id, &(n, [x0, y0, x1, y1])) in seen.iter().filter(|(id, _)| **id > 0) {
                let d = window.detection(id).unwrap();
                assert_eq!((d.object, d.pixels), (id as usize - 1, n));
                assert_eq!(d.bbox, ddn_metrics::BBox::from_inclusive(x0, y0, x1, y1));
            }
            assert!(window.detection(0).is_none());
        }
    }
}

#[test]
fn every_object_pixel_lies_inside_its_object_rect() {
    use ddn_sim_bridge::{Frame, Renderer};
    let (mut pixels, mut clipped, mut tighter) = (0usize, 0usize, 0usize);
    for (seed, w, h) in [(5u64, 300, 300), (2_000_004, 64, 64), (1_000_002, 97, 61)] {
        let house = Arc::new(generate_house(seed, &GeneratorConfig::default()).unwrap());
        let prepared = PreparedHouse::new(house.clone()).unwrap();
        let cam = CameraConfig::with_size(w, h);
        let mut r = Renderer::new(cam).unwrap();
        let mut f = Frame::new(&cam);
        for (k, pose) in random_poses(&prepared, 40, seed).iter().enumerate() {
            r.render(&prepared.scene, pose, &mut f);
            for (t, o) in house.objects.iter().enumerate() {
                let Some(rect) = r.object_rect(&prepared.scene, pose, t) else {
                    clipped += 1;
                    continue;
                };
                let radius =
                    0.5 * (o.size[0].powi(2) + o.size[1].powi(2) + o.size[2].powi(2)).sqrt();
                if let Some(s) = r.sphere_rect(pose, o.center, radius) {
                    let area = |q: [i32; 4]| {
                        (q[2] - q[0] + 1).max(0) as i64 * (q[3] - q[1] + 1).max(0) as i64
                    };
                    tighter += usize::from(area(rect) < area(s));
                }
                for (j, &id) in f.ids.iter().enumerate() {
                    if id as usize == t + 1 {
                        pixels += 1;
                        let (x, y) = ((j % w as usize) as i32, (j / w as usize) as i32);
                        assert!(
                            x >= rect[0] && x <= rect[2] && y >= rect[1] && y <= rect[3],
                            "house {seed}, pose {k} ({pose}), object {t}: pixel ({x}, {y}) \
                             outside {rect:?}"
                        );
                    }
                }
            }
        }
    }
    assert!(pixels > 10_000, "{pixels} object pixels checked");
    assert!(
        clipped > 0 && tighter > 100,
        "{clipped} clipped, {tighter} tighter"
    );
    // Not an object: no rectangle.
    let house = Arc::new(generate_house(5, &GeneratorConfig::default()).unwrap());
    let prepared = PreparedHouse::new(house.clone()).unwrap();
    let r = Renderer::new(CameraConfig::with_size(64, 64)).unwrap();
    let pose = random_poses(&prepared, 1, 5)[0];
    assert!(
        r.object_rect(&prepared.scene, &pose, house.objects.len())
            .is_none()
    );
}
