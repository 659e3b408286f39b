//! Integration tests of ddn-policy: episode lists, rollouts, the evaluation runner, the run
//! folder, and the simulator seam (a scripted simulator written here).

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

mod learned;
mod scripted;

use std::sync::OnceLock;

use ddn_dataset::Dataset;
use ddn_metrics::{Judge, Setting, Summary};
use ddn_policy::eval::{
    EpisodeListConfig, EpisodeLists, HouseSet, evaluate, make_episode_lists, read_records,
};
use ddn_policy::run::RecordLog;
use ddn_policy::{OracleAgent, PolicyError, RandomAgent, rollout};
use ddn_sim_bridge::{CameraConfig, Episode, HouseRef, SimConfig};

fn sim_cfg(size: u32) -> SimConfig {
    SimConfig {
        camera: CameraConfig::with_size(size, size),
        render: false,
    }
}

struct Fixture {
    dataset: Dataset,
    houses: HouseSet,
    lists: EpisodeLists,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dataset = ddn_dataset::bundled().unwrap();
        let mut cfg = EpisodeListConfig::new(&dataset);
        cfg.per_setting = 6;
        cfg.houses_per_split = 8;
        let houses = HouseSet::generate(cfg.house_seeds(), &cfg.generator).unwrap();
        let lists = make_episode_lists(&dataset, &cfg, &houses).unwrap();
        Fixture {
            dataset,
            houses,
            lists,
        }
    })
}

#[test]
fn episode_lists_are_deterministic_and_cover_the_settings() {
    let f = fixture();
    assert_eq!(f.lists.episodes.len(), 24);
    for s in Setting::ALL {
        assert_eq!(
            f.lists.episodes.iter().filter(|e| e.setting == s).count(),
            6
        );
    }
    let again = make_episode_lists(&f.dataset, &f.lists.config, &f.houses).unwrap();
    assert_eq!(again, f.lists);
    let json = serde_json::to_string(&f.lists).unwrap();
    let back: EpisodeLists = serde_json::from_str(&json).unwrap();
    assert_eq!(back, f.lists);
    // Seen-instruction episodes use seen demands, unseen ones unseen demands.
    for e in &f.lists.episodes {
        let id = f.dataset.find(&e.demand).unwrap();
        let splits = f.dataset.splits().splits_of(id);
        let want = if matches!(
            e.setting,
            Setting::SeenHouseSeenInstruction | Setting::UnseenHouseSeenInstruction
        ) {
            ddn_dataset::Split::Seen
        } else {
            ddn_dataset::Split::Unseen
        };
        assert!(
            splits.contains(&want),
            "{} is not a {want} demand",
            e.demand
        );
        assert_eq!(e.expert_actions.last(), Some(&ddn_sim_bridge::Action::Done));
    }
}

#[test]
fn the_oracle_succeeds_with_spl_one_and_random_is_seeded() {
    let f = fixture();
    for e in &f.lists.episodes {
        let mut sim = f.houses.simulator(&e.house, sim_cfg(300)).unwrap();
        let r = rollout(&mut sim, e, &mut OracleAgent::new(), 0, false).unwrap();
        let s = Judge::DDN.score(&r.record);
        assert!(s.navigation && s.selection, "{}: {:?}", e.id, r.record);
        assert!((s.spl - 1.0).abs() < 1e-5, "{}: spl {}", e.id, s.spl);
        // Random: same seed, same episode, same bits.
        let a = rollout(&mut sim, e, &mut RandomAgent::new(7), 0, false).unwrap();
        let b = rollout(&mut sim, e, &mut RandomAgent::new(7), 0, false).unwrap();
        assert_eq!(a.record, b.record);
        assert_eq!(a.actions, b.actions);
    }
}

