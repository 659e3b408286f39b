//! `ddn compare A B [A2 B2 ...]`: two `ddn eval` folders that ran the same episodes,
//! compared episode by episode (`ddn_metrics::paired`): per setting and over all settings,
//! each agent's rates, B − A with a 95% interval, the episodes only one of them solved and
//! the exact McNemar p-value. Further pairs (the same two recipes trained with other seeds)
//! pool their episodes into that table, and a second table takes each pair as one
//! observation: each pair's B − A, their mean and sd, and the t interval over pairs, which
//! holds the variation between trainings too. Read-only.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use ddn_metrics::paired::{
    compare_pairs, compare_records, spread_over_pairs, spread_to_markdown, to_markdown,
};
use ddn_metrics::{EpisodeRecord, Judge};
use serde_json::json;

use crate::args::write_atomic;

#[derive(clap::Args, Debug)]
pub struct CompareArgs {
    /// The `ddn eval --out` folders, in pairs: agent A's (the reference: differences are
    /// B − A), then agent B's on the same episode lists and seeds. Further pairs are the same
    /// two agents trained again (another seed each): `A B A2 B2 A3 B3`.
    #[arg(value_name = "A B", num_args = 2.., required = true)]
    runs: Vec<PathBuf>,
    /// Also write the comparison as JSON to this file (atomically).
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// An evaluation folder's agent name, judge and records, read without changing anything.
fn read(dir: &Path) -> Result<(String, Judge, Vec<EpisodeRecord>)> {
    let (agent, summary) = crate::curve_cmd::first_row(dir)?;
    let path = dir.join(ddn_policy::run::RECORDS_FILE);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut records = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let r: EpisodeRecord = serde_json::from_str(line).with_context(|| {
            format!(
                "{} line {}: not an episode record (a run still writing, or killed mid-line: let `ddn eval` finish or rerun it)",
                path.display(),
                i + 1
            )
        })?;
        records.push(r);
    }
    Ok((agent, summary.judge, records))
}

pub fn compare(args: CompareArgs) -> Result<()> {
    if !args.runs.len().is_multiple_of(2) {
        bail!(
            "ddn compare takes its evaluation folders in pairs (A B, then A2 B2, ...): {} given, the last ({}) has no partner",
            args.runs.len(),
            args.runs[args.runs.len() - 1].display()
        );
    }
    let mut runs = Vec::new();
    for dir in &args.runs {
        runs.push(read(dir)?);
    }
    let judge = runs[0].1;
    if let Some((i, r)) = runs.iter().enumerate().find(|(_, r)| r.1 != judge) {
        bail!(
            "{} and {} were judged by other rules ({judge:?} against {:?}): compare runs of the same judge",
            args.runs[0].display(),
            args.runs[i].display(),
            r.1
        );
    }
    let (name_a, name_b) = (runs[0].0.clone(), runs[1].0.clone());
    // Pairs are meant to be the same two recipes trained again; say so where a later pair's
    // agents are named otherwise (another recipe, a gate chosen differently), and go on.
    for (i, p) in runs.chunks(2).enumerate().skip(1) {
        for (side, first, this) in [("A", &name_a, &p[0].0), ("B", &name_b, &p[1].0)] {
            if this != first {
                eprintln!(
                    "warning: pair {}'s {side} is {this:?}, pair 1's is {first:?}: the table names them as pair 1 does",
                    i + 1
                );
            }
        }
    }
    let (name_a, name_b) = if name_a == name_b {
        (format!("{name_a} (A)"), format!("{name_b} (B)"))
    } else {
        (name_a, name_b)
    };
    let dirs: Vec<(&PathBuf, &PathBuf)> = args.runs.chunks(2).map(|p| (&p[0], &p[1])).collect();
    let pairs: Vec<(&[EpisodeRecord], &[EpisodeRecord])> = runs
        .chunks(2)
        .map(|p| (p[0].2.as_slice(), p[1].2.as_slice()))
        .collect();
    let mut per_pair = Vec::new();
    for ((a, b), (da, db)) in pairs.iter().zip(&dirs) {
        per_pair.push(
            compare_records(a, b, judge).with_context(|| {
                format!("cannot compare {} with {}", da.display(), db.display())
            })?,
        );
    }
    let rows = if pairs.len() == 1 {
        per_pair[0].clone()
    } else {
        compare_pairs(&pairs, judge)?
    };
    let episodes: usize = pairs.iter().map(|(a, _)| a.len()).sum();
    if pairs.len() == 1 {
        println!(
            "A = {name_a} ({}), B = {name_b} ({}): {episodes} episodes paired; percent; differences are B − A",
            dirs[0].0.display(),
            dirs[0].1.display(),
        );
    } else {
        println!(
            "A = {name_a}, B = {name_b}: {} pairs of runs, {episodes} episodes paired in all; percent; differences are B − A",
            pairs.len()
        );
        for (i, (a, b)) in dirs.iter().enumerate() {
            println!("  pair {}: A {}, B {}", i + 1, a.display(), b.display());
        }
        println!("\nThe pairs' episodes pooled (these trained agents on these episodes):\n");
    }
    print!("{}", to_markdown(&rows, &name_a, &name_b));
    let spread = if pairs.len() > 1 {
        let spread = spread_over_pairs(&per_pair)?;
        println!(
            "\nEach pair one observation (the interval holds the variation between trainings):\n"
        );
        print!("{}", spread_to_markdown(&spread, &name_a, &name_b));
        Some(spread)
    } else {
        None
    };
    if let Some(path) = &args.json {
        let doc = if let Some(spread) = spread {
            let pairs: Vec<_> = dirs
                .iter()
                .zip(&per_pair)
                .map(|((a, b), rows)| json!({"a": a, "b": b, "rows": rows}))
                .collect();
            json!({
                "a": {"agent": name_a},
                "b": {"agent": name_b},
                "judge": judge,
                "pairs": pairs,
                "rows": rows,
                "spread": spread,
            })
        } else {
            json!({
                "a": {"agent": name_a, "dir": dirs[0].0},
                "b": {"agent": name_b, "dir": dirs[0].1},
                "judge": judge,
                "rows": rows,
            })
        };
        write_atomic(path, &(serde_json::to_string_pretty(&doc)? + "\n"))?;
    }
    Ok(())
}
