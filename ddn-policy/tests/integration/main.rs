//! Integration tests of ddn-policy: episode lists, rollouts, the evaluation runner.

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::sync::OnceLock;

use ddn_dataset::Dataset;
use ddn_metrics::{Judge, Setting, Summary};
use ddn_policy::eval::{
    EpisodeListConfig, EpisodeLists, HouseSet, evaluate, make_episode_lists, read_records,
};
use ddn_policy::{Agent, OracleAgent, RandomAgent, rollout};
use ddn_sim_bridge::{CameraConfig, EmbeddedSim, SimConfig};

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
    let mut sim = EmbeddedSim::new(SimConfig {
        render: false,
        ..SimConfig::default()
    })
    .unwrap();
    for e in &f.lists.episodes {
        let house = &f.houses.get(e.house_seed).unwrap().house;
        let r = rollout(&mut sim, house, e, &mut OracleAgent::new(), 0, false).unwrap();
        let s = Judge::DDN.score(&r.record);
        assert!(s.navigation && s.selection, "{}: {:?}", e.id, r.record);
        assert!((s.spl - 1.0).abs() < 1e-5, "{}: spl {}", e.id, s.spl);
        // Random: same seed, same episode, same bits.
        let a = rollout(&mut sim, house, e, &mut RandomAgent::new(7), 0, false).unwrap();
        let b = rollout(&mut sim, house, e, &mut RandomAgent::new(7), 0, false).unwrap();
        assert_eq!(a.record, b.record);
        assert_eq!(a.actions, b.actions);
    }
}

#[test]
fn evaluation_appends_resumes_and_survives_a_torn_line() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("records.jsonl");
    let make = |seed: u64, e: &ddn_sim_bridge::Episode| -> Box<dyn Agent + Send> {
        Box::new(RandomAgent::new(seed * 1_000 + e.id.len() as u64))
    };
    let cam = CameraConfig::with_size(64, 64);
    let all = evaluate(
        &f.lists.episodes,
        &f.houses,
        &[0, 1],
        make,
        cam,
        &log,
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(all.len(), 48);
    let text = std::fs::read_to_string(&log).unwrap();
    assert_eq!(text.lines().count(), 48);
    // A rerun finds everything done and adds nothing.
    let again = evaluate(
        &f.lists.episodes,
        &f.houses,
        &[0, 1],
        make,
        cam,
        &log,
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(again, all);
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 48);
    // Kill mid-write: drop the last 10 records and tear the next one.
    let lines: Vec<&str> = text.lines().collect();
    let mut torn = lines[..37].join("\n");
    torn.push('\n');
    torn.push_str(&lines[37][..lines[37].len() / 2]);
    std::fs::write(&log, torn).unwrap();
    assert_eq!(read_records(&log).unwrap().len(), 37);
    let resumed = evaluate(
        &f.lists.episodes,
        &f.houses,
        &[0, 1],
        make,
        cam,
        &log,
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(resumed, all, "a resumed run gives the same records");
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 48);
    // Asking for one seed returns that seed's records only, from the same log.
    let one = evaluate(
        &f.lists.episodes,
        &f.houses,
        &[1],
        make,
        cam,
        &log,
        &|_, _| {},
    )
    .unwrap();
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