#[test]
fn evaluation_appends_resumes_and_survives_a_torn_line() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("records.jsonl");
    let make = |seed: u64, e: &Episode| RandomAgent::new(seed * 1_000 + e.id.len() as u64);
    let sims = |h: &HouseRef| f.houses.simulator(h, sim_cfg(64));
    let run = |seeds: &[u64]| {
        let mut records = RecordLog::open(&log).unwrap();
        evaluate(
            &f.lists.episodes,
            seeds,
            sims,
            make,
            &mut records,
            &|_, _| {},
        )
        .unwrap()
    };
    let all = run(&[0, 1]);
    assert_eq!(all.len(), 48);
    let text = std::fs::read_to_string(&log).unwrap();
    assert_eq!(text.lines().count(), 48);
    // A rerun finds everything done and adds nothing.
    let again = run(&[0, 1]);
    assert_eq!(again, all);
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 48);
    // Kill mid-write: drop the last 10 records and tear the next one.
    let lines: Vec<&str> = text.lines().collect();
    let mut torn = lines[..37].join("\n");
    torn.push('\n');
    torn.push_str(&lines[37][..lines[37].len() / 2]);
    std::fs::write(&log, torn).unwrap();
    assert_eq!(read_records(&log).unwrap().len(), 37);
    let resumed = run(&[0, 1]);
    assert_eq!(resumed, all, "a resumed run gives the same records");
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 48);
    // Asking for one seed returns that seed's records only, from the same log.
    let one = run(&[1]);
    assert_eq!(one.len(), 24);
    assert!(one.iter().all(|r| r.seed == 1));
    // The table over seeds.
    let s = Summary::from_records(&resumed, Judge::DDN).unwrap();
    assert_eq!(s.per_setting.len(), 4);
    assert!(s.per_setting.iter().all(|x| x.seeds == [0, 1]));
}

#[test]
fn a_corrupt_record_line_is_an_error_with_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("records.jsonl");
    std::fs::write(&log, "{\"nope\": 1}\n{\"also\": 2}\n").unwrap();
    let e = read_records(&log).unwrap_err().to_string();
    assert!(e.contains("records.jsonl:1:"), "{e}");
}

#[test]
fn a_repeated_record_is_an_error_not_counted_twice() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("records.jsonl");
    let mut records = RecordLog::open(&log).unwrap();
    evaluate(
        &f.lists.episodes[..3],
        &[0],
        |h: &HouseRef| f.houses.simulator(h, sim_cfg(32)),
        |_, _| RandomAgent::new(1),
        &mut records,
        &|_, _| {},
    )
    .unwrap();
    // Copy the second line to the end: the file now holds (0, episode 1) twice.
    let text = std::fs::read_to_string(&log).unwrap();
    let second = text.lines().nth(1).unwrap().to_owned();
    std::fs::write(&log, format!("{text}{second}\n")).unwrap();
    let e = read_records(&log).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::DuplicateRecord {
                line: 4,
                first: 2,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("records.jsonl:4"), "{e}");
    // A complete last record without its newline (edited by hand): the next append starts
    // a new line, so the file stays one record a line.
    let lines: Vec<&str> = text.lines().collect();
    std::fs::write(&log, format!("{}\n\n{}", lines[0], lines[1])).unwrap();
    let mut records = RecordLog::open(&log).unwrap();
    evaluate(
        &f.lists.episodes[2..3],
        &[0],
        |h: &HouseRef| f.houses.simulator(h, sim_cfg(32)),
        |_, _| RandomAgent::new(1),
        &mut records,
        &|_, _| {},
    )
    .unwrap();
    let after = std::fs::read_to_string(&log).unwrap();
    assert_eq!(after.lines().count(), 4, "{after}");
    assert_eq!(read_records(&log).unwrap().len(), 3);
    // A complete (newline-terminated) bad last line is damage, not a torn write.
    std::fs::write(
        &log,
        format!("{}\n{{\"x\": 1}}\n", text.lines().next().unwrap()),
    )
    .unwrap();
    let e = read_records(&log).unwrap_err().to_string();
    assert!(e.contains("records.jsonl:2: not an episode record"), "{e}");
}

#[test]
fn the_runner_gives_oracle_facts_only_to_privileged_agents() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    for privileged in [false, true] {
        let seen = std::sync::Mutex::new(Vec::new());
        let mut records = RecordLog::open(&dir.path().join(format!("{privileged}.jsonl"))).unwrap();
        evaluate(
            &f.lists.episodes[..4],
            &[0],
            |h: &HouseRef| f.houses.simulator(h, sim_cfg(32)),
            |_, _| scripted::Probe::new(privileged, &seen),
            &mut records,
            &|_, _| {},
        )
        .unwrap();
        let seen = seen.into_inner().unwrap();
        assert_eq!(seen, vec![privileged; 4]);
    }
    // A starred baseline run without the facts says so.
    let e = f.lists.episodes[0].clone();
    let mut sim = f.houses.simulator(&e.house, sim_cfg(32)).unwrap();
    let mut oracle = scripted::Unprivileged(OracleAgent::new());
    let err = rollout(&mut sim, &e, &mut oracle, 0, false)
        .unwrap_err()
        .to_string();
    assert!(err.contains("privileged baseline"), "{err}");
}

