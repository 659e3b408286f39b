//! `ddn learning-curve`: NSR against the number of training trajectories, from the `ddn
//! eval` folders of policies trained on nested subsets of one trajectory set (`ddn train
//! policy --first N`), all evaluated on the same episodes and seeds.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use ddn_metrics::{ResultsTable, Setting, Summary};
use serde::Serialize;

use crate::args::write_atomic;

/// Short column names of the four settings, in the paper's order.
const SHORT: [&str; 4] = ["SS", "SU", "US", "UU"];

#[derive(clap::Args, Debug)]
pub struct CurveArgs {
    /// One point: the number of training trajectories and the `ddn eval --out` folder of
    /// the policy trained on them, as N=DIR (repeatable; two or more, each N once).
    #[arg(long = "point", value_name = "N=DIR", required = true, value_parser = parse_point)]
    points: Vec<(usize, PathBuf)>,
    /// A reference agent's `ddn eval --out` folder on the same episodes, as NAME=DIR
    /// (repeatable): drawn as a level across the chart and listed in the table.
    #[arg(long = "reference", value_name = "NAME=DIR", value_parser = parse_reference)]
    references: Vec<(String, PathBuf)>,
    /// The folder for learning_curve.png, learning_curve.md and learning_curve.json.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

fn parse_point(s: &str) -> Result<(usize, PathBuf), String> {
    let (n, dir) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: a point is N=DIR, e.g. 500=runs/lc/eval-500"))?;
    let n: usize = n.trim().parse().map_err(|_| {
        format!("`{s}`: `{n}` is not a number of trajectories (a whole number ≥ 1)")
    })?;
    if n == 0 || dir.is_empty() {
        return Err(format!(
            "`{s}`: a point needs N ≥ 1 and a folder, e.g. 500=runs/lc/eval-500"
        ));
    }
    Ok((n, PathBuf::from(dir)))
}

fn parse_reference(s: &str) -> Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((name, dir)) if !name.is_empty() && !dir.is_empty() => {
            Ok((name.to_owned(), PathBuf::from(dir)))
        }
        _ => Err(format!(
            "`{s}`: a reference is NAME=DIR, e.g. random=runs/eval-random"
        )),
    }
}

/// One setting's figures at one point: rates as fractions, with the binomial standard
/// error of the NSR over the episodes judged (seeds pooled).
#[derive(Debug, Serialize)]
struct Cell {
    setting: &'static str,
    episodes: u64,
    nsr: f64,
    nsr_se: f64,
    nspl: f64,
    ssr: f64,
}

#[derive(Debug, Serialize)]
struct Point {
    trajectories: usize,
    eval: PathBuf,
    agent: String,
    settings: Vec<Cell>,
    mean_nsr: f64,
}

#[derive(Debug, Serialize)]
struct Reference {
    name: String,
    eval: PathBuf,
    settings: Vec<Cell>,
    mean_nsr: f64,
}

/// What one eval folder holds: its agent's name, summary and episode lists (bytes).
struct Evaluation {
    agent: String,
    summary: Summary,
    episodes: Vec<u8>,
}

/// The first row of a `ddn eval` folder's results table: its agent and summary.
pub(crate) fn first_row(dir: &Path) -> Result<(String, Summary)> {
    let path = dir.join("results.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {}: a finished `ddn eval --out {}` writes it",
            path.display(),
            dir.display()
        )
    })?;
    let table: ResultsTable = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not a `ddn eval` results table (written by this release's `ddn eval`)",
            path.display()
        )
    })?;
    table
        .rows
        .into_iter()
        .next()
        .with_context(|| format!("{}: the table has no rows", path.display()))
}

fn read_eval(dir: &Path) -> Result<Evaluation> {
    let (agent, summary) = first_row(dir)?;
    let lists = dir.join(ddn_policy::run::EPISODES_FILE);
    let episodes =
        std::fs::read(&lists).with_context(|| format!("cannot read {}", lists.display()))?;
    Ok(Evaluation {
        agent,
        summary,
        episodes,
    })
}

fn cells(summary: &Summary, dir: &Path) -> Result<Vec<Cell>> {
    Setting::ALL
        .iter()
        .map(|&setting| {
            let s = summary.setting(setting).with_context(|| {
                format!(
                    "{}: no episodes of {setting}; a learning curve needs all four settings",
                    dir.join("results.json").display()
                )
            })?;
            let p = s.nsr.mean;
            Ok(Cell {
                setting: setting.name(),
                episodes: s.episodes,
                nsr: p,
                nsr_se: (p * (1.0 - p) / s.episodes.max(1) as f64).sqrt(),
                nspl: s.nspl.mean,
                ssr: s.ssr.mean,
            })
        })
        .collect()
}

fn mean_nsr(cells: &[Cell]) -> f64 {
    cells.iter().map(|c| c.nsr).sum::<f64>() / cells.len() as f64
}

/// The seeds of a summary, for checking that two evaluations ran the same ones.
fn seeds(summary: &Summary) -> Vec<u64> {
    let mut s: Vec<u64> = summary.per_seed.iter().map(|r| r.seed).collect();
    s.sort_unstable();
    s.dedup();
    s
}

