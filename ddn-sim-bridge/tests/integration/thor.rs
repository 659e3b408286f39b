//! The AI2-THOR bridge against the fake `ai2thor` package in `tests/fake_ai2thor` (the
//! Controller's signatures, grid kinematics, made-up frames): the conformance suite, DDN's
//! settings, the facts it reports, and every fault. `cargo test thor` runs them.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use ddn_sim_bridge::thor::{SIDECAR, ThorPool};
use ddn_sim_bridge::{
    Action, EpisodeStart, House, Simulator, ThorConfig, ThorError, ThorSim, conformance,
    parse_house,
};

fn manifest() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Whether python3 runs here (the bridge's tests need it; the rest of ddn does not).
fn python() -> bool {
    let ok = std::process::Command::new("python3")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: python3 is not installed");
    }
    ok
}

/// The sidecar on the fake ai2thor.
fn fake(extra: &[(&str, &str)]) -> ThorConfig {
    let mut env = vec![(
        "PYTHONPATH".to_owned(),
        manifest().join("tests/fake_ai2thor").display().to_string(),
    )];
    env.extend(extra.iter().map(|(k, v)| (k.to_string(), v.to_string())));
    ThorConfig {
        env,
        start_timeout: Duration::from_secs(30),
        step_timeout: Duration::from_secs(30),
        ..ThorConfig::default()
    }
}