#[test]
fn rollout_and_evaluate_drive_a_scripted_simulator() {
    let episodes = scripted::episodes();
    // The rollout: a scripted agent walks into the corridor's end and calls Done there.
    let mut sim = scripted::Corridor::new(&HouseRef::Scene("corridor".into())).unwrap();
    let r = rollout(
        &mut sim,
        &episodes[0],
        &mut scripted::Walker::new(3),
        0,
        true,
    )
    .unwrap();
    assert_eq!(r.actions.len(), 4);
    assert_eq!(r.frames.len(), 4);
    assert!(r.record.called_done);
    assert_eq!(r.record.predicted_box, Some(scripted::TARGET_BOX));
    let s = Judge::DDN.score(&r.record);
    assert!(s.navigation && s.selection, "{:?}", r.record);
    // Blocked moves are reported to the agent (the fourth move hits the wall).
    let mut sim = scripted::Corridor::new(&HouseRef::Scene("corridor".into())).unwrap();
    let r = rollout(
        &mut sim,
        &episodes[0],
        &mut scripted::Walker::new(6),
        0,
        false,
    )
    .unwrap();
    assert_eq!(r.poses.iter().map(|p| p.iz).max(), Some(3 * 5));
    // evaluate over two houses and two seeds through the factory, resumable.
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("records.jsonl");
    let mut records = RecordLog::open(&log).unwrap();
    let made = std::sync::atomic::AtomicUsize::new(0);
    let factory = |h: &HouseRef| {
        made.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        scripted::Corridor::new(h)
    };
    let out = evaluate(
        &episodes,
        &[0, 1],
        factory,
        |seed, _| scripted::Walker::new(2 + seed as u32),
        &mut records,
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(out.len(), 4);
    assert_eq!(made.load(std::sync::atomic::Ordering::Relaxed), 4);
    let summary = Summary::from_records(&out, Judge::DDN).unwrap();
    assert_eq!(summary.per_setting.len(), 1);
    // Seed 0 walks 2 cells (too far), seed 1 walks 3 (in range): NSR 0 then 1.
    assert!(
        out.iter()
            .filter(|r| r.seed == 0)
            .all(|r| !Judge::DDN.score(r).navigation)
    );
    assert!(
        out.iter()
            .filter(|r| r.seed == 1)
            .all(|r| Judge::DDN.score(r).navigation)
    );
    // A house the factory does not know fails the run naming the episode.
    let mut records = RecordLog::open(&dir.path().join("b.jsonl")).unwrap();
    let mut bad = episodes.clone();
    bad[1].house = HouseRef::Scene("attic".into());
    let e = evaluate(
        &bad,
        &[0],
        |h: &HouseRef| scripted::Corridor::new(h),
        |_, _| scripted::Walker::new(3),
        &mut records,
        &|_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("episode scripted/1 (seed 0) failed"), "{e}");
    assert!(e.contains("attic"), "{e}");
    // The episode before it was kept.
    assert_eq!(read_records(&dir.path().join("b.jsonl")).unwrap().len(), 1);
}

/// The oracle's stop ends an episode where a target first shows within 1.5 m, so around
/// the oracle's own walk it succeeds every time in no more steps; it is starred, needs the
/// oracle's facts, and keeps them from an inner agent that is not starred.
#[test]
fn the_oracle_stop_succeeds_where_a_target_first_shows() {
    use ddn_policy::{Agent, OracleStop, Task};
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, stop: bool| {
        let mut records = RecordLog::open(&dir.path().join(name)).unwrap();
        evaluate(
            &f.lists.episodes,
            &[0],
            |h: &HouseRef| f.houses.simulator(h, sim_cfg(64)),
            |_, _| -> Box<dyn Agent<Error = PolicyError> + Send> {
                if stop {
                    Box::new(OracleStop::new(OracleAgent::new()))
                } else {
                    Box::new(OracleAgent::new())
                }
            },
            &mut records,
            &|_, _| {},
        )
        .unwrap()
    };
    let (plain, stopped) = (run("a.jsonl", false), run("b.jsonl", true));
    assert_eq!(plain.len(), stopped.len());
    for (a, b) in plain.iter().zip(&stopped) {
        assert!(Judge::DDN.score(b).navigation, "{}", b.episode_id);
        assert!(
            b.steps <= a.steps,
            "{}: {} > {}",
            b.episode_id,
            b.steps,
            a.steps
        );
    }
    // Around an agent that only turns, every Done is the oracle's, and every one succeeds.
    struct Spinner;
    impl Agent for Spinner {
        type Error = PolicyError;
        fn name(&self) -> &str {
            "spinner"
        }
        fn reset(&mut self, task: &Task<'_>) -> Result<(), PolicyError> {
            assert!(
                task.oracle.is_none(),
                "a plain agent got the oracle's facts"
            );
            Ok(())
        }
        fn act(
            &mut self,
            _: &ddn_sim_bridge::Observation,
        ) -> Result<ddn_sim_bridge::Action, PolicyError> {
            Ok(ddn_sim_bridge::Action::RotateRight)
        }
        fn select_box(
            &mut self,
            _: &ddn_sim_bridge::Observation,
            _: &ddn_sim_bridge::Frame,
        ) -> Result<Option<ddn_metrics::BBox>, PolicyError> {
            Ok(None)
        }
    }
    let mut records = RecordLog::open(&dir.path().join("c.jsonl")).unwrap();
    let spun = evaluate(
        &f.lists.episodes,
        &[0],
        |h: &HouseRef| f.houses.simulator(h, sim_cfg(64)),
        |_, _| OracleStop::new(Spinner),
        &mut records,
        &|_, _| {},
    )
    .unwrap();
    for r in &spun {
        assert!(
            !r.called_done || Judge::DDN.score(r).navigation,
            "{}",
            r.episode_id
        );
        assert!(r.called_done || r.steps == 100, "{}", r.episode_id);
    }
    let mut agent = OracleStop::new(RandomAgent::new(1));
    assert!(agent.privileged());
    assert_eq!(agent.name(), "random + oracle stop*");
    let e = agent
        .reset(&Task {
            demand: "I am thirsty.",
            oracle: None,
        })
        .unwrap_err();
    assert!(matches!(e, PolicyError::NoOracle(_)), "{e}");
}

/// The runner's shared types and the baselines can cross threads (checked when this
/// compiles).
#[test]
fn shared_types_are_send_and_sync() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<HouseSet>();
    send_sync::<EpisodeLists>();
    send_sync::<RandomAgent>();
    send_sync::<OracleAgent>();
    send_sync::<ddn_policy::FbeAgent>();
    send_sync::<ddn_policy::run::RunFolder>();
    send_sync::<RecordLog>();
    send_sync::<ddn_policy::trajectory::Trajectory>();
    send_sync::<PolicyError>();
}

