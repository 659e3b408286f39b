//! End-to-end tests of the `ddn` binary: exit codes, messages, files written.

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `ddn` binary, with its text cache in this test process's own folder (shared by its
/// tests, so each set of demands is encoded once per process, and nothing is left in the
/// user's cache).
fn ddn_command() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ddn"));
    c.env("DDN_CACHE_DIR", text_cache());
    c
}

fn text_cache() -> &'static Path {
    static CACHE: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    CACHE
        .get_or_init(|| {
            tempfile::Builder::new()
                .prefix("ddn-test-cache-")
                .tempdir()
                .unwrap()
        })
        .path()
}

fn ddn(args: &[&str]) -> Output {
    ddn_command().args(args).output().expect("run ddn")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn official_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/ddn-official-dataset");
    dir.join("instruction.json").is_file().then_some(dir)
}

#[test]
fn stats_on_the_bundled_dataset_with_plots() {
    let out = tempfile::tempdir().unwrap();
    let plots = out.path().join("plots");
    let json = out.path().join("stats.json");
    let o = ddn(&[
        "dataset",
        "stats",
        "--plots",
        plots.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(stdout.contains("dataset: bundled"), "{stdout}");
    assert!(
        stdout.contains("object types used:       109 of 109"),
        "{stdout}"
    );
    assert!(stdout.contains("no warnings"), "{stdout}");
    for f in [
        "types_per_instruction.png",
        "words_per_instruction.png",
        "instructions_per_type.png",
        "top_words.png",
    ] {
        let bytes = std::fs::read(plots.join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
        assert!(
            bytes.len() > 5_000,
            "{f} looks empty: {} bytes",
            bytes.len()
        );
    }
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    assert_eq!(stats["types_used"], 109);
}

#[test]
fn stats_on_the_official_dataset_reports_its_figures() {
    let Some(dir) = official_dir() else {
        eprintln!("skipped: no official dataset beside the repository");
        return;
    };
    let o = ddn(&["dataset", "stats", "--official", dir.to_str().unwrap()]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    for want in [
        "instructions:            2419",
        "pairs as listed:         5596",
        "object types used:       109 of 109",
        "seen               174",
        "unseen             300",
        "attribute-train   1692",
        "attribute-val      241",
        "attribute-test     485",
        "lists CounterTop twice",
        "has an empty LG list",
        "is in both the unseen and the attribute-train split",
    ] {
        assert!(stdout.contains(want), "missing {want:?} in:\n{stdout}");
    }
}

#[test]
fn export_then_validate_round_trips() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("export");
    let o = ddn(&["dataset", "export", "--out", dir.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    let o = ddn(&["dataset", "validate", "--official", dir.to_str().unwrap()]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(
        stdout.contains("valid (") && stdout.contains("no warnings"),
        "{stdout}"
    );
}

fn corrupt(dir: &Path, file: &str, from: &str, to: &str) {
    let p = dir.join(file);
    let t = std::fs::read_to_string(&p).unwrap();
    assert!(t.contains(from));
    std::fs::write(&p, t.replacen(from, to, 1)).unwrap();
}

#[test]
fn malformed_dataset_fails_with_location_and_exit_code_1() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("bad");
    assert!(
        ddn(&["dataset", "export", "--out", dir.to_str().unwrap()])
            .status
            .success()
    );
    corrupt(&dir, "instruction.json", "\"Sofa\"", "\"Sofaa\"");
    let o = ddn(&["dataset", "validate", "--official", dir.to_str().unwrap()]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.starts_with("error: cannot load the official dataset"),
        "{stderr}"
    );
    assert!(stderr.contains("caused by: "), "{stderr}");
    assert!(
        stderr.contains("instruction.json:") && stderr.contains("did you mean Sofa"),
        "{stderr}"
    );

    corrupt(&dir, "instruction.json", "\"Sofaa\"", "\"Sofa\"");
    corrupt(&dir, "answer_small.json", "\"", "");
    let o = ddn(&["dataset", "stats", "--official", dir.to_str().unwrap()]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("answer_small.json:2:"), "{stderr}");
}

#[test]
fn usage_errors_exit_with_2() {
    let o = ddn(&["dataset", "stats", "--no-such-flag"]);
    assert_eq!(o.status.code(), Some(2));
    let o = ddn(&["frobnicate"]);
    assert_eq!(o.status.code(), Some(2));
    let o = ddn(&["--help"]);
    assert_eq!(o.status.code(), Some(0));
    assert!(text(&o).0.contains("dataset"));
}

#[test]
fn sim_render_writes_frames_and_a_map() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("render");
    let o = ddn(&[
        "sim",
        "render",
        "--house",
        "12",
        "--size",
        "64",
        "--views",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    for f in [
        "view0_yaw0_rgb.png",
        "view0_yaw0_depth.png",
        "view0_yaw0_seg.png",
        "view1_yaw180_rgb.png",
        "topdown.png",
    ] {
        let bytes = std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}\n{stdout}"));
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
    }
}

#[test]
fn sim_errors_name_the_house() {
    let o = ddn(&["sim", "info", "--house", "no-such-house.json"]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(2), "a usage error: {stderr}");
    assert!(
        stderr.contains("neither a seed") && stderr.contains("no-such-house.json"),
        "{stderr}"
    );
    let empty = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/procthor-sample-houses/empty_house.json");
    if empty.is_file() {
        let o = ddn(&["sim", "info", "--house", empty.to_str().unwrap()]);
        let (_, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(1), "{stderr}");
        assert!(
            stderr.contains("empty_house.json") && stderr.contains("no rooms"),
            "{stderr}"
        );
    }
}

#[test]
fn eval_writes_the_table_and_resumes() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("run");
    let args = [
        "eval",
        "--agent",
        "random",
        "--seeds",
        "2",
        "--episodes",
        "3",
        "--houses",
        "6",
        "--size",
        "64",
        "--save-episodes",
        "1",
        "--out",
        dir.to_str().unwrap(),
    ];
    let o = ddn(&args);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(stdout.contains("| random |"), "{stdout}");
    for f in [
        "episodes.json",
        "records.jsonl",
        "results.md",
        "results.csv",
        "results.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let lines = std::fs::read_to_string(dir.join("records.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(lines, 2 * 4 * 3);
    let gifs = std::fs::read_dir(dir.join("episodes")).unwrap().count();
    assert_eq!(gifs, 8, "a GIF and a map for one episode of each setting");
    // A rerun resumes: nothing is added, the same table comes out.
    let o2 = ddn(&args);
    assert_eq!(o2.status.code(), Some(0));
    assert_eq!(
        std::fs::read_to_string(dir.join("records.jsonl"))
            .unwrap()
            .lines()
            .count(),
        lines
    );
    assert_eq!(text(&o2).0.lines().next(), stdout.lines().next());
    // Other settings for the same folder are refused, naming the field, not mixed in.
    let mut other = args.to_vec();
    other[6] = "4";
    let o3 = ddn(&other);
    assert_eq!(o3.status.code(), Some(1));
    let err = text(&o3).1;
    assert!(
        err.contains("episodes.per_setting = 3") && err.contains("episodes.per_setting = 4"),
        "{err}"
    );
    // Another agent, or another frame size, into a finished folder: refused too.
    for (k, v, field) in [(2, "oracle", "agent"), (10, "96", "camera.height")] {
        let mut other = args.to_vec();
        other[k] = v;
        let o = ddn(&other);
        let err = text(&o).1;
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(&format!("with {field} = ")), "{err}");
    }
    // Compared episode by episode: with itself, no difference; with the oracle* on the same
    // episodes, its successes; with other episode lists, refused.
    let compare = |a: &Path, b: &Path, extra: &[&str]| {
        let mut c = vec!["compare", a.to_str().unwrap(), b.to_str().unwrap()];
        c.extend_from_slice(extra);
        let o = ddn(&c);
        let (stdout, stderr) = text(&o);
        (o.status.code(), stdout, stderr)
    };
    let (code, stdout, stderr) = compare(&dir, &dir, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("| all settings | 24 |")
            && stdout.contains("| +0.00 (+0.00, +0.00) | 0 | 0 | 1.000 |"),
        "{stdout}"
    );
    let run_into = |agent: &str, episodes: &str, name: &str| {
        let d = out.path().join(name);
        let mut a = args.to_vec();
        a[2] = agent;
        a[6] = episodes;
        let d_s = d.to_str().unwrap().to_owned();
        let mut a: Vec<String> = a.iter().map(|s| (*s).to_owned()).collect();
        *a.last_mut().unwrap() = d_s;
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let o = ddn(&a);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
        d
    };
    let oracle = run_into("oracle", "3", "oracle");
    let json_path = out.path().join("compare.json");
    let (code, stdout, stderr) = compare(&dir, &oracle, &["--json", json_path.to_str().unwrap()]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("A = random") && stdout.contains("B = oracle"),
        "{stdout}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    let all = doc["rows"].as_array().unwrap().last().unwrap();
    assert!(all["setting"].is_null(), "{all}");
    assert_eq!(all["nsr"]["b"].as_f64(), Some(1.0), "{all}");
    assert!(all["nsr"]["p_value"].as_f64().unwrap() < 0.01, "{all}");
    let longer = run_into("random", "4", "longer");
    let (code, _, stderr) = compare(&dir, &longer, &[]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("is in one run and not in A"), "{stderr}");
    // Two pairs (here the same pair twice): the pooled table holds both pairs' episodes,
    // the table over pairs shows no spread; an odd number of folders is refused.
    let json2 = out.path().join("compare2.json");
    let (d, o) = (dir.to_str().unwrap(), oracle.to_str().unwrap());
    let (code, stdout, stderr) = compare(&dir, &oracle, &[d, o, "--json", json2.to_str().unwrap()]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("2 pairs of runs, 48 episodes paired")
            && stdout.contains("| all settings | 48 |"),
        "{stdout}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json2).unwrap()).unwrap();
    assert_eq!(doc["pairs"].as_array().unwrap().len(), 2, "{doc}");
    let spread = doc["spread"].as_array().unwrap().last().unwrap();
    assert_eq!(spread["nsr"]["sd"].as_f64(), Some(0.0), "{spread}");
    assert_eq!(spread["nsr"]["diffs"][0], all["nsr"]["diff"], "{spread}");
    let (code, _, stderr) = compare(&dir, &oracle, &[d]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("in pairs"), "{stderr}");

    // A record line appended twice (or two writers) is an error, never counted twice.
    let log = dir.join("records.jsonl");
    let t = std::fs::read_to_string(&log).unwrap();
    let first = t.lines().next().unwrap().to_owned();
    std::fs::write(&log, format!("{t}{first}\n")).unwrap();
    let o4 = ddn(&args);
    let err = text(&o4).1;
    assert_eq!(o4.status.code(), Some(1), "{err}");
    assert!(err.contains("a second record for episode"), "{err}");
}

/// Runs `ddn eval` twice at once into one folder: one is refused naming the holder, and
/// the other's records are exactly those of a run alone.
#[test]
fn two_evaluations_into_one_folder_one_is_refused() {
    let out = tempfile::tempdir().unwrap();
    let run = |dir: &Path| {
        ddn_command()
            .args([
                "eval",
                "--agent",
                "random",
                "--seeds",
                "2",
                "--episodes",
                "4",
                "--houses",
                "24",
                "--size",
                "48",
                "--out",
            ])
            .arg(dir)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let shared = out.path().join("shared");
    // A folder held by another process (this test, through the same advisory lock a ddn
    // process takes) is refused, naming the holder, and nothing is written. Two ddn
    // processes started together cannot test this: the first builds its houses before it
    // locks the folder and then evaluates random episodes in milliseconds, so on a loaded
    // machine it can finish before the second asks.
    let held =
        ddn_dataset::io::DirLock::acquire(&shared, "ddn eval --agent random (held by the test)")
            .unwrap();
    let refused = run(&shared).wait_with_output().unwrap();
    assert_eq!(refused.status.code(), Some(1), "{}", text(&refused).1);
    let err = text(&refused).1;
    assert!(
        err.contains("in use by another ddn process") && err.contains("held by the test"),
        "{err}"
    );
    assert!(!shared.join("records.jsonl").exists() && !shared.join("run.json").exists());
    drop(held);
    let a = run(&shared).wait_with_output().unwrap();
    assert!(a.status.success(), "{}", text(&a).1);
    // The ddn process wrote its own holder line: its pid and its command line.
    let line = std::fs::read_to_string(shared.join(ddn_dataset::io::LOCK_FILE)).unwrap();
    assert!(
        line.starts_with("pid ") && line.contains("ddn eval") && line.contains("since unix time"),
        "{line}"
    );
    let alone = out.path().join("alone");
    assert!(run(&alone).wait_with_output().unwrap().status.success());
    let sorted = |dir: &Path| {
        let mut v: Vec<String> = std::fs::read_to_string(dir.join("records.jsonl"))
            .unwrap()
            .lines()
            .map(str::to_owned)
            .collect();
        v.sort();
        v
    };
    assert_eq!(sorted(&shared).len(), 2 * 4 * 4);
    assert_eq!(sorted(&shared), sorted(&alone));
    assert_eq!(
        std::fs::read_to_string(shared.join("results.json")).unwrap(),
        std::fs::read_to_string(alone.join("results.json")).unwrap()
    );
}

/// Every numeric flag has a range, checked before any work: a usage error (exit 2) that
/// names the value and the range, and nothing written.
#[test]
fn out_of_range_flags_are_usage_errors_before_any_work() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("never");
    let d = dir.to_str().unwrap();
    for (args, needle) in [
        (
            vec!["eval", "--agent", "random", "--episodes", "0", "--out", d],
            "1..=20000",
        ),
        (
            vec!["train", "perception", "--input", "150", "--out", d],
            "not a multiple of 16 in 16..=1024",
        ),
        (
            vec![
                "eval",
                "--agent",
                "random",
                "--episodes",
                "100000000",
                "--out",
                d,
            ],
            "1..=20000",
        ),
        (
            vec!["eval", "--agent", "random", "--houses", "0", "--out", d],
            "1..=5000",
        ),
        (
            vec![
                "eval",
                "--agent",
                "random",
                "--houses",
                "100000000",
                "--out",
                d,
            ],
            "1..=5000",
        ),
        (
            vec![
                "eval",
                "--agent",
                "random",
                "--seeds",
                "18446744073709551615",
                "--out",
                d,
            ],
            "1..=100",
        ),
        (
            vec![
                "eval",
                "--agent",
                "random",
                "--seeds",
                "100000000",
                "--out",
                d,
            ],
            "1..=100",
        ),
        (
            vec!["eval", "--agent", "random", "--size", "0", "--out", d],
            "16..=1024",
        ),
        (
            vec![
                "collect",
                "--split",
                "train",
                "--episodes",
                "100000000",
                "--out",
                d,
            ],
            "1..=200000",
        ),
        (
            vec!["train", "attribute", "--steps", "0", "--out", d],
            "1..=1000000",
        ),
        (
            vec!["train", "attribute", "--batch", "0", "--out", d],
            "2..=4096",
        ),
        (
            vec!["train", "attribute", "--lr", "nan", "--out", d],
            "(0, 1]",
        ),
        (
            vec!["sim", "render", "--house", "abc", "--out", d],
            "neither a seed",
        ),
        (
            vec![
                "sim", "render", "--house", "3", "--pose", "1,2,3", "--out", d,
            ],
            "four numbers",
        ),
        (
            vec!["sim", "render", "--house", "3", "--views", "7", "--out", d],
            "1, 2, 3, 4, 6, 12",
        ),
        (vec!["sim", "stats", "--houses", "0"], "1..=100000"),
    ] {
        let o = ddn(&args);
        let err = text(&o).1;
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!dir.exists(), "{args:?} wrote {}", dir.display());
    }
}

#[test]
fn export_refuses_to_overwrite_a_dataset_without_force() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("export");
    let d = dir.to_str().unwrap();
    assert!(ddn(&["dataset", "export", "--out", d]).status.success());
    corrupt(&dir, "instruction.json", "\"Sofa\"", "\"Sofa\"  ");
    let before = std::fs::read_to_string(dir.join("instruction.json")).unwrap();
    let o = ddn(&["dataset", "export", "--out", d]);
    let err = text(&o).1;
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--force") && err.contains("instruction.json") && err.contains("LGO_all.json"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("instruction.json")).unwrap(),
        before
    );
    assert!(
        ddn(&["dataset", "export", "--out", d, "--force"])
            .status
            .success()
    );
    assert_ne!(
        std::fs::read_to_string(dir.join("instruction.json")).unwrap(),
        before
    );
}

#[test]
fn a_huge_value_in_an_error_is_cut() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("bad");
    assert!(
        ddn(&["dataset", "export", "--out", dir.to_str().unwrap()])
            .status
            .success()
    );
    let huge = "x".repeat(1_000_000);
    corrupt(&dir, "instruction.json", "\"Sofa\"", &format!("\"{huge}\""));
    let o = ddn(&["dataset", "validate", "--official", dir.to_str().unwrap()]);
    let err = text(&o).1;
    assert_eq!(o.status.code(), Some(1));
    assert!(err.len() < 5_000, "{} bytes of error", err.len());
    assert!(err.contains("characters left out"), "{err}");
}

#[test]
fn collect_writes_expert_trajectories() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("traj");
    let o = ddn(&[
        "collect",
        "--split",
        "val",
        "--episodes",
        "6",
        "--houses",
        "4",
        "--size",
        "64",
        "--frames",
        "--out",
        dir.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(stdout.contains("6 val trajectories"), "{stdout}");
    let t = std::fs::read_to_string(dir.join("trajectories.jsonl")).unwrap();
    assert_eq!(t.lines().count(), 6);
    let first: serde_json::Value = serde_json::from_str(t.lines().next().unwrap()).unwrap();
    assert_eq!(first["actions"].as_array().unwrap().last().unwrap(), "Done");
    assert!(dir.join("frames").read_dir().unwrap().count() == 6);
    // Wide instructions: seen and attribute-train, never an unseen or attribute-val one.
    let wide = out.path().join("wide");
    let collect = |split: &str, instructions: &str, dir: &Path| {
        ddn(&[
            "collect",
            "--split",
            split,
            "--episodes",
            "40",
            "--houses",
            "8",
            "--size",
            "64",
            "--instructions",
            instructions,
            "--out",
            dir.to_str().unwrap(),
        ])
    };
    let o = collect("train", "wide", &wide);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    let d = ddn_dataset::bundled().unwrap();
    let splits = d.splits();
    let count = |ss: &[ddn_dataset::Split]| -> std::collections::HashSet<String> {
        ss.iter()
            .flat_map(|&s| splits.get(s))
            .map(|&i| d.demand(i).text.clone())
            .collect()
    };
    use ddn_dataset::Split::*;
    let (allowed, excluded) = (
        count(&[Seen, AttributeTrain]),
        count(&[Unseen, AttributeVal]),
    );
    let wide_n = allowed.iter().filter(|t| !excluded.contains(*t)).count();
    assert!(
        stderr.contains(&format!("wide instructions: {wide_n} of the ")),
        "{stderr}"
    );
    let drawn: Vec<String> = std::fs::read_to_string(wide.join("trajectories.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["demand"].as_str().unwrap().to_owned()
        })
        .collect();
    assert_eq!(drawn.len(), 40);
    assert!(
        drawn
            .iter()
            .all(|t| allowed.contains(t) && !excluded.contains(t))
    );
    let seen_only = count(&[Seen]);
    assert!(
        drawn.iter().any(|t| !seen_only.contains(t)),
        "some drawn beyond the seen split: {drawn:?}"
    );
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(wide.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["instructions"], "wide", "{run}");
    assert!(
        std::fs::read_to_string(dir.join("run.json"))
            .unwrap()
            .find("instructions")
            .is_none(),
        "a seen collection keeps its identity"
    );
    // Training on the held-out instructions is refused; validation trajectories may use them.
    let o = collect("train", "held-out", &out.path().join("held"));
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("train on seen or wide"), "{stderr}");
    let o = collect("val", "held-out", &out.path().join("held"));
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
}

fn model_dir() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("models/all-MiniLM-L6-v2")
        .to_string_lossy()
        .into_owned()
}

/// One short attribute run (2 steps, the default text encoder), trained once per test
/// process and read by every test that needs an attribute module but does not test it:
/// most of such a run is encoding the dataset's texts and scoring the space, the same work
/// every time.
fn shared_attribute() -> &'static Path {
    static RUN: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let tmp = tempfile::Builder::new()
            .prefix("ddn-shared-attribute-")
            .tempdir()
            .unwrap();
        let m = model_dir();
        let out = tmp.path().join("attribute");
        let o = ddn(&[
            "train",
            "attribute",
            "--steps",
            "2",
            "--model",
            &m,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o).1);
        tmp
    })
    .path()
}