/// Two rooms with a doorway and a few objects, in ProcTHOR 1.0.0 JSON.
const HOUSE: &str = r#"{"metadata": {"schema": "1.0.0"},
 "rooms": [
  {"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 0, "y": 0, "z": 4}]},
  {"id": "room|2", "roomType": "LivingRoom", "floorPolygon": [{"x": 4, "y": 0, "z": 0}, {"x": 8, "y": 0, "z": 0}, {"x": 8, "y": 0, "z": 4}, {"x": 4, "y": 0, "z": 4}]}],
 "walls": [
  {"id": "wall|1|4|0|4|4", "polygon": [{"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 4, "y": 2.5, "z": 4}, {"x": 4, "y": 2.5, "z": 0}]}],
 "doors": [{"id": "door|1|2", "assetId": "Doorway_1", "wall0": "wall|1|4|0|4|4", "holePolygon": [{"x": 1.5, "y": 0, "z": 0}, {"x": 2.5, "y": 2.1, "z": 0}], "assetPosition": {"x": 2, "y": 1.05, "z": 0}}],
 "objects": [
  {"id": "Fridge|1|0", "assetId": "Fridge_1", "position": {"x": 0.5, "y": 0.9, "z": 3.4}, "rotation": {"x": 0, "y": 180, "z": 0}},
  {"id": "Sofa|2|0", "assetId": "Sofa_1", "position": {"x": 6, "y": 0.4, "z": 3.4}, "rotation": {"x": 0, "y": 180, "z": 0}},
  {"id": "Apple|1|1", "assetId": "Apple_1", "position": {"x": 2, "y": 0.05, "z": 3.0}}]}"#;

fn house() -> Arc<House> {
    Arc::new(parse_house(HOUSE, "two-rooms.json").unwrap().house)
}

#[test]
fn thor_sidecar_passes_the_conformance_suite_on_the_fake_ai2thor() {
    if !python() {
        return;
    }
    let house = house();
    let start = conformance::a_start(&house).unwrap();
    let make = || ThorSim::start(fake(&[]), house.clone(), HOUSE).unwrap();
    assert_eq!(
        conformance::run_all(make, &start).unwrap(),
        conformance::CHECKS.len()
    );
}

#[test]
fn thor_sidecar_sets_ddn_settings_and_reports_frames_and_objects() {
    if !python() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let record = dir.path().join("controller.json");
    let house = house();
    // The script file in the repository is the compiled-in sidecar.
    let script = manifest().join("python/ddn_thor.py");
    assert_eq!(std::fs::read_to_string(&script).unwrap(), SIDECAR);
    let cfg = ThorConfig {
        script: Some(script),
        ..fake(&[("FAKE_THOR_RECORD", &record.display().to_string())])
    };
    let mut sim = ThorSim::start(cfg, house.clone(), HOUSE).unwrap();
    assert_eq!(sim.ai2thor_version(), "5.0.0+fake");
    let args: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&record).unwrap()).unwrap();
    for (k, v) in [
        ("agentMode", serde_json::json!("default")),
        ("scene", serde_json::json!(2)),
        ("gridSize", serde_json::json!(0.05)),
        ("snapToGrid", serde_json::json!(true)),
        ("visibilityDistance", serde_json::json!(1.5)),
        ("fieldOfView", serde_json::json!(90)),
        ("rotateStepDegrees", serde_json::json!(30)),
        ("width", serde_json::json!(300)),
        ("height", serde_json::json!(300)),
        ("renderDepthImage", serde_json::json!(true)),
        ("renderInstanceSegmentation", serde_json::json!(true)),
    ] {
        assert_eq!(args[k], v, "{k} in {args}");
    }
    // Facing the apple (+z) from 1 m in front of it.
    let start = EpisodeStart {
        pose: ddn_sim_bridge::Pose::from_metres(2.0, 2.0, 0.0, 0.0),
        max_steps: 100,
    };
    let obs = sim.reset(&start).unwrap();
    assert_eq!(obs.pose, start.pose);
    let frame = obs.frame.unwrap();
    assert_eq!((frame.width, frame.height), (300, 300));
    assert_eq!(frame.rgb.len(), 300 * 300 * 3);
    assert!(frame.depth.iter().all(|d| *d == 1.5));
    let out = sim.step(Action::MoveAhead).unwrap();
    assert!(out.success());
    assert_eq!(out.observation.pose.iz, start.pose.iz + 5);
    let views = sim.object_views().unwrap();
    assert_eq!(views.len(), house.objects.len());
    let apple = views.iter().find(|v| v.object_id == "Apple|1|1").unwrap();
    assert!(apple.pixels > 0 && apple.bbox.is_some(), "{apple:?}");
    assert!((apple.planar_distance_m - 0.75).abs() < 1e-4, "{apple:?}");
    assert!(apple.in_success_range());
    let sofa = views.iter().find(|v| v.object_id == "Sofa|2|0").unwrap();
    assert_eq!((sofa.pixels, sofa.bbox), (0, None));
    // The instance ids of the frame come from AI2-THOR's segmentation: the same box.
    let frame = out.observation.frame.unwrap();
    let seen = frame.detections();
    let d = seen.iter().find(|d| d.object == apple.object).unwrap();
    assert_eq!(Some(d.bbox), apple.bbox);
    assert_eq!(d.pixels, apple.pixels);
    // Looks stop at the horizon limits, as in AI2-THOR.
    assert!(sim.step(Action::LookUp).unwrap().success());
    let up = sim.step(Action::LookUp).unwrap();
    assert!(!up.success() && up.observation.pose.horizon_deg() == -30);
}

/// A stand-in sidecar that says `hello` and then `then` to every request.
fn script(dir: &std::path::Path, hello: &str, then: &str) -> ThorConfig {
    let path = dir.join("sidecar.py");
    std::fs::write(
        &path,
        format!(
            "import sys\nprint({hello:?}, flush=True)\nfor line in sys.stdin:\n    print({then:?}, flush=True)\n"
        ),
    )
    .unwrap();
    ThorConfig {
        script: Some(path),
        ..fake(&[])
    }
}

#[test]
fn thor_faults_give_clear_errors() {
    if !python() {
        return;
    }
    let house = house();
    let start = EpisodeStart {
        pose: ddn_sim_bridge::Pose::from_metres(2.0, 2.0, 0.0, 0.0),
        max_steps: 100,
    };
    let err = |cfg: ThorConfig| ThorSim::start(cfg, house.clone(), HOUSE).unwrap_err();

    // No interpreter.
    let e = err(ThorConfig {
        python: "/nonexistent/python3".into(),
        ..fake(&[])
    });
    assert!(matches!(e, ThorError::Spawn { .. }), "{e}");
    assert!(e.to_string().contains("--thor-python"), "{e}");

    // No script.
    let e = err(ThorConfig {
        script: Some("/nonexistent/ddn_thor.py".into()),
        ..fake(&[])
    });
    assert!(matches!(e, ThorError::Died { .. }), "{e}");
    assert!(e.to_string().contains("nonexistent/ddn_thor.py"), "{e}");

    // ai2thor not installed.
    let empty = tempfile::tempdir().unwrap();
    let e = err(ThorConfig {
        env: vec![("PYTHONPATH".into(), empty.path().display().to_string())],
        ..ThorConfig::default()
    });
    assert!(matches!(e, ThorError::NotInstalled(_)), "{e}");
    assert!(e.to_string().contains("pip install ai2thor==5.0.0"), "{e}");

    // Another protocol version.
    let dir = tempfile::tempdir().unwrap();
    let e = err(script(
        dir.path(),
        r#"{"protocol": "ddn-thor", "version": 2}"#,
        "{}",
    ));
    assert!(matches!(e, ThorError::Protocol { .. }), "{e}");
    assert!(e.to_string().contains("ddn-thor version 2"), "{e}");

    // Garbage.
    let e = err(script(
        dir.path(),
        r#"{"protocol": "ddn-thor", "version": 1}"#,
        "Traceback (most recent call last): nonsense",
    ));
    assert!(matches!(e, ThorError::Garbage { .. }), "{e}");
    assert!(e.to_string().contains("Traceback"), "{e}");

    // Dying mid-episode: the exit status and the sidecar's last words; then every call fails.
    let mut sim = ThorSim::start(fake(&[("FAKE_THOR_DIE_AT", "3")]), house.clone(), HOUSE).unwrap();
    sim.reset(&start).unwrap();
    sim.step(Action::RotateLeft).unwrap();
    let e = sim.step(Action::MoveAhead).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, ThorError::Died { .. }), "{msg}");
    assert!(
        msg.contains("step MoveAhead (step 2)")
            && msg.contains("7")
            && msg.contains("dying as asked"),
        "{msg}"
    );
    let again = sim.step(Action::MoveAhead).unwrap_err();
    assert!(matches!(again, ThorError::Failed(_)), "{again}");

    // Hanging: stopped after the timeout.
    let cfg = ThorConfig {
        step_timeout: Duration::from_millis(1500),
        ..fake(&[("FAKE_THOR_HANG_AT", "2")])
    };
    let mut sim = ThorSim::start(cfg, house.clone(), HOUSE).unwrap();
    sim.reset(&start).unwrap();
    let t = std::time::Instant::now();
    let e = sim.step(Action::RotateRight).unwrap_err();
    assert!(matches!(e, ThorError::Timeout { .. }), "{e}");
    assert!(t.elapsed() < Duration::from_secs(20));
    assert!(e.to_string().contains("within 2 s"), "{e}");

    // A refused request is an error, not a fault: the sidecar goes on.
    let mut sim = ThorSim::start(fake(&[]), house.clone(), HOUSE).unwrap();
    let off = EpisodeStart {
        pose: ddn_sim_bridge::Pose::from_metres(20.0, 20.0, 0.0, 0.0),
        max_steps: 100,
    };
    let e = sim.reset(&off).unwrap_err();
    assert!(matches!(e, ThorError::Refused { .. }), "{e}");
    sim.reset(&start).unwrap();
}

