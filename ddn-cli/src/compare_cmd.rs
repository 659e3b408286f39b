//! `ddn compare A B`: two `ddn eval` folders that ran the same episodes, compared episode
//! by episode (`ddn_metrics::paired`): per setting and over all settings, each agent's
//! rates, B − A with a 95% interval, the episodes only one of them solved and the exact
//! McNemar p-value. Read-only.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use ddn_metrics::paired::{compare_records, to_markdown};
use ddn_metrics::{EpisodeRecord, Judge};
use serde_json::json;

use crate::args::write_atomic;

#[derive(clap::Args, Debug)]
pub struct CompareArgs {
    /// The `ddn eval --out` folder of agent A (the reference: differences are B − A).
    #[arg(value_name = "A")]
    a: PathBuf,
    /// The `ddn eval --out` folder of agent B, on the same episode lists and seeds.
    #[arg(value_name = "B")]
    b: PathBuf,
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
    let (name_a, judge_a, a) = read(&args.a)?;
    let (name_b, judge_b, b) = read(&args.b)?;
    if judge_a != judge_b {
        bail!(
            "{} and {} were judged by other rules ({judge_a:?} against {judge_b:?}): compare runs of the same judge",
            args.a.display(),
            args.b.display()
        );
    }
    let (name_a, name_b) = if name_a == name_b {
        (format!("{name_a} (A)"), format!("{name_b} (B)"))
    } else {
        (name_a, name_b)
    };
    let rows = compare_records(&a, &b, judge_a).with_context(|| {
        format!(
            "cannot compare {} with {}",
            args.a.display(),
            args.b.display()
        )
    })?;
    println!(
        "A = {name_a} ({}), B = {name_b} ({}): {} episodes paired; percent; differences are B − A",
        args.a.display(),
        args.b.display(),
        a.len()
    );
    print!("{}", to_markdown(&rows, &name_a, &name_b));
    if let Some(path) = &args.json {
        let doc = json!({
            "a": {"agent": name_a, "dir": args.a},
            "b": {"agent": name_b, "dir": args.b},
            "judge": judge_a,
            "rows": rows,
        });
        write_atomic(path, &(serde_json::to_string_pretty(&doc)? + "\n"))?;
    }
    Ok(())
}