/// Houses prepared on first use are the generated ones: the same episode lists from a lazy
/// set, which prepares only the houses the draws picked, and the same rollouts in them.
#[test]
fn lazy_houses_give_the_generated_lists_and_prepare_what_draws_touch() {
    let f = fixture();
    let same = HouseSet::lazy(f.lists.config.house_seeds(), &f.lists.config.generator);
    assert_eq!(
        make_episode_lists(&f.dataset, &f.lists.config, &same).unwrap(),
        f.lists
    );
    let mut cfg = f.lists.config.clone();
    cfg.per_setting = 1;
    cfg.houses_per_split = 200;
    let lazy = HouseSet::lazy(cfg.house_seeds(), &cfg.generator);
    assert_eq!((lazy.len(), lazy.prepared()), (400, 0));
    let lists = make_episode_lists(&f.dataset, &cfg, &lazy).unwrap();
    let touched = lazy.prepared();
    assert!(
        (1..=8).contains(&touched),
        "{touched} houses prepared for 4 episodes"
    );
    let used: std::collections::BTreeSet<_> = lists.episodes.iter().map(|e| &e.house).collect();
    let eager = HouseSet::generate(
        used.iter().filter_map(|h| match h {
            HouseRef::Seed(s) => Some(*s),
            _ => None,
        }),
        &cfg.generator,
    )
    .unwrap();
    for e in &lists.episodes {
        let mut sim_a = lazy.simulator(&e.house, sim_cfg(32)).unwrap();
        let mut sim_b = eager.simulator(&e.house, sim_cfg(32)).unwrap();
        let a = rollout(&mut sim_a, e, &mut RandomAgent::new(7), 0, false).unwrap();
        let b = rollout(&mut sim_b, e, &mut RandomAgent::new(7), 0, false).unwrap();
        assert_eq!(a.record, b.record, "{}", e.id);
        assert_eq!((a.actions, a.poses), (b.actions, b.poses), "{}", e.id);
    }
    assert_eq!(
        lazy.prepared(),
        touched,
        "rollouts in drawn houses prepare nothing new"
    );
}