#[test]
fn thor_pool_reuses_a_sidecar_for_the_next_house_and_drops_a_failed_one() {
    if !python() {
        return;
    }
    let pool = ThorPool::new();
    let first = house();
    // Another house: the same rooms, one object.
    let other_json = r#"{"rooms": [{"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 0, "y": 0, "z": 4}]}],
        "objects": [{"id": "Bed|1|0", "assetId": "Bed_1", "position": {"x": 2, "y": 0.3, "z": 3.2}}]}"#;
    let other = Arc::new(parse_house(other_json, "other.json").unwrap().house);
    let start = EpisodeStart {
        pose: ddn_sim_bridge::Pose::from_metres(2.0, 2.0, 0.0, 0.0),
        max_steps: 100,
    };
    let mut a = pool.start(fake(&[]), first.clone(), HOUSE).unwrap();
    a.reset(&start).unwrap();
    let pid = a.sidecar_pid();
    drop(a);
    assert_eq!(pool.idle(), 1);
    // The next house on the same process: AI2-THOR's Controller reset, its objects.
    let mut b = pool.start(fake(&[]), other.clone(), other_json).unwrap();
    assert_eq!(pool.idle(), 0);
    assert_eq!(b.sidecar_pid(), pid);
    b.reset(&start).unwrap();
    let views = b.object_views().unwrap();
    assert_eq!(views.len(), 1);
    assert!(
        views[0].object_id == "Bed|1|0" && views[0].pixels > 0,
        "{views:?}"
    );
    // Another configuration gets its own sidecar.
    let c = pool
        .start(
            ThorConfig {
                width: 64,
                height: 64,
                ..fake(&[])
            },
            first.clone(),
            HOUSE,
        )
        .unwrap();
    assert_ne!(c.sidecar_pid(), pid);
    drop((b, c));
    assert_eq!(pool.idle(), 2);
    // A sidecar that failed does not go back.
    let mut d = pool
        .start(
            ThorConfig {
                width: 64,
                height: 64,
                ..fake(&[("FAKE_THOR_DIE_AT", "2")])
            },
            first.clone(),
            HOUSE,
        )
        .unwrap();
    assert_eq!(
        pool.idle(),
        2,
        "the 64 px sidecar was idle but its configuration differs (env)"
    );
    d.reset(&start).unwrap();
    assert!(d.step(Action::MoveAhead).is_err());
    drop(d);
    assert_eq!(pool.idle(), 2);
}
