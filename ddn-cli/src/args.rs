//! What every command shares: the dataset flag (one convention: `--official DIR`, else the
//! bundled dataset), progress bars, atomic writes and the run-folder holder string.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result};
use clap::Args;
use ddn_dataset::{Dataset, Quirk};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// Which dataset the instructions come from.
#[derive(Clone, Debug, Args)]
pub struct DatasetArg {
    /// A folder in the official DDN layout (e.g. ../shared/ddn-official-dataset); without it
    /// the bundled dataset compiled into ddn is used.
    #[arg(long, value_name = "DIR")]
    pub official: Option<PathBuf>,
}

/// A loaded dataset with what its loader noticed.
pub struct Loaded {
    pub dataset: Dataset,
    pub quirks: Vec<Quirk>,
    /// Pairs as listed in the files, repeats included (official data only).
    pub listed_pairs: Option<usize>,
}

impl DatasetArg {
    /// The dataset, its quirks and (official data) the pair count as listed.
    pub fn load_report(&self) -> Result<Loaded> {
        match &self.official {
            Some(dir) => {
                let (dataset, report) = ddn_dataset::official::load(dir).with_context(|| {
                    format!("cannot load the official dataset in {}", dir.display())
                })?;
                tracing::debug!(files = report.files.len(), "official dataset loaded");
                Ok(Loaded {
                    dataset,
                    quirks: report.quirks,
                    listed_pairs: Some(report.listed_pairs),
                })
            }
            None => {
                let dataset = ddn_dataset::bundled().context("the bundled dataset is invalid")?;
                let quirks = dataset.quirks();
                Ok(Loaded {
                    dataset,
                    quirks,
                    listed_pairs: None,
                })
            }
        }
    }

    /// The dataset.
    pub fn load(&self) -> Result<Dataset> {
        Ok(self.load_report()?.dataset)
    }

    /// How a run folder's identity names the dataset: `bundled` or `official:DIR`.
    pub fn describe(&self) -> String {
        self.official.as_ref().map_or_else(
            || "bundled".to_owned(),
            |d| format!("official:{}", d.display()),
        )
    }
}

/// How progress is shown (set once, by `ddn run`; every other command draws bars).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Display {
    /// Progress bars under one display (the run's bar on top).
    Bars,
    /// No bars: the run prints one line per stage event.
    Plain,
    /// No bars and no stage lines.
    Quiet,
}

static DISPLAY: OnceLock<(Display, MultiProgress)> = OnceLock::new();

/// Sets how progress is shown for the rest of the process; returns the display every bar
/// joins (`None` when bars are off). The first call wins.
pub fn set_display(d: Display) -> Option<&'static MultiProgress> {
    let (d, m) = DISPLAY.get_or_init(|| (d, MultiProgress::new()));
    (*d == Display::Bars).then_some(m)
}

/// Writes `text` to stderr (else stdout), with a newline when `newline`. While `ddn run`
/// draws its bars, they are cleared first and drawn again after, so a line printed by a
/// stage neither tears them nor leaves a stale copy behind. Use it through the `note!`,
/// `out!` and `out_raw!` macros.
pub fn emit(stderr: bool, text: std::fmt::Arguments<'_>, newline: bool) {
    let write = || match (stderr, newline) {
        (true, true) => eprintln!("{text}"),
        (true, false) => eprint!("{text}"),
        (false, true) => println!("{text}"),
        (false, false) => print!("{text}"),
    };
    match DISPLAY.get() {
        Some((Display::Bars, m)) => m.suspend(write),
        _ => write(),
    }
}

/// A line to stderr above the bar `pb` of a command's own: through the run's display while
/// `ddn run` draws one (which holds `pb`), else with `pb` alone cleared and redrawn.
pub fn note_above(pb: &ProgressBar, text: std::fmt::Arguments<'_>) {
    match DISPLAY.get() {
        Some((Display::Bars, m)) => m.suspend(|| eprintln!("{text}")),
        _ => pb.suspend(|| eprintln!("{text}")),
    }
}

/// A progress bar of `len` steps labelled `what`.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = match DISPLAY.get() {
        None => ProgressBar::new(len),
        Some((Display::Bars, m)) => m.add(ProgressBar::new(len)),
        Some(_) => ProgressBar::hidden(),
    };
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .map(|s| s.progress_chars("=> "))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_message(what.to_owned());
    pb
}

/// Writes `text` to `path` atomically (see `ddn_dataset::io::write_atomic`).
pub fn write_atomic(path: &Path, text: &str) -> Result<()> {
    ddn_dataset::io::write_atomic(path, text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The command line, for run-folder locks: a second process is told who holds the folder.
pub fn holder() -> String {
    let args: Vec<String> = std::env::args().collect();
    let mut line = args.join(" ");
    if let Some(first) = args.first() {
        let name = Path::new(first)
            .file_name()
            .map_or_else(|| first.clone(), |n| n.to_string_lossy().into_owned());
        line = std::iter::once(name)
            .chain(args[1..].iter().cloned())
            .collect::<Vec<_>>()
            .join(" ");
    }
    line
}
