//! `ddn dataset …`: statistics, validation and export.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use ddn_dataset::{DatasetStats, Quirk};

use crate::args::DatasetArg;

#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Print counts and histograms (the paper's supplementary statistics); optionally draw
    /// them as PNG charts.
    Stats {
        #[command(flatten)]
        source: DatasetArg,
        /// Write the histograms as PNG charts into this folder.
        #[arg(long, value_name = "DIR")]
        plots: Option<PathBuf>,
        /// Also write the statistics as JSON to this file.
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
    },
    /// Check a dataset: hard errors fail with exit code 1, quirks are listed as warnings.
    Validate {
        #[command(flatten)]
        source: DatasetArg,
    },
    /// Write a dataset in the official DDN file layout (instruction.json, answer.json,
    /// the split files, LGO_all.json) so other tools can read it.
    Export {
        #[command(flatten)]
        source: DatasetArg,
        /// The folder to write (created if needed; each file is written atomically).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Replace dataset files that already exist in --out (without it, existing files
        /// are an error that lists them).
        #[arg(long)]
        force: bool,
    },
}

fn print_quirks(quirks: &[Quirk]) {
    if quirks.is_empty() {
        out!("no warnings");
        return;
    }
    out!("{} warnings:", quirks.len());
    // Overlaps come by the hundred in the official data; show a sample of each kind.
    let mut shown_per_kind = std::collections::HashMap::<&str, usize>::new();
    for q in quirks {
        let kind = match q {
            Quirk::DuplicateObject { .. } => "duplicate object",
            Quirk::EmptyLg { .. } => "empty LG",
            Quirk::DuplicateLgName { .. } => "duplicate LG name",
            Quirk::LgWithoutWg { .. } => "LG without WG",
            Quirk::WgWithoutLg { .. } => "WG without LG",
            Quirk::LgTrimmed { .. } => "trimmed LG",
            Quirk::SplitOverlap { .. } => "split overlap",
            Quirk::Unassigned { .. } => "in no split",
            _ => "other",
        };
        let n = shown_per_kind.entry(kind).or_insert(0);
        *n += 1;
        if *n <= 5 {
            out!("  warning: {q}");
        } else if *n == 6 {
            let total = quirks
                .iter()
                .filter(|x| std::mem::discriminant(*x) == std::mem::discriminant(q))
                .count();
            out!("  warning: … {} more of kind \"{kind}\"", total - 5);
        }
    }
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Stats {
            source,
            plots,
            json,
        } => {
            let loaded = source.load_report()?;
            let stats = DatasetStats::of(&loaded.dataset);
            out_raw!("{stats}");
            if let Some(listed) = loaded.listed_pairs {
                out!(
                    "  pairs as listed:         {listed} ({} repeated within a list)",
                    listed - stats.pairs
                );
            }
            print_quirks(&loaded.quirks);
            if let Some(dir) = plots {
                let written = write_plots(&stats, &dir)?;
                for p in written {
                    out!("wrote {}", p.display());
                }
            }
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&stats)?;
                ddn_dataset::io::write_atomic(&path, text.as_bytes())?;
                out!("wrote {}", path.display());
            }
            Ok(())
        }
        DatasetCommand::Validate { source } => {
            let loaded = source.load_report()?;
            let d = &loaded.dataset;
            out!(
                "{}: valid ({} instructions, {} pairs)",
                d.name(),
                d.demands().len(),
                d.num_pairs()
            );
            print_quirks(&loaded.quirks);
            Ok(())
        }
        DatasetCommand::Export { source, out, force } => {
            let existing: Vec<&str> = ddn_dataset::official::file_names()
                .into_iter()
                .filter(|f| out.join(f).exists())
                .collect();
            if !existing.is_empty() && !force {
                bail!(
                    "{} already holds dataset files that export would replace: {}; pass --force to replace them, or choose another --out",
                    out.display(),
                    existing.join(", ")
                );
            }
            let loaded = source.load_report()?;
            let files = ddn_dataset::official::export(&loaded.dataset, &out)
                .with_context(|| format!("cannot export to {}", out.display()))?;
            out!(
                "exported {} ({} instructions) to {} in {} files",
                loaded.dataset.name(),
                loaded.dataset.demands().len(),
                out.display(),
                files.len()
            );
            Ok(())
        }
    }
}

fn write_plots(stats: &DatasetStats, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let hist = |h: &std::collections::BTreeMap<usize, usize>| -> Vec<(String, f64)> {
        h.iter().map(|(k, v)| (k.to_string(), *v as f64)).collect()
    };
    let name = &stats.name;
    // (file, title, category axis, bars)
    type Chart<'a> = (&'a str, String, &'a str, Vec<(String, f64)>);
    let charts: [Chart<'_>; 4] = [
        (
            "types_per_instruction.png",
            format!("{name}: satisfying object types per instruction"),
            "object types",
            hist(&stats.types_per_instruction),
        ),
        (
            "words_per_instruction.png",
            format!("{name}: words per instruction"),
            "words",
            hist(&stats.words_per_instruction),
        ),
        (
            "instructions_per_type.png",
            format!("{name}: instructions each object type satisfies"),
            "object type",
            stats
                .instructions_per_type
                .iter()
                .map(|(t, c)| (t.as_str().to_owned(), *c as f64))
                .collect(),
        ),
        (
            "top_words.png",
            format!("{name}: most frequent words"),
            "word",
            stats
                .top_words
                .iter()
                .map(|(w, c)| (w.clone(), *c as f64))
                .collect(),
        ),
    ];
    let mut written = Vec::new();
    for (file, title, x, bars) in charts {
        let path = dir.join(file);
        crate::plots::bar_chart(&path, &title, x, "instructions", &bars)?;
        written.push(path);
    }
    Ok(written)
}