pub fn learning_curve(args: CurveArgs) -> Result<()> {
    let mut points = args.points.clone();
    points.sort_by_key(|p| p.0);
    if points.len() < 2 {
        bail!("a learning curve needs two or more --point N=DIR, got one");
    }
    if let Some(w) = points.windows(2).find(|w| w[0].0 == w[1].0) {
        bail!(
            "--point {}: given twice ({} and {}); each number of trajectories once",
            w[0].0,
            w[0].1.display(),
            w[1].1.display()
        );
    }
    // Every point and reference on the same episode lists and seeds as the first point.
    let evals = points
        .iter()
        .map(|(_, dir)| read_eval(dir))
        .collect::<Result<Vec<_>>>()?;
    let first = &evals[0];
    let same = |e: &Evaluation, dir: &Path| -> Result<()> {
        if e.episodes != first.episodes {
            bail!(
                "{} was evaluated on other episode lists than {}: a learning curve compares the same episodes (rerun `ddn eval` with the same --episodes and dataset)",
                dir.display(),
                points[0].1.display()
            );
        }
        if seeds(&e.summary) != seeds(&first.summary) {
            bail!(
                "{} was evaluated with seeds {:?} and {} with {:?}: give every point the same --seeds",
                dir.display(),
                seeds(&e.summary),
                points[0].1.display(),
                seeds(&first.summary)
            );
        }
        Ok(())
    };
    let mut out_points = Vec::new();
    for ((n, dir), e) in points.iter().zip(&evals) {
        same(e, dir)?;
        let settings = cells(&e.summary, dir)?;
        out_points.push(Point {
            trajectories: *n,
            eval: dir.clone(),
            agent: e.agent.clone(),
            mean_nsr: mean_nsr(&settings),
            settings,
        });
    }
    let mut refs = Vec::new();
    for (name, dir) in &args.references {
        let e = read_eval(dir)?;
        same(&e, dir)?;
        let settings = cells(&e.summary, dir)?;
        refs.push(Reference {
            name: name.clone(),
            eval: dir.clone(),
            mean_nsr: mean_nsr(&settings),
            settings,
        });
    }

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let md = markdown(&out_points, &refs);
    write_atomic(
        &args.out.join("learning_curve.json"),
        &serde_json::to_string_pretty(&serde_json::json!({
            "points": out_points,
            "references": refs,
        }))?,
    )?;
    write_atomic(&args.out.join("learning_curve.md"), &md)?;
    let series: Vec<crate::plots::ErrorSeries> = (0..4)
        .map(|s| {
            (
                SHORT[s].to_owned(),
                out_points
                    .iter()
                    .map(|p| {
                        let c = &p.settings[s];
                        (p.trajectories as f64, c.nsr, c.nsr_se)
                    })
                    .collect(),
            )
        })
        .collect();
    let mean: Vec<(f64, f64)> = out_points
        .iter()
        .map(|p| (p.trajectories as f64, p.mean_nsr))
        .collect();
    let levels: Vec<(String, f64)> = refs.iter().map(|r| (r.name.clone(), r.mean_nsr)).collect();
    crate::plots::learning_curve(
        &args.out.join("learning_curve.png"),
        &series,
        &mean,
        &levels,
    )?;
    out_raw!("{md}");
    note!(
        "wrote learning_curve.png, learning_curve.md and learning_curve.json into {}",
        args.out.display()
    );
    Ok(())
}

fn markdown(points: &[Point], refs: &[Reference]) -> String {
    use std::fmt::Write;
    let mut s = String::from(
        "NSR (percent, ± binomial standard error) against the number of training trajectories; every row on the same episodes and seeds.\n\n| trajectories |",
    );
    for h in SHORT {
        let _ = write!(s, " {h} NSR |");
    }
    s.push_str(" mean NSR |\n|---|");
    s.push_str(&"---:|".repeat(5));
    s.push('\n');
    let row = |s: &mut String, label: &str, cells: &[Cell], mean: f64| {
        let _ = write!(s, "| {label} |");
        for c in cells {
            let _ = write!(s, " {:.1} ± {:.1} |", 100.0 * c.nsr, 100.0 * c.nsr_se);
        }
        let _ = writeln!(s, " {:.1} |", 100.0 * mean);
    };
    for p in points {
        row(&mut s, &p.trajectories.to_string(), &p.settings, p.mean_nsr);
    }
    for r in refs {
        row(&mut s, &r.name, &r.settings, r.mean_nsr);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_and_references_parse_or_say_what_is_valid() {
        assert_eq!(
            parse_point("500=runs/a").unwrap(),
            (500, PathBuf::from("runs/a"))
        );
        assert!(parse_point("runs/a").unwrap_err().contains("N=DIR"));
        assert!(
            parse_point("x=runs/a")
                .unwrap_err()
                .contains("not a number")
        );
        assert!(parse_point("0=runs/a").unwrap_err().contains("N ≥ 1"));
        assert_eq!(
            parse_reference("random=r").unwrap(),
            ("random".to_owned(), PathBuf::from("r"))
        );
        assert!(parse_reference("=r").unwrap_err().contains("NAME=DIR"));
    }
}