#[test]
fn train_attribute_pauses_resumes_evaluates_and_draws() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    let cache = tmp.path().join("emb.safetensors");
    let cache_s = cache.to_str().unwrap();
    let model = model_dir();
    let base = [
        "train",
        "attribute",
        "--out",
        run_s,
        "--model",
        &model,
        "--cache",
        cache_s,
        "--steps",
        "4",
    ];
    let mut paused = base.to_vec();
    paused.extend(["--stop-at", "2"]);
    let o = ddn(&paused);
    let (_, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("paused at step 2 of 4"), "{err}");
    assert!(run.join("checkpoint.safetensors").is_file() && cache.is_file());
    assert!(!run.join("eval.md").exists());
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    assert_eq!(
        log.lines().count(),
        2,
        "the log of a paused run stops at its checkpoint"
    );

    let o = ddn(&base);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("at step 2"), "{err}");
    for row in [
        "chance",
        "raw text embeddings",
        "untrained module",
        "trained module",
    ] {
        assert!(out.contains(&format!("| {row} |")), "{out}");
    }
    for f in [
        "config.json",
        "best.safetensors",
        "log.jsonl",
        "eval.json",
        "eval.md",
        "loss.png",
        "attributes.png",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 4);
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    assert_eq!(eval.as_array().unwrap().len(), 4);
    assert!(eval[3]["attribute_test"]["map"].as_f64().unwrap() > 0.0);

    // Other settings in the same folder are refused, naming what differs, and the folder's
    // config.json still describes the run it holds.
    let config = std::fs::read_to_string(run.join("config.json")).unwrap();
    let mut other = base.to_vec();
    let last = other.len() - 1;
    other[last] = "5";
    let o = ddn(&other);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        err.contains("train_config") && err.contains("--out"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(run.join("config.json")).unwrap(),
        config
    );
}