/// A list that cannot be drawn says why, with the skip counts.
#[test]
fn an_undrawable_list_names_its_skips() {
    let f = fixture();
    let mut cfg = f.lists.config.clone();
    cfg.per_setting = 2;
    let e = make_episode_lists(&f.dataset, &cfg, &HouseSet::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("in 64 attempts") && e.contains("no house of the split is loaded"),
        "{e}"
    );
}

/// Labelled frames: deterministic, every heading and horizon drawn, labels that agree with
/// the pixels, nothing below the pixel floor.
#[test]
fn labelled_frames_are_seeded_and_consistent() {
    use ddn_policy::frames::{FrameConfig, sample_frames};
    let houses = HouseSet::generate(
        (0..4).map(|i| ddn_sim_bridge::HouseSplit::Val.seed(i)),
        &Default::default(),
    )
    .unwrap();
    let mut cfg = FrameConfig::new(ddn_sim_bridge::HouseSplit::Val);
    cfg.camera = CameraConfig::with_size(96, 96);
    cfg.houses = 4;
    cfg.min_pixels = 30;
    let a = sample_frames(&houses, &cfg, 40).unwrap();
    let b = sample_frames(&houses, &cfg, 40).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.len(), 40);
    let horizons: std::collections::BTreeSet<i8> = a.iter().map(|f| f.pose.horizon).collect();
    assert!(horizons.len() >= 3, "{horizons:?}");
    let mut labelled = 0;
    for f in &a {
        assert_eq!((f.image.width(), f.image.height()), (96, 96));
        for o in &f.objects {
            assert!(o.pixels >= 30);
            assert!(o.bbox.area() >= o.pixels as f32);
            assert!(o.bbox.x1 <= 96.0 && o.bbox.y1 <= 96.0);
            labelled += 1;
        }
    }
    assert!(labelled > 40, "only {labelled} objects in 40 frames");
    // The depth grid: 32 cells by default, left out of the written config there (older
    // identities match); another size for a front end of another input, pooled from the
    // same depth.
    use ddn_policy::frames::{DEPTH_GRID, depth_cells_for};
    assert_eq!(a[0].depth.side, DEPTH_GRID);
    assert!(!serde_json::to_string(&cfg).unwrap().contains("depth_cells"));
    assert_eq!(
        (
            depth_cells_for(16),
            depth_cells_for(20),
            depth_cells_for(24)
        ),
        (32, 40, 48)
    );
    let mut wide = cfg;
    wide.depth_cells = depth_cells_for(20);
    assert!(
        serde_json::to_string(&wide)
            .unwrap()
            .contains("\"depth_cells\":40")
    );
    let c = sample_frames(&houses, &wide, 2).unwrap();
    assert_eq!(c[0].depth.side, 40);
    assert_eq!(
        (c[0].image.clone(), c[0].pose),
        (a[0].image.clone(), a[0].pose)
    );
    let back: FrameConfig = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
    assert_eq!(back, cfg);
    // Another seed, other frames; no houses, an error naming the house.
    cfg.seed = 1;
    assert_ne!(sample_frames(&houses, &cfg, 40).unwrap(), a);
    let e = sample_frames(&HouseSet::default(), &cfg, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not among the 0 loaded houses"), "{e}");
}