#[test]
fn train_attribute_errors_name_the_fix() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let missing = tmp.path().join("no-model");
    let out = out.to_str().unwrap();
    // `ddn train attribute --out OUT ARGS…` fails with `code`; its stderr.
    let fails = |args: &[&str], code: i32| -> String {
        let mut all = vec!["train", "attribute", "--out", out];
        all.extend_from_slice(args);
        let o = ddn(&all);
        assert_eq!(o.status.code(), Some(code), "{args:?}");
        text(&o).1
    };
    let err = fails(&["--model", missing.to_str().unwrap()], 1);
    assert!(err.contains("ddn models fetch"), "{err}");
    let err = fails(&["--official", missing.to_str().unwrap()], 1);
    assert!(
        err.contains("cannot load the official dataset") && err.contains("no-model"),
        "{err}"
    );
    let err = fails(&["--dataset", "official"], 2);
    assert!(err.contains("--dataset"), "{err}");
    let err = fails(&["--model", &model_dir(), "--preset", "big"], 2);
    assert!(err.contains("paper") && err.contains("mlp"), "{err}");
}

/// House warnings are printed once, as plain text (no colour codes when stderr is a pipe).
#[test]
fn house_warnings_print_once_and_plain() {
    let house = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/procthor-sample-houses/train_4.json");
    let Ok(json) = std::fs::read_to_string(&house) else {
        eprintln!("skipped: no sample houses beside the repository");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let odd = tmp.path().join("odd_schema.json");
    assert!(json.contains("\"schema\": \"1.0.0\""));
    std::fs::write(
        &odd,
        json.replacen("\"schema\": \"1.0.0\"", "\"schema\": \"9.9.9\"", 1),
    )
    .unwrap();
    let o = ddn(&["sim", "info", "--house", odd.to_str().unwrap()]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert_eq!(stderr.matches("is neither of").count(), 1, "{stderr}");
    assert!(!stderr.contains('\u{1b}'), "colour codes in {stderr:?}");
}

/// `ddn train perception` on a few frames: pause and resume give the log of a straight run,
/// the folder holds every file, and other settings are refused naming the field.
#[test]
fn train_perception_pauses_resumes_and_scores() {
    let tmp = tempfile::tempdir().unwrap();
    // One short attribute run serves every perception run's transfer measurement.
    let attribute = shared_attribute().join("attribute");
    let m = model_dir();
    let attribute_s = attribute.to_str().unwrap().to_owned();
    let run = |dir: &Path, extra: &[&str]| {
        let mut args = vec![
            "train",
            "perception",
            "--frames",
            "24",
            "--steps",
            "6",
            "--batch",
            "4",
            "--houses",
            "4",
            "--eval-frames",
            "8",
            "--size",
            "64",
            "--refine-steps",
            "4",
            "--model",
        ];
        args.push(&m);
        args.extend(["--out", dir.to_str().unwrap()]);
        if !extra.contains(&"--attribute") {
            args.extend(["--attribute", &attribute_s]);
        }
        args.extend_from_slice(extra);
        let o = ddn(&args);
        let (stdout, stderr) = text(&o);
        (o.status.code(), stdout, stderr)
    };
    let straight = tmp.path().join("straight");
    let (code, stdout, stderr) = run(&straight, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.starts_with("test houses, 8 frames"), "{stdout}");
    assert!(stdout.contains("box recall@16"), "{stdout}");
    for f in [
        "run.json",
        "checkpoint.safetensors",
        "refiner.safetensors",
        "log.jsonl",
        "loss.png",
        "refiner.png",
        "eval.json",
    ] {
        assert!(straight.join(f).is_file(), "{f} missing");
    }
    // The box refiner's scores beside those without it.
    assert!(
        stdout.contains("box refiner: box recall@16 before -> after"),
        "{stdout}"
    );
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("eval.json")).unwrap())
            .unwrap();
    assert_eq!(eval["k"], 16);
    assert_eq!(eval["bins"][0]["bin"], "all");
    assert_eq!(eval["without_refiner"]["bins"][0]["bin"], "all");
    assert_eq!(eval["split"], "test");
    // The upper bound embeds every true box: recall 1 by construction.
    assert_eq!(
        eval["segmentation_upper_bound*"]["bins"][0]["box_recall_at_k"],
        1.0
    );
    // Every large object the top 16 miss has one reason, and they are the bin's misses.
    let m = &eval["large_misses"];
    let n = |k: &str| {
        m[k].as_u64()
            .unwrap_or_else(|| panic!("large_misses.{k}: {eval}"))
    };
    let large = &eval["bins"][1];
    assert_eq!(n("objects"), large["objects"].as_u64().unwrap());
    let found = large["box_recall_at_k"]
        .as_f64()
        .map_or(0, |r| (r * n("objects") as f64).round() as u64);
    assert_eq!(n("missed"), n("objects") - found, "{m}");
    assert_eq!(
        n("missed"),
        [
            "no_peak",
            "loose_box",
            "below_min_score",
            "suppressed",
            "beyond_k"
        ]
        .iter()
        .map(|k| n(k))
        .sum::<u64>(),
        "{m}"
    );
    for key in [
        "attribute_top1",
        "raw_top1",
        "chance_top1",
        "attribute_map",
        "raw_map",
        "frames",
    ] {
        // A number, or null when no frame had anything to rank (6 steps find no boxes).
        let v = &eval["transfer"][key];
        assert!(v.is_number() || v.is_null(), "transfer.{key}: {eval}");
        assert!(
            eval["transfer"].get(key).is_some(),
            "transfer.{key}: {eval}"
        );
    }
    assert!(eval["transfer"]["frames"].is_number());
    assert!(eval["transfer"]["unseen_instructions"]["queries"].is_number());
    assert!(stdout.contains("| unseen_instructions |"), "{stdout}");
    assert!(straight.join("examples").read_dir().unwrap().count() == 8);
    let paused = tmp.path().join("paused");
    let (code, _, stderr) = run(&paused, &["--stop-at", "2"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("paused at step 2 of 6"), "{stderr}");
    // Paused again two steps into the box refiner (its steps count after the front end's).
    let (code, _, stderr) = run(&paused, &["--stop-at", "8"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("resuming"), "{stderr}");
    assert!(
        stderr.contains("paused the box refiner at step 2 of 4"),
        "{stderr}"
    );
    assert!(!paused.join("eval.json").exists());
    let (code, _, stderr) = run(&paused, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains("resuming the box refiner at step 2"),
        "{stderr}"
    );
    let log = |d: &Path| std::fs::read_to_string(d.join("log.jsonl")).unwrap();
    // The same weights, moments and log: the checksum over them (the files' bytes differ
    // in the order of their metadata).
    let checksum = |d: &Path| -> serde_json::Value {
        let bytes = std::fs::read(d.join("refiner.safetensors")).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        header["__metadata__"]["checksum"].clone()
    };
    assert!(checksum(&paused).is_string());
    assert_eq!(checksum(&paused), checksum(&straight));
    assert_eq!(log(&paused), log(&straight));
    assert_eq!(
        std::fs::read_to_string(paused.join("eval.json")).unwrap(),
        std::fs::read_to_string(straight.join("eval.json")).unwrap()
    );
    // A rerun of the finished folder reads the trained refiner without rebuilding its
    // examples, and scores the same.
    let (code, _, stderr) = run(&paused, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains("the box refiner is trained (4 steps"),
        "{stderr}"
    );
    assert!(!stderr.contains("box-refiner examples ready"), "{stderr}");
    assert_eq!(checksum(&paused), checksum(&straight));
    assert_eq!(
        std::fs::read_to_string(paused.join("eval.json")).unwrap(),
        std::fs::read_to_string(straight.join("eval.json")).unwrap()
    );
    let (code, _, stderr) = run(&paused, &["--seed", "7"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("frame_config.seed = 2023"), "{stderr}");
    // Validation houses for choices: another folder, other frames, labelled as such.
    let val = tmp.path().join("val");
    let (code, stdout, stderr) = run(&val, &["--eval-split", "val"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.starts_with("validation houses, 8 frames"),
        "{stdout}"
    );
    assert!(stdout.contains("box recall@16"));
    // An attribute folder that is not one: refused after training, naming the file.
    let bad = tmp.path().join("no-attribute");
    let (code, _, stderr) = run(
        &tmp.path().join("bad"),
        &["--attribute", bad.to_str().unwrap()],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("config.json") && stderr.contains("ddn train attribute"),
        "{stderr}"
    );
}

/// `ddn train policy` on a handful of trajectories (behaviour cloning and one DAgger
/// round): pause and resume give the log of a straight run; `ddn eval --agent ddn` runs
/// the result; a mismatched or missing input is an error that names it.
/// A perception run at tiny sizes (8 frames of 64 px, `steps` detector and refiner steps)
/// into `out`, on the attribute run `attribute` and the text encoder `model`.
fn tiny_perception(out: &Path, attribute: &Path, steps: &str, model: &str) {
    ddn_into(
        &[
            "train",
            "perception",
            "--frames",
            "8",
            "--steps",
            steps,
            "--batch",
            "4",
            "--houses",
            "2",
            "--eval-frames",
            "2",
            "--size",
            "64",
            "--refine-steps",
            steps,
            "--model",
            model,
            "--attribute",
            attribute.to_str().unwrap(),
        ],
        out,
        None,
    );
}

#[test]
fn train_policy_resumes_and_its_agent_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let m = model_dir();
    let attribute = shared_attribute().join("attribute");
    let perception = tmp.path().join("perception");
    tiny_perception(&perception, &attribute, "2", &m);
    let trajectories = tmp.path().join("trajectories");
    let features = tmp.path().join("features");
    // Behaviour cloning and, with `dagger`, one DAgger round.
    let train = |dir: &Path, dagger: bool, extra: &[&str]| {
        let mut args = vec![
            "train",
            "policy",
            "--episodes",
            "6",
            "--houses",
            "4",
            "--val-trajectories",
            "3",
            "--val-episodes",
            "2",
            "--epochs",
            "2",
            "--eval-every",
            "1",
            "--batch",
            "4",
            "--size",
            "64",
            "--model",
        ];
        args.push(&m);
        if dagger {
            args.extend([
                "--dagger",
                "1",
                "--dagger-episodes",
                "2",
                "--dagger-epochs",
                "1",
            ]);
        }
        let (a, p, t, f) = (
            attribute.to_str().unwrap(),
            perception.to_str().unwrap(),
            trajectories.to_str().unwrap(),
            features.to_str().unwrap(),
        );
        args.extend([
            "--attribute",
            a,
            "--perception",
            p,
            "--trajectories",
            t,
            "--features",
            f,
        ]);
        args.extend(["--out", dir.to_str().unwrap()]);
        args.extend_from_slice(extra);
        let o = ddn(&args);
        let (stdout, stderr) = text(&o);
        (o.status.code(), stdout, stderr)
    };
    let run = |dir: &Path, extra: &[&str]| train(dir, true, extra);
    let straight = tmp.path().join("straight");
    let (code, stdout, stderr) = run(&straight, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("best closed-loop validation NSR"),
        "{stdout}"
    );
    for f in [
        "run.json",
        "agent.json",
        "bc-checkpoint.safetensors",
        "bc-best.safetensors",
        "bc-log.jsonl",
        "bc-validation.jsonl",
        "bc-curves.png",
        "dagger-1-best.safetensors",
        "best.safetensors",
        "eval.json",
    ] {
        assert!(straight.join(f).is_file(), "{f} missing");
    }
    assert!(trajectories.join("trajectories.jsonl").is_file());
    let stores: Vec<String> = std::fs::read_dir(&features)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(stores.iter().any(|n| n.starts_with("train-")), "{stores:?}");

    let paused = tmp.path().join("paused");
    let (code, _, stderr) = run(&paused, &["--stop-at", "1"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("paused at bc step 1 of 4"), "{stderr}");
    let (code, _, stderr) = run(&paused, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("resuming at step 1"), "{stderr}");
    let log = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(log(&paused, "bc-log.jsonl"), log(&straight, "bc-log.jsonl"));
    assert_eq!(
        log(&paused, "dagger-1-log.jsonl"),
        log(&straight, "dagger-1-log.jsonl")
    );
    let (code, _, stderr) = run(&paused, &["--lr", "0.5"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("training.lr"), "{stderr}");

    // The agent on the fixed lists, twice the same.
    let eval_agent = |agent: &str, out: &Path, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--agent",
            agent,
            "--episodes",
            "2",
            "--seeds",
            "1",
            "--houses",
            "4",
            "--size",
            "64",
            "--model",
        ];
        args.push(&m);
        args.extend(["--out", out.to_str().unwrap()]);
        args.extend_from_slice(extra);
        let o = ddn(&args);
        let (stdout, stderr) = text(&o);
        (o.status.code(), stdout, stderr)
    };
    let eval = |out: &Path, extra: &[&str]| eval_agent("ddn", out, extra);
    let c = straight.to_str().unwrap();
    let e1 = tmp.path().join("eval1");
    let (code, stdout, stderr) = eval(&e1, &["--checkpoint", c, "--weights", "bc-best"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| ddn |"), "{stdout}");
    let e2 = tmp.path().join("eval2");
    let (code, _, stderr) = eval(&e2, &["--checkpoint", c, "--weights", "bc-best"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(log(&e1, "records.jsonl"), log(&e2, "records.jsonl"));
    // The demand sets were kept in this process's text cache for the commands after them.
    let kept = std::fs::read_dir(text_cache())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with("texts-")
        })
        .count();
    assert!(kept >= 1, "no set of texts in {}", text_cache().display());
    let (code, stdout, stderr) = eval(
        &tmp.path().join("e3"),
        &["--checkpoint", c, "--weights", "dagger-1-best"],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| ddn + DAgger (1 round) |"), "{stdout}");
    // The ways of acting, compared on validation houses.
    let validate = |extra: &[&str]| {
        let mut args = vec![
            "validate",
            "--checkpoint",
            c,
            "--weights",
            "bc-best",
            "--episodes",
            "2",
            "--size",
            "64",
            "--model",
            &m,
        ];
        args.extend_from_slice(extra);
        ddn(&args)
    };
    let o = validate(&[]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    for mode in ["| Greedy |", "| Sample |", "| SampleMoves |"] {
        assert!(stdout.contains(mode), "{stdout}");
    }
    // One way of acting when named, with the same figures.
    let o = validate(&["--acting", "greedy"]);
    let (only, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    let greedy_row = |s: &str| {
        s.lines()
            .find(|l| l.starts_with("| Greedy |"))
            .map(str::to_owned)
    };
    assert_eq!(greedy_row(&only), greedy_row(&stdout));
    assert!(!only.contains("| Sample |") && !only.contains("| SampleMoves |"));
    // Done gates, compared beside no gate: one row each, the ungated one first and equal
    // to the row above. With `--out` the table and the best row are written too.
    let chosen = tmp.path().join("gate");
    let o = validate(&[
        "--acting",
        "greedy",
        "--done-gate",
        "none",
        "--done-gate",
        "score=0.5,depth=1.5",
        "--out",
        chosen.to_str().unwrap(),
    ]);
    let (gated, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(
        gated.contains("| Greedy | score=0.5,depth=1.5 |"),
        "{gated}"
    );
    assert_eq!(greedy_row(&gated), greedy_row(&only));
    // A gated evaluation names its gate in the table and in its identity; a bad gate is
    // refused with what a gate is.
    let eg = tmp.path().join("eval-gated");
    let (code, stdout, stderr) = eval(
        &eg,
        &[
            "--checkpoint",
            c,
            "--weights",
            "bc-best",
            "--done-gate",
            "score=0.5,depth=1.5",
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("| ddn + Done gate (score=0.5,depth=1.5) |"),
        "{stdout}"
    );
    assert!(log(&eg, "run.json").contains("\"done_gate\""));
    let (code, _, stderr) = eval(
        &tmp.path().join("eval-bad-gate"),
        &["--checkpoint", c, "--done-gate", "score=0.5,size=2"],
    );
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains("the keys are score, depth and p"),
        "{stderr}"
    );
    // `validate --out` (above) wrote every row and the best one; `eval --choice` acts by
    // it, for the weights it was made for only.
    let choice: serde_json::Value = serde_json::from_str(&log(&chosen, "choice.json")).unwrap();
    let table: serde_json::Value = serde_json::from_str(&log(&chosen, "validation.json")).unwrap();
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{table}");
    let best = rows
        .iter()
        .map(|r| r["validation_nsr"].as_f64().unwrap())
        .fold(f64::MIN, f64::max);
    assert_eq!(choice["validation_nsr"].as_f64(), Some(best), "{choice}");
    let first_best = rows
        .iter()
        .find(|r| r["validation_nsr"].as_f64() == Some(best))
        .unwrap();
    assert_eq!(
        choice["done_gate"].as_str().unwrap_or("none"),
        first_best["done_gate"].as_str().unwrap(),
        "a tie goes to the row listed first: {choice}"
    );
    assert_eq!(choice["weights"], "bc-best");
    let file = chosen.join("choice.json");
    let file = file.to_str().unwrap();
    let ec = tmp.path().join("eval-chosen");
    let (code, stdout, stderr) = eval(
        &ec,
        &["--checkpoint", c, "--weights", "bc-best", "--choice", file],
    );
    assert_eq!(code, Some(0), "{stderr}");
    match choice["done_gate"].as_str() {
        Some(g) => assert!(
            stdout.contains(&format!("| ddn + Done gate ({g}) |")),
            "{stdout}"
        ),
        None => assert!(!log(&ec, "run.json").contains("done_gate"), "{stdout}"),
    }
    // Other weights, or a gate beside the choice, are refused.
    let (code, _, stderr) = eval(
        &tmp.path().join("eval-chosen-other"),
        &["--checkpoint", c, "--weights", "best", "--choice", file],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("choice.json") && stderr.contains("chosen for the bc-best weights"),
        "{stderr}"
    );
    let (code, _, stderr) = eval(
        &tmp.path().join("eval-chosen-gated"),
        &[
            "--checkpoint",
            c,
            "--choice",
            file,
            "--done-gate",
            "score=0.5",
        ],
    );
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("--done-gate"), "{stderr}");
    // The modular explorer on the run's stages: twice the same records, its thresholds in
    // the table and the identity; compared on validation houses; misuse refused.
    let explore = "score=0.5,depth=1.5,approach=0.4";
    let explore_eval = |out: &Path, extra: &[&str]| {
        let mut args = vec!["--checkpoint", c];
        args.extend_from_slice(extra);
        eval_agent("explore", out, &args)
    };
    let x1 = tmp.path().join("explore1");
    let (code, stdout, stderr) = explore_eval(&x1, &["--explore", explore]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains(&format!("| ddn-explore ({explore}) |")),
        "{stdout}"
    );
    assert!(log(&x1, "run.json").contains("\"explore\""));
    let x2 = tmp.path().join("explore2");
    let (code, _, stderr) = explore_eval(&x2, &["--explore", explore]);
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(log(&x1, "records.jsonl"), log(&x2, "records.jsonl"));
    let (code, _, stderr) = explore_eval(&tmp.path().join("explore-none"), &[]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("--explore CONFIG"), "{stderr}");
    // With p= the run's policy runs beside the walk and its Done probability joins the test.
    // Its episode pictures carry its proposals, as the policy's do.
    let xp = tmp.path().join("explore-p");
    let (code, stdout, stderr) = explore_eval(
        &xp,
        &[
            "--explore",
            "score=0.5,p=0.1,approach=0.4",
            "--save-episodes",
            "1",
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        xp.join("episodes/seen-house-seen-instruction_0000.gif")
            .is_file(),
        "{stdout}"
    );
    assert!(
        stdout.contains("| ddn-explore (score=0.5,p=0.1,approach=0.4) |"),
        "{stdout}"
    );
    let (code, _, stderr) = explore_eval(
        &tmp.path().join("explore-bad"),
        &["--explore", "approach=0.4"],
    );
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains("says nothing of when to call Done"),
        "{stderr}"
    );
    let (code, _, stderr) = eval(
        &tmp.path().join("explore-ddn"),
        &["--checkpoint", c, "--explore", explore],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("for --agent explore only"), "{stderr}");
    // The oracle's stop around the learned agent: a starred row that says so.
    let os = tmp.path().join("oracle-stop");
    let (code, stdout, stderr) = eval(
        &os,
        &["--checkpoint", c, "--weights", "bc-best", "--oracle-stop"],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| ddn + oracle stop* |"), "{stdout}");
    assert!(log(&os, "run.json").contains("\"oracle_stop\": true"));
    let xv = tmp.path().join("explore-validation");
    let o = validate(&[
        "--agent",
        "explore",
        "--explore",
        explore,
        "--explore",
        "score=0.9,depth=1",
        "--out",
        xv.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stdout.contains(&format!("| {explore} |")) && stdout.contains("| score=0.9,depth=1 |"),
        "{stdout}"
    );
    let table: serde_json::Value = serde_json::from_str(&log(&xv, "validation.json")).unwrap();
    assert_eq!(table["rows"].as_array().unwrap().len(), 2, "{table}");
    assert_eq!(table["agent"], "explore");
    let o = validate(&[
        "--agent",
        "explore",
        "--explore",
        explore,
        "--acting",
        "greedy",
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o)
            .1
            .contains("--acting and --done-gate are the policy's")
    );
    // A learning-curve point: the first 3 of the 6 trajectories, from the same feature
    // store; more than the set holds is refused by name.
    let half = tmp.path().join("first-3");
    let (code, _, stderr) = run(&half, &["--first", "3"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains("training on the first 3 trajectories"),
        "{stderr}"
    );
    assert!(log(&half, "run.json").contains("\"first\": 3"));
    let (code, _, stderr) = run(&tmp.path().join("first-7"), &["--first", "7"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("--first 7") && stderr.contains("holds 6 training trajectories"),
        "{stderr}"
    );
    let e_half = tmp.path().join("eval-first-3");
    let (code, _, stderr) = eval(&e_half, &["--checkpoint", half.to_str().unwrap()]);
    assert_eq!(code, Some(0), "{stderr}");
    let lc = tmp.path().join("curve");
    let curve = |extra: &[&str]| {
        let mut args = vec!["learning-curve", "--out", lc.to_str().unwrap(), "--point"];
        let (p3, p6) = (
            format!("3={}", e_half.display()),
            format!("6={}", e1.display()),
        );
        args.extend([p3.as_str(), "--point", p6.as_str()]);
        args.extend_from_slice(extra);
        let o = ddn(&args);
        let (stdout, stderr) = text(&o);
        (o.status.code(), stdout, stderr)
    };
    let (code, stdout, stderr) = curve(&[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("| 3 |") && stdout.contains("| 6 |"),
        "{stdout}"
    );
    for f in [
        "learning_curve.png",
        "learning_curve.md",
        "learning_curve.json",
    ] {
        assert!(lc.join(f).is_file(), "{f} missing");
    }
    // The in-view head: its targets come from the instance ids at the stored poses and at
    // the poses the DAgger round visits, the stores are the method's own, the validation
    // reports the head, and its agent evaluates (acting never reads the head). Not at
    // weight 0.
    let aux = tmp.path().join("aux-in-view");
    let (code, _, stderr) = train(&aux, false, &["--aux-in-view", "0"]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("not a loss weight in (0, 100]"), "{stderr}");
    let (code, stdout, stderr) = run(&aux, &["--aux-in-view", "0.5"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("best closed-loop validation NSR"),
        "{stdout}"
    );
    assert!(
        stderr.contains("in-view targets: a satisfying object shows 50+ pixels in")
            && stderr.contains("in view: accuracy"),
        "{stderr}"
    );
    let identity = log(&aux, "run.json");
    assert!(
        identity.contains("\"aux_in_view\": true") && identity.contains("\"aux_weight\": 0.5"),
        "{identity}"
    );
    assert!(log(&aux, "bc-validation.jsonl").contains("\"in_view\":{"));
    assert!(log(&aux, "dagger-1-validation.jsonl").contains("\"in_view\":{"));
    let (code, stdout, stderr) = eval(
        &tmp.path().join("eval-aux"),
        &[
            "--checkpoint",
            aux.to_str().unwrap(),
            "--weights",
            "dagger-1-best",
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("| ddn + in-view head + DAgger (1 round) |"),
        "{stdout}"
    );

    // Without the text encoder: the policy reads bags of the seen instructions' words from
    // the method's own feature store (no new store), through BC and a DAgger round, and its
    // agent evaluates under its row name.
    let words = tmp.path().join("no-text-encoder");
    let (code, stdout, stderr) = run(&words, &["--ablation", "no-text-encoder"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("ddn w/o text encoder: best"), "{stdout}");
    assert!(
        stderr.contains("the policy reads bags over")
            && stderr.contains("of the unseen instructions"),
        "{stderr}"
    );
    let trained: Vec<String> = std::fs::read_dir(&features)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("train-"))
        .collect();
    assert_eq!(trained.len(), 1, "{trained:?}");
    let spec: serde_json::Value = serde_json::from_str(&log(&words, "agent.json")).unwrap();
    let vocabulary = spec["words"]["words"].as_array().unwrap().len();
    assert!(vocabulary > 10, "{spec}");
    assert!(log(&words, "run.json").contains("\"vocabulary\": "));
    let (code, stdout, stderr) = eval(
        &tmp.path().join("eval-words"),
        &["--checkpoint", words.to_str().unwrap()],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| ddn w/o text encoder |"), "{stdout}");
    // The same command again resumes the finished run and changes nothing.
    let before = log(&words, "dagger-1-log.jsonl");
    let (code, _, stderr) = run(&words, &["--ablation", "no-text-encoder"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("dagger-1: resuming at step"), "{stderr}");
    assert_eq!(log(&words, "dagger-1-log.jsonl"), before);
    // Its weights under another run's agent.json are refused, naming both files, and the
    // other way round: `from`'s best weights as `into`'s dagger-9-best.
    let mixed = |from: &Path, into: &Path, out: &str| {
        std::fs::copy(
            from.join("best.safetensors"),
            into.join("dagger-9-best.safetensors"),
        )
        .unwrap();
        let (code, _, stderr) = eval(
            &tmp.path().join(out),
            &[
                "--checkpoint",
                into.to_str().unwrap(),
                "--weights",
                "dagger-9-best",
            ],
        );
        assert_eq!(code, Some(1), "{stderr}");
        stderr
    };
    let stderr = mixed(&words, &half, "eval-mixed");
    assert!(
        stderr.contains("dagger-9-best.safetensors")
            && stderr.contains(&format!("bags of {vocabulary} words"))
            && stderr.contains("agent.json"),
        "{stderr}"
    );
    // Text-feature weights under the words run's agent.json.
    let stderr = mixed(&half, &words, "eval-mixed-2");
    assert!(
        stderr.contains("a policy reading the text feature")
            && stderr.contains(&format!("bags of {vocabulary} words")),
        "{stderr}"
    );
    // Another episode list is refused, naming the folder.
    let other = tmp.path().join("eval-other");
    let o = ddn(&[
        "eval",
        "--agent",
        "random",
        "--episodes",
        "3",
        "--seeds",
        "1",
        "--houses",
        "4",
        "--size",
        "64",
        "--model",
        &m,
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let r = format!("random={}", other.display());
    let (code, _, stderr) = curve(&["--reference", r.as_str()]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("eval-other") && stderr.contains("other episode lists"),
        "{stderr}"
    );
    // The selector, trained on the same stages with the policy's own Done poses added
    // (segmentation proposals: a 2-step front end boxes nothing), paused and resumed to the
    // same bits, then naming every agent's box.
    let grounding = |dir: &Path, extra: &[&str]| {
        let mut args = vec![
            "train",
            "grounding",
            "--proposals",
            "segmentation",
            "--episodes",
            "8",
            "--houses",
            "4",
            "--jitter",
            "1",
            "--policy-episodes",
            "2",
            "--val-episodes",
            "3",
            "--test-episodes",
            "2",
            "--epochs",
            "3",
            "--batch",
            "4",
            "--size",
            "64",
            "--model",
        ];
        args.push(&m);
        let (a, p) = (attribute.to_str().unwrap(), perception.to_str().unwrap());
        args.extend(["--attribute", a, "--perception", p, "--policy", c]);
        args.extend(["--out", dir.to_str().unwrap()]);
        args.extend_from_slice(extra);
        let o = ddn(&args);
        let (stdout, stderr) = text(&o);
        (o.status.code(), stdout, stderr)
    };
    let g = tmp.path().join("grounding");
    let (code, stdout, stderr) = grounding(&g, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| test-UU |"), "{stdout}");
    assert!(stderr.contains("the policy called Done in"), "{stderr}");
    for f in [
        "run.json",
        "grounding.json",
        "examples/train.safetensors",
        "checkpoint.safetensors",
        "best.safetensors",
        "log.jsonl",
        "validation.jsonl",
        "curves.png",
        "examples.png",
        "eval.json",
        "eval.md",
    ] {
        assert!(g.join(f).is_file(), "{f} missing");
    }
    let g2 = tmp.path().join("grounding-paused");
    let (code, _, stderr) = grounding(&g2, &["--stop-at", "2"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("paused at step 2"), "{stderr}");
    let (code, _, stderr) = grounding(&g2, &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("resuming at step 2"), "{stderr}");
    assert_eq!(log(&g2, "log.jsonl"), log(&g, "log.jsonl"));
    assert_eq!(log(&g2, "eval.md"), log(&g, "eval.md"));
    let (code, _, stderr) = grounding(&g2, &["--lr", "0.5"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("training.lr"), "{stderr}");
    // A selector that also reads the proposals' depth, from the same cached points: its
    // examples are built anew (their tokens are wider), and agents name boxes with it.
    let gd = tmp.path().join("grounding-depth");
    std::fs::create_dir_all(gd.join("examples")).unwrap();
    std::fs::copy(
        g.join("examples/points.json"),
        gd.join("examples/points.json"),
    )
    .unwrap();
    let (code, stdout, stderr) = grounding(&gd, &["--box-depth"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| test-UU |"), "{stdout}");
    assert!(!stderr.contains("the policy called Done in"), "{stderr}");
    let run: serde_json::Value = serde_json::from_str(&log(&gd, "run.json")).unwrap();
    assert_eq!(run["model"]["box_depth"], true, "{run}");
    let plain: serde_json::Value = serde_json::from_str(&log(&g, "run.json")).unwrap();
    assert!(plain["model"].get("box_depth").is_none(), "{plain}");
    let (code, stdout, stderr) = eval(
        &tmp.path().join("eg-ddn-depth"),
        &[
            "--checkpoint",
            c,
            "--weights",
            "bc-best",
            "--grounding",
            gd.to_str().unwrap(),
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| ddn |"), "{stdout}");
    let gs = g.to_str().unwrap();
    let (code, stdout, stderr) = eval(
        &tmp.path().join("eg-ddn"),
        &["--checkpoint", c, "--weights", "bc-best", "--grounding", gs],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("Selector at Done: vg on segmentation proposals*")
            && stdout.contains("| ddn |"),
        "{stdout}"
    );
    let o = ddn(&[
        "eval",
        "--agent",
        "random",
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--houses",
        "4",
        "--size",
        "64",
        "--model",
        &m,
        "--grounding",
        gs,
        "--out",
        tmp.path().join("eg-random").to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stdout.contains("| random |") && stdout.contains("Selector at Done: vg"),
        "{stdout}"
    );
    let (code, _, stderr) = eval(
        &tmp.path().join("eg-bad"),
        &["--checkpoint", c, "--grounding", c],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("grounding.json"), "{stderr}");
    // An abstaining selector, the learned stop: trained on the policy's walks too (every
    // 20th pose of 100 steps: 5 a walk), its failures kept, its epochs chosen on the
    // validation walks. Walks without it are refused.
    let ga = tmp.path().join("grounding-abstain");
    let (code, stdout, stderr) = grounding(
        &ga,
        &["--abstain", "--walk-episodes", "2", "--walk-every", "20"],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains(
            "the policy walked 2 training and 3 validation episodes without its stop: 10 and 15 poses"
        ),
        "{stderr}"
    );
    assert!(
        stdout.contains("The learned stop on 15 frames") && stdout.contains("| test-UU |"),
        "{stdout}"
    );
    let run: serde_json::Value = serde_json::from_str(&log(&ga, "run.json")).unwrap();
    assert_eq!(run["model"]["abstain"], true, "{run}");
    assert_eq!(run["walks"], serde_json::json!([2, 20]), "{run}");
    assert!(plain.get("walks").is_none() && plain["model"].get("abstain").is_none());
    assert!(log(&ga, "validation.jsonl").contains("\"stop_loss\""));
    let (code, _, stderr) = grounding(&tmp.path().join("g-walks"), &["--walk-episodes", "2"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("give --abstain and --policy"), "{stderr}");
    // With it the policy, its own stop taken away, stops where the selector is sure; a
    // threshold of 0 stops every episode at its first step.
    let gas = ga.to_str().unwrap();
    let stopped = |out: &str, threshold: &str| {
        eval(
            &tmp.path().join(out),
            &[
                "--checkpoint",
                c,
                "--weights",
                "bc-best",
                "--grounding",
                gas,
                "--done-gate",
                "never",
                "--learned-stop",
                threshold,
            ],
        )
    };
    let (code, stdout, stderr) = stopped("eg-stop", "0.5");
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stdout.contains("| ddn + Done gate (never) + learned stop (0.5) |")
            && stdout.contains("Learned stop: Done where the selector's confidence"),
        "{stdout}"
    );
    assert!(log(&tmp.path().join("eg-stop"), "run.json").contains("\"learned_stop\""));
    let (code, _, stderr) = stopped("eg-stop-0", "0");
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains(": 8 episodes, 8 steps;"), "{stderr}");
    // A selector that does not abstain, none, and a threshold past 1 are refused.
    let (code, _, stderr) = eval(
        &tmp.path().join("eg-stop-plain"),
        &[
            "--checkpoint",
            c,
            "--grounding",
            gs,
            "--learned-stop",
            "0.5",
        ],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("needs a selector that abstains"),
        "{stderr}"
    );
    let (code, _, stderr) = eval(
        &tmp.path().join("eg-stop-none"),
        &["--checkpoint", c, "--learned-stop", "0.5"],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("give --grounding DIR"), "{stderr}");
    let (code, _, stderr) = stopped("eg-stop-2", "2");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("not a probability in 0..=1"), "{stderr}");
    // Thresholds compared on validation houses, beside none; the best goes to choice.json,
    // which `eval --choice` then stops by.
    let vstop = tmp.path().join("stop-choice");
    let o = validate(&[
        "--acting",
        "greedy",
        "--done-gate",
        "never",
        "--grounding",
        gas,
        "--learned-stop",
        "none",
        "--learned-stop",
        "0",
        "--out",
        vstop.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stdout.contains("| Greedy | never | none | none | ")
            && stdout.contains("| Greedy | never | none | 0 | "),
        "{stdout}"
    );
    let at_once = stdout
        .lines()
        .find(|l| l.starts_with("| Greedy | never | none | 0 |"))
        .unwrap();
    assert!(at_once.contains("| 2/2 | 1.0 |"), "{at_once}");
    let choice: serde_json::Value = serde_json::from_str(&log(&vstop, "choice.json")).unwrap();
    assert_eq!(choice["done_gate"], "never", "{choice}");
    assert!(
        choice.get("instructions").is_none(),
        "seen, as before: {choice}"
    );
    // Validation on instructions neither the policy nor the test lists use.
    let held = tmp.path().join("held-out");
    let o = validate(&[
        "--acting",
        "greedy",
        "--instructions",
        "held-out",
        "--out",
        held.to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("held-out instructions: "), "{stderr}");
    let choice: serde_json::Value = serde_json::from_str(&log(&held, "choice.json")).unwrap();
    assert_eq!(choice["instructions"], "held-out", "{choice}");
    assert!(choice.get("pooled_with").is_none(), "{choice}");
    let held_rows: serde_json::Value =
        serde_json::from_str(&log(&held, "validation.json")).unwrap();
    // Seen and held-out pooled: each set's episodes, every row on all of them, each set's
    // NSR beside the pooled one, which is their mean.
    let pooled = tmp.path().join("pooled");
    let o = validate(&[
        "--acting",
        "greedy",
        "--instructions",
        "seen",
        "--instructions",
        "held-out",
        "--instructions",
        "seen",
        "--out",
        pooled.to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("  by instructions: seen ") && stderr.contains(", held-out "),
        "{stderr}"
    );
    let choice: serde_json::Value = serde_json::from_str(&log(&pooled, "choice.json")).unwrap();
    assert!(choice.get("instructions").is_none(), "seen first: {choice}");
    assert_eq!(
        choice["pooled_with"],
        serde_json::json!(["held-out"]),
        "{choice}"
    );
    assert_eq!(choice["episodes"], 4, "{choice}");
    let table: serde_json::Value = serde_json::from_str(&log(&pooled, "validation.json")).unwrap();
    assert_eq!(
        table["instructions"],
        serde_json::json!(["seen", "held-out"]),
        "{table}"
    );
    let row = &table["rows"][0];
    let by = &row["by_instructions"];
    let (seen, held_nsr) = (
        by["seen"].as_f64().unwrap(),
        by["held-out"].as_f64().unwrap(),
    );
    assert!(
        (row["validation_nsr"].as_f64().unwrap() - (seen + held_nsr) / 2.0).abs() < 1e-6,
        "{row}"
    );
    assert_eq!(
        held_nsr,
        held_rows["rows"][0]["validation_nsr"].as_f64().unwrap(),
        "the held-out episodes as validated alone (the same ids, so the same agent seeds)"
    );
    // The stop check: with a threshold of 1 no Done of the policy stands.
    let (code, stdout, stderr) = eval(
        &tmp.path().join("eg-check"),
        &[
            "--checkpoint",
            c,
            "--weights",
            "bc-best",
            "--grounding",
            gas,
            "--stop-check",
            "1",
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("| ddn + stop check (1) |"), "{stdout}");
    assert!(stderr.contains(": 8 episodes, 800 steps;"), "{stderr}");
    let o = validate(&["--grounding", gas]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("--learned-stop C"), "{}", text(&o).1);
    // Missing pieces are named.
    let (code, _, stderr) = eval(&tmp.path().join("e4"), &[]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("--agent ddn needs --checkpoint DIR"),
        "{stderr}"
    );
    let (code, _, stderr) = eval(
        &tmp.path().join("e5"),
        &["--checkpoint", c, "--weights", "worst"],
    );
    assert_eq!(code, Some(2), "{stderr}");
    let (code, _, stderr) = eval(
        &tmp.path().join("e6"),
        &["--checkpoint", tmp.path().to_str().unwrap()],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("agent.json"), "{stderr}");
    // An empty trajectory file is refused by name.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("trajectories.jsonl"), "").unwrap();
    let o = ddn(&[
        "train",
        "policy",
        "--trajectories",
        empty.to_str().unwrap(),
        "--attribute",
        attribute.to_str().unwrap(),
        "--perception",
        perception.to_str().unwrap(),
        "--model",
        &m,
        "--val-trajectories",
        "2",
        "--houses",
        "4",
        "--size",
        "64",
        "--out",
        tmp.path().join("bad").to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("empty/trajectories.jsonl") && stderr.contains("holds no trajectory"),
        "{stderr}"
    );
}

/// A store is named by its inputs, so it must hold the same bits whichever run computed it:
/// the validation store of two runs with other training trajectories is one store.
#[test]
fn a_validation_store_is_the_same_bits_beside_other_training_trajectories() {
    let tmp = tempfile::tempdir().unwrap();
    let m = model_dir();
    let attribute = shared_attribute().join("attribute");
    let perception = tmp.path().join("perception");
    tiny_perception(&perception, &attribute, "1", &m);
    let stores = |episodes: &str| -> PathBuf {
        let run = tmp.path().join(format!("run-{episodes}"));
        let features = run.join("features");
        let (a, p, f) = (
            attribute.to_str().unwrap(),
            perception.to_str().unwrap(),
            features.to_str().unwrap(),
        );
        ddn_into(
            &[
                "train",
                "policy",
                "--features-only",
                "--episodes",
                episodes,
                "--houses",
                "6",
                "--val-trajectories",
                "4",
                "--size",
                "64",
                "--model",
                &m,
                "--attribute",
                a,
                "--perception",
                p,
                "--features",
                f,
            ],
            &run,
            None,
        );
        let val: Vec<PathBuf> = std::fs::read_dir(&features)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("val-"))
            .collect();
        assert_eq!(val.len(), 1, "{val:?}");
        val[0].clone()
    };
    let (a, b) = (stores("12"), stores("3"));
    assert_eq!(a.file_name(), b.file_name());
    same_bytes(&a, &b, &["shard-0000.safetensors"]);
}

fn same_bytes(a: &Path, b: &Path, files: &[&str]) {
    for f in files {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(
            x == y,
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// `ddn ARGS --out OUT [--shard S]`, which must succeed.
fn ddn_into(args: &[&str], out: &Path, shard: Option<&str>) {
    let mut all = args.to_vec();
    all.extend(["--out", out.to_str().unwrap()]);
    if let Some(s) = shard {
        all.extend(["--shard", s]);
    }
    let o = ddn(&all);
    assert_eq!(o.status.code(), Some(0), "{args:?}: {}", text(&o).1);
}

#[test]
fn sharded_eval_and_collect_merge_to_the_unsharded_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let eval = [
        "eval",
        "--agent",
        "fbe",
        "--seeds",
        "2",
        "--episodes",
        "3",
        "--houses",
        "5",
        "--size",
        "64",
    ];
    let whole = tmp.path().join("whole");
    ddn_into(&eval, &whole, None);
    let sharded = tmp.path().join("sharded");
    ddn_into(&eval, &sharded, Some("0/3"));
    // Merging before every shard is done is refused, naming what is missing.
    let o = ddn(&["merge", sharded.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o).1.contains("shards 1/3, 2/3 of 3 are missing"),
        "{}",
        text(&o).1
    );
    ddn_into(&eval, &sharded, Some("2/3"));
    ddn_into(&eval, &sharded, Some("1/3"));
    let o = ddn(&["merge", sharded.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    assert!(text(&o).0.contains("| fbe* |"), "{}", text(&o).0);
    same_bytes(
        &whole,
        &sharded,
        &[
            "run.json",
            "episodes.json",
            "records.jsonl",
            "results.json",
            "results.md",
            "results.csv",
        ],
    );
    let bad = ddn(&[
        "eval",
        "--agent",
        "random",
        "--episodes",
        "2",
        "--shard",
        "3/3",
        "--out",
        "x",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(text(&bad).1.contains("I/N"), "{}", text(&bad).1);

    let collect = [
        "collect",
        "--split",
        "train",
        "--episodes",
        "10",
        "--houses",
        "4",
        "--size",
        "64",
    ];
    let whole = tmp.path().join("traj-whole");
    ddn_into(&collect, &whole, None);
    let sharded = tmp.path().join("traj-sharded");
    for s in ["1/4", "0/4", "3/4", "2/4"] {
        ddn_into(&collect, &sharded, Some(s));
    }
    let o = ddn(&["merge", sharded.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    same_bytes(&whole, &sharded, &["run.json", "trajectories.jsonl"]);
}

#[test]
fn run_builds_every_stage_skips_what_is_done_and_reruns_what_changed() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let model = model_dir();
    let set = [
        "collect.episodes=16",
        "collect.houses=4",
        "attribute.steps=4",
        "perception.frames=24",
        "perception.steps=2",
        "perception.houses=4",
        "perception.eval_frames=6",
        "perception.refine_steps=2",
        "features.val_trajectories=4",
        "policy.epochs=1",
        "policy.val_episodes=2",
        "grounding.episodes=12",
        "grounding.houses=4",
        "grounding.policy_episodes=2",
        "grounding.val_episodes=4",
        "grounding.test_episodes=2",
        "grounding.epochs=1",
        "grounding.proposals=segmentation",
        "eval.episodes=2",
        "eval.houses=4",
        "eval.save_episodes=1",
        "eval.baselines=[\"random\"]",
        "gate.episodes=2",
        "run.size=64",
    ];
    let run = |extra: &[&str]| -> (String, String) {
        let mut args = vec!["run", "--plain", "--out", dir.to_str().unwrap()];
        let model_set = format!("run.model={model}");
        args.extend(["--set", &model_set]);
        for s in &set {
            args.extend(["--set", s]);
        }
        args.extend_from_slice(extra);
        let o = ddn(&args);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
        text(&o)
    };
    let (stdout, stderr) = run(&[]);
    assert!(
        stdout.contains("| random |") && stdout.contains("| ddn "),
        "{stdout}"
    );
    assert!(stderr.contains("[9/9] eval/ddn: done"), "{stderr}");
    for f in [
        "config.toml",
        "report.md",
        "results.json",
        "collect/stage.json",
        "gate/ddn/choice.json",
        "gate/ddn/validation.json",
        "eval/ddn/stage.json",
    ] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for part in [
        "## Results",
        "| ddn ",
        "## Stages",
        "attribute/loss.png",
        "grounding/curves.png",
        "_map.png",
        "| gate/ddn | 2 |",
        "The box refiner's second look: without it, box recall@k all ",
        "perception/refiner.png",
    ] {
        assert!(report.contains(part), "{part} not in the report:\n{report}");
    }
    // The ddn row acts by the gate stage's choice, made on validation houses for its
    // weights, and names its gate when one was chosen.
    let choice: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("gate/ddn/choice.json")).unwrap())
            .unwrap();
    let eval_run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval/ddn/run.json")).unwrap())
            .unwrap();
    match choice["done_gate"].as_str() {
        None => assert!(eval_run.get("done_gate").is_none(), "{eval_run}"),
        Some(g) => assert!(
            stdout.contains(&format!("| ddn + Done gate ({g}) |")),
            "{stdout}"
        ),
    }
    // The features stage in two shards into another store folder: the same files.
    let stage: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("features/stage.json")).unwrap())
            .unwrap();
    let command: Vec<String> = stage["command"]
        .as_str()
        .unwrap()
        .split(' ')
        .skip(1)
        .map(str::to_owned)
        .collect();
    let store = dir.join("features/store");
    let other = tmp.path().join("store-in-shards");
    for s in ["1/2", "0/2"] {
        let mut args: Vec<String> = command.clone();
        let at = args.iter().position(|a| a == "--features").unwrap();
        args[at + 1] = other.display().to_string();
        let at = args.iter().position(|a| a == "--out").unwrap();
        args[at + 1] = tmp.path().join("features-shards").display().to_string();
        args.extend(["--shard".to_owned(), s.to_owned()]);
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = ddn(&refs);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    }
    for e in std::fs::read_dir(&store).unwrap() {
        let sub = e.unwrap().path();
        let name = sub.file_name().unwrap().to_owned();
        for f in std::fs::read_dir(&sub).unwrap() {
            let f = f.unwrap().path();
            let twin = other.join(&name).join(f.file_name().unwrap());
            assert!(
                std::fs::read(&f).unwrap() == std::fs::read(&twin).unwrap(),
                "{}",
                twin.display()
            );
        }
    }
    // Nothing changed: every stage is skipped.
    let (_, stderr) = run(&[]);
    assert_eq!(
        stderr
            .matches("done before with these settings, skipped")
            .count(),
        9,
        "{stderr}"
    );
    // A switch turned on is a flag of its stage's command, and reruns that stage and what
    // reads it (a dry run: nothing runs).
    let (stdout, stderr) = run(&["--set", "grounding.box_depth=true", "--dry-run"]);
    let grounding = stdout
        .lines()
        .find(|l| l.starts_with("grounding "))
        .unwrap_or_else(|| panic!("{stdout}{stderr}"));
    assert!(
        grounding.contains("settings changed, reruns") && grounding.contains(" --box-depth"),
        "{stdout}"
    );
    let policy = stdout
        .lines()
        .find(|l| l.starts_with("policy/ddn "))
        .unwrap();
    assert!(policy.contains("done, skipped"), "{stdout}");
    // One evaluation setting changed: only the evaluation stages run again.
    let (stdout, stderr) = run(&["--set", "eval.seeds=2"]);
    assert_eq!(
        stderr
            .matches("done before with these settings, skipped")
            .count(),
        7,
        "{stderr}"
    );
    assert!(
        stderr.contains("eval/random: its settings or inputs changed"),
        "{stderr}"
    );
    let row = stdout
        .lines()
        .rfind(|l| l.starts_with("| random |"))
        .unwrap();
    assert!(!row.contains("(-)"), "two seeds give a std: {row}");
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(config.contains("seeds = 2"), "{config}");
    // A bad value is refused before anything runs, naming the key.
    let o = ddn(&[
        "run",
        "--out",
        dir.to_str().unwrap(),
        "--set",
        "perception.steps=0",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o).1.contains("perception.steps = 0"),
        "{}",
        text(&o).1
    );
}

/// Two sample ProcTHOR houses as JSON-lines files: a gzip one for the seen houses and a
/// plain one (the other order) for the unseen houses.
fn procthor_files(dir: &Path) -> Option<(PathBuf, PathBuf)> {
    let base =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/procthor-sample-houses");
    let read = |n: &str| -> Option<String> {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(base.join(n)).ok()?).ok()?;
        Some(v.to_string())
    };
    let (Some(a), Some(b)) = (read("train_4.json"), read("house_3703.json")) else {
        eprintln!("skipped: the sample ProcTHOR houses are not there");
        return None;
    };
    let seen = dir.join("train.jsonl.gz");
    let f = std::fs::File::create(&seen).unwrap();
    let mut z = flate2::write::GzEncoder::new(f, flate2::Compression::fast());
    std::io::Write::write_all(&mut z, format!("{a}\n{b}\n").as_bytes()).unwrap();
    z.finish().unwrap();
    let unseen = dir.join("val.jsonl");
    std::fs::write(&unseen, format!("{b}\n{a}\n")).unwrap();
    Some((seen, unseen))
}

#[test]
fn thor_eval_records_simulator_failures_keeps_finished_episodes_and_retries() {
    if !Command::new("python3")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
    {
        eprintln!("skipped: python3 is not installed");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let Some((seen, unseen)) = procthor_files(dir.path()) else {
        return;
    };
    let fake =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../ddn-sim-bridge/tests/fake_ai2thor");
    let run = |out: &Path, extra: &[&str], env: &[(&str, &str)]| {
        let mut c = ddn_command();
        c.args([
            "eval",
            "--agent",
            "oracle",
            "--houses",
            "2",
            "--episodes",
            "3",
            "--seeds",
            "1",
            "--houses-seen",
            seen.to_str().unwrap(),
            "--houses-unseen",
            unseen.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(extra)
        .env("PYTHONPATH", &fake);
        for (k, v) in env {
            c.env(k, v);
        }
        let o = c.output().unwrap();
        let (stdout, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(0), "{stderr}");
        (stdout, stderr)
    };
    // The paper's houses named by index, in the embedded simulator and in AI2-THOR.
    let embedded = dir.path().join("embedded");
    run(&embedded, &[], &[]);
    let lists = std::fs::read_to_string(embedded.join("episodes.json")).unwrap();
    assert!(
        lists.contains("\"house\":\"procthor:train/")
            && lists.contains("\"house\":\"procthor:val/")
    );
    let clean = dir.path().join("thor");
    let (stdout, _) = run(&clean, &["--sim", "thor"], &[]);
    assert!(stdout.contains("| oracle |"), "{stdout}");
    // The episode lists do not depend on the simulator.
    assert_eq!(
        std::fs::read_to_string(clean.join("episodes.json")).unwrap(),
        lists
    );

    // The sidecar dies at its fourth request of every episode: each is recorded as failed,
    // with the reason, and the run finishes.
    let faulty = dir.path().join("faulty");
    let (_, stderr) = run(&faulty, &["--sim", "thor"], &[("FAKE_THOR_DIE_AT", "4")]);
    assert!(
        stderr.contains("failed in the simulator") && stderr.contains("--retry-failed"),
        "{stderr}"
    );
    let records = std::fs::read_to_string(faulty.join("records.jsonl")).unwrap();
    let failed = records
        .lines()
        .filter(|l| l.contains("\"failure\""))
        .count();
    assert!(failed > 0, "{records}");
    assert!(records.contains("exited (exit status: 7)") && records.contains("dying as asked"));
    // A rerun keeps them; --retry-failed runs them again, to the records of a clean run.
    run(&faulty, &["--sim", "thor"], &[]);
    assert_eq!(
        std::fs::read_to_string(faulty.join("records.jsonl")).unwrap(),
        records
    );
    run(&faulty, &["--sim", "thor", "--retry-failed"], &[]);
    let sorted = |p: &Path| {
        let mut v: Vec<String> = std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(str::to_owned)
            .collect();
        v.sort();
        v
    };
    assert_eq!(
        sorted(&faulty.join("records.jsonl")),
        sorted(&clean.join("records.jsonl"))
    );

    // Without ProcTHOR houses, or with a sidecar that cannot start: clear errors.
    let o = ddn(&[
        "eval",
        "--agent",
        "random",
        "--sim",
        "thor",
        "--episodes",
        "2",
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert_ne!(o.status.code(), Some(0));
    assert!(text(&o).1.contains("--houses-seen"), "{}", text(&o).1);
}

/// What the test chat server does with request `n` (0-based) whose user prompt is `prompt`.
enum Reply {
    /// A chat completion whose content is this text.
    Content(String),
    /// An HTTP error.
    Status(u16),
    /// Close the connection without answering.
    Close,
    /// Wait this long, then answer with this text.
    Slow(std::time::Duration, String),
}

/// A local OpenAI-compatible chat server: requests are counted and their Authorization
/// headers kept.
struct ChatServer {
    url: String,
    requests: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    auth: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

fn chat_server(reply: impl Fn(usize, &str) -> Reply + Send + Sync + 'static) -> ChatServer {
    use std::io::{BufRead, BufReader, Read, Write};
    use std::sync::atomic::Ordering;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let requests = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let auth = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let reply = std::sync::Arc::new(reply);
    let (count, keys) = (requests.clone(), auth.clone());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            let (reply, count, keys) = (reply.clone(), count.clone(), keys.clone());
            std::thread::spawn(move || {
                let mut r = BufReader::new(stream.try_clone().unwrap());
                let mut len = 0usize;
                let mut line = String::new();
                loop {
                    line.clear();
                    if r.read_line(&mut line).unwrap_or(0) == 0 {
                        return;
                    }
                    let l = line.trim_end();
                    if l.is_empty() {
                        break;
                    }
                    let lower = l.to_ascii_lowercase();
                    if let Some(v) = lower.strip_prefix("content-length:") {
                        len = v.trim().parse().unwrap();
                    }
                    if lower.starts_with("authorization:") {
                        keys.lock()
                            .unwrap()
                            .push(l["authorization:".len()..].trim().to_owned());
                    }
                }
                let mut body = vec![0; len];
                r.read_exact(&mut body).unwrap();
                let req: serde_json::Value = serde_json::from_slice(&body).unwrap();
                let prompt = req["messages"][1]["content"]
                    .as_str()
                    .unwrap_or("")
                    .to_owned();
                let n = count.fetch_add(1, Ordering::SeqCst);
                let respond = |stream: &mut std::net::TcpStream, status: u16, text: String| {
                    let head = format!(
                        "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                        text.len()
                    );
                    let _ = stream.write_all(head.as_bytes());
                    let _ = stream.write_all(text.as_bytes());
                };
                let completion = |content: &str| {
                    serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]}).to_string()
                };
                match reply(n, &prompt) {
                    Reply::Content(c) => respond(&mut stream, 200, completion(&c)),
                    Reply::Status(s) => {
                        respond(&mut stream, s, "{\"error\": \"overloaded\"}".into())
                    }
                    Reply::Close => {}
                    Reply::Slow(d, c) => {
                        std::thread::sleep(d);
                        respond(&mut stream, 200, completion(&c));
                    }
                }
            });
        }
    });
    ChatServer {
        url,
        requests,
        auth,
    }
}

/// A good answer to a generation prompt: as many instructions as it asks for, satisfied by
/// its focus types, named by its batch.
fn good_answer(prompt: &str) -> String {
    let batch: String = prompt["Batch ".len()..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    let n: usize = prompt
        .split("Write ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let focus: Vec<&str> = prompt
        .split("such as ")
        .nth(1)
        .unwrap()
        .split(" can meet")
        .next()
        .unwrap()
        .split(", ")
        .collect();
    let items: Vec<serde_json::Value> = (0..n)
        .map(|i| {
            serde_json::json!({
                "instruction": format!("I have need number {i} of batch {batch}."),
                // Spelled as a model might: spaces and lower case are forgiven.
                "objects": focus.iter().map(|t| t.to_lowercase()).collect::<Vec<_>>(),
                "language_objects": ["a thing", "another thing"],
            })
        })
        .collect();
    format!("```json\n{}\n```", serde_json::json!({"demands": items}))
}

#[test]
fn dataset_generate_asks_a_chat_server_retries_bad_answers_caches_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("generated");
    // Request 0 is answered badly five ways before a good answer.
    let server = chat_server(|n, prompt| {
        match n {
        0 => Reply::Content("Sure! Here are some demands.".into()),
        1 => Reply::Content(
            r#"{"demands": [{"instruction": "I am bored.", "objects": ["Spaceship"], "language_objects": ["rocket"]}]}"#.into(),
        ),
        2 => Reply::Status(500),
        3 => Reply::Close,
        4 => Reply::Slow(std::time::Duration::from_secs(4), good_answer(prompt)),
        _ => Reply::Content(good_answer(prompt)),
    }
    });
    let generate = |url: &str, out: &Path, attempts: &str| {
        ddn_command()
            .args([
                "dataset",
                "generate",
                "--endpoint",
                url,
                "--model",
                "test-model",
                "--out",
                out.to_str().unwrap(),
                "--demands",
                "25",
                "--per-request",
                "10",
                "--attempts",
                attempts,
                "--timeout",
                "2",
                "--api-key-env",
                "DDN_TEST_API_KEY",
            ])
            .env("DDN_TEST_API_KEY", "sekret-key")
            .output()
            .unwrap()
    };
    let o = generate(&server.url, &out, "6");
    let (stdout, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(
        stdout.contains("25 instructions") && stdout.contains("5 retried"),
        "{stdout}"
    );
    // 5 bad answers and the good one for request 0, then two more requests.
    assert_eq!(server.requests.load(std::sync::atomic::Ordering::SeqCst), 8);
    assert!(
        server
            .auth
            .lock()
            .unwrap()
            .iter()
            .all(|a| a == "Bearer sekret-key")
    );
    let o = ddn(&["dataset", "validate", "--official", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    assert!(
        text(&o).0.contains("valid (25 instructions"),
        "{}",
        text(&o).0
    );
    let instructions = std::fs::read_to_string(out.join("instruction.json")).unwrap();
    assert!(
        instructions.contains("\"ArmChair\""),
        "the focus types of batch 0: {instructions}"
    );
    // The key never lands in the folder.
    for f in std::fs::read_dir(&out).unwrap() {
        let bytes = std::fs::read(f.unwrap().path()).unwrap();
        assert!(!String::from_utf8_lossy(&bytes).contains("sekret"));
    }

    // A rerun asks nothing: every answer comes from the cache, and the files are the same.
    let quiet = chat_server(|_, prompt| Reply::Content(good_answer(prompt)));
    let o = generate(&quiet.url, &out, "6");
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    assert_eq!(quiet.requests.load(std::sync::atomic::Ordering::SeqCst), 0);
    assert_eq!(
        std::fs::read_to_string(out.join("instruction.json")).unwrap(),
        instructions
    );

    // A server that only answers nonsense: the error quotes the answer, nothing is written.
    let bad = chat_server(|_, _| Reply::Content("I cannot help with that.".into()));
    let out2 = dir.path().join("never");
    let o = generate(&bad.url, &out2, "2");
    let (_, stderr) = text(&o);
    assert_ne!(o.status.code(), Some(0));
    assert!(
        stderr.contains("2 attempts") && stderr.contains("I cannot help with that."),
        "{stderr}"
    );
    assert!(!out2.join("instruction.json").exists());
}

/// A small random CLIP folder in the published layout: the stand-in for real weights.
fn small_clip(dir: &Path) -> PathBuf {
    let shape = ddn_grounding::clip::ClipShape {
        text_dim: 32,
        text_mlp: 64,
        text_heads: 4,
        text_layers: 1,
        text_positions: 77,
        vocab: 0,
        vision_dim: 32,
        vision_mlp: 64,
        vision_heads: 4,
        vision_layers: 1,
        image_size: 32,
        patch_size: 16,
        channels: 3,
        projection_dim: 24,
    };
    let words = [
        "i",
        "need",
        "want",
        "a",
        "to",
        "something",
        "am",
        "my",
        "some",
        "the",
    ];
    let path = dir.join("clip-small");
    ddn_grounding::clip::write_random_checkpoint(&path, &shape, &words, 3).unwrap();
    path
}

#[test]
fn clip_as_the_text_encoder_and_the_crop_embedder_trains_and_evaluates_the_agent() {
    let tmp = tempfile::tempdir().unwrap();
    let clip = small_clip(tmp.path());
    let c = clip.to_str().unwrap();
    let attribute = tmp.path().join("attribute");
    let perception = tmp.path().join("perception");
    let policy = tmp.path().join("policy");
    let ok = |args: &[&str]| {
        let o = ddn(args);
        let (stdout, stderr) = text(&o);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {stderr}");
        stdout
    };
    ok(&[
        "train",
        "attribute",
        "--steps",
        "2",
        "--model",
        c,
        "--out",
        attribute.to_str().unwrap(),
    ]);
    tiny_perception(&perception, &attribute, "2", c);
    let policy_args = |model: &str, out: &Path| -> Vec<String> {
        [
            "train",
            "policy",
            "--episodes",
            "4",
            "--houses",
            "4",
            "--val-trajectories",
            "2",
            "--val-episodes",
            "2",
            "--epochs",
            "1",
            "--eval-every",
            "1",
            "--batch",
            "4",
            "--size",
            "64",
            "--crops",
            "clip",
            "--model",
            model,
            "--attribute",
            attribute.to_str().unwrap(),
            "--perception",
            perception.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let args = policy_args(c, &policy);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(policy.join("agent.json")).unwrap()).unwrap();
    assert_eq!(spec["clip_crops"], serde_json::json!(true), "{spec}");
    assert_eq!(spec["text_dim"], serde_json::json!(24), "{spec}");
    assert!(
        spec["text_encoder"]
            .as_str()
            .unwrap()
            .starts_with("clip-small@")
    );
    let eval = tmp.path().join("eval");
    let stdout = ok(&[
        "eval",
        "--agent",
        "ddn",
        "--checkpoint",
        policy.to_str().unwrap(),
        "--model",
        c,
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--houses",
        "2",
        "--size",
        "64",
        "--out",
        eval.to_str().unwrap(),
    ]);
    assert!(stdout.contains("| ddn |"), "{stdout}");

    // CLIP crops need a CLIP model, and an evaluation needs the run's own.
    let m = model_dir();
    if !Path::new(&m).join("model.safetensors").is_file() {
        return;
    }
    let args = policy_args(&m, &tmp.path().join("not-clip"));
    let o = ddn(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_ne!(o.status.code(), Some(0));
    assert!(
        text(&o).1.contains("--model must name a CLIP folder"),
        "{}",
        text(&o).1
    );
    let o = ddn(&[
        "eval",
        "--agent",
        "ddn",
        "--checkpoint",
        policy.to_str().unwrap(),
        "--model",
        &m,
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--out",
        tmp.path().join("e2").to_str().unwrap(),
    ]);
    assert_ne!(o.status.code(), Some(0));
    assert!(
        text(&o).1.contains("embeds crops with CLIP"),
        "{}",
        text(&o).1
    );
}
