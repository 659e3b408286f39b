//! The `ddn` command line: one binary for every step of the DDN pipeline.
//!
//! Exit codes: 0 on success, 1 when the command fails (the error and its causes are printed
//! as one sentence each), 2 on a usage error.

/// `eprintln!` that keeps `ddn run`'s progress display whole ([`args::emit`]).
macro_rules! note {
    ($($t:tt)*) => { $crate::args::emit(true, format_args!($($t)*), true) };
}
/// `println!` that keeps `ddn run`'s progress display whole ([`args::emit`]).
macro_rules! out {
    ($($t:tt)*) => { $crate::args::emit(false, format_args!($($t)*), true) };
}
/// `print!` that keeps `ddn run`'s progress display whole ([`args::emit`]).
macro_rules! out_raw {
    ($($t:tt)*) => { $crate::args::emit(false, format_args!($($t)*), false) };
}

mod args;
mod compare_cmd;
mod curve_cmd;
mod dataset_cmd;
mod eval_cmd;
mod grounding_cmd;
mod images;
mod merge_cmd;
mod models_cmd;
mod perception_cmd;
mod plots;
mod policy_cmd;
mod run_cmd;
mod sim_cmd;
mod text_model;
mod train_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Demand-driven navigation (DDN) on one CPU: datasets, simulation, training, evaluation.
///
/// Start with `ddn dataset stats` to see the bundled dataset, or
/// `ddn dataset validate --official DIR` to check a copy of the official DDN files.
#[derive(Debug, Parser)]
#[command(name = "ddn", version, propagate_version = true, max_term_width = 100)]
pub(crate) struct Cli {
    /// Log more (-v: debug, -vv: trace); `RUST_LOG` overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Debug, Subcommand)]
pub(crate) enum Command {
    /// The whole experiment in one resumable command: collect, attribute, perception,
    /// features, the policy rows, grounding, the evaluation of every row and a report
    /// (DIR/report.md). Settings: a preset, a TOML file (--config) and --set TABLE.KEY=VALUE;
    /// each stage has its own folder and is skipped when its settings and inputs are
    /// unchanged.
    Run(run_cmd::RunArgs),
    /// Inspect, validate and export demand datasets (bundled or official).
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
    /// Generate, load and render houses with the embedded simulator.
    #[command(subcommand)]
    Sim(sim_cmd::SimCommand),
    /// Evaluate an agent on the four settings' fixed episode lists and print the paper's
    /// table (NSR, NSPL, SSR as mean(std) over seeds). Rerunning with the same --out resumes.
    Eval(eval_cmd::EvalArgs),
    /// Collect A* expert trajectories for imitation learning.
    Collect(eval_cmd::CollectArgs),
    /// Fetch the pretrained weights ddn uses (the text encoder), checksums verified.
    #[command(subcommand)]
    Models(models_cmd::ModelsCommand),
    /// Join the finished shards of `ddn eval|collect --shard I/N --out DIR` into DIR: the
    /// records, table or trajectories one unsharded run writes, byte for byte.
    Merge(merge_cmd::MergeArgs),
    /// The closed-loop NSR of a trained policy on validation-house episodes, for each way of
    /// acting (greedy, sampled, sampled moves): for choosing how the agent acts.
    Validate(policy_cmd::ValidateArgs),
    /// NSR against the number of training trajectories: a chart and a table from the `ddn
    /// eval` folders of policies trained on nested subsets (`ddn train policy --first N`).
    LearningCurve(curve_cmd::CurveArgs),
    /// Two `ddn eval` folders that ran the same episodes, compared episode by episode: per
    /// setting and over all settings, B − A with a 95% interval, the episodes only one
    /// agent solved, and the exact McNemar p-value; further pairs of folders (other seeds
    /// of the same two recipes) are pooled, and spread over pairs with a t interval.
    Compare(compare_cmd::CompareArgs),
    /// Train a stage of DDN (attribute module, perception, policy, grounding selector) in a
    /// resumable run folder.
    #[command(subcommand)]
    Train(train_cmd::TrainCommand),
}

fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

fn main() -> ExitCode {
    pin_thread_counts();
    keep_freed_memory();
    // clap exits with 2 on usage errors and 0 for --help / --version.
    let cli = Cli::parse();
    init_logging(cli.verbose);
    match dispatch(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", shorten_line(&e.to_string()));
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {}", shorten_line(&cause.to_string()));
            }
            ExitCode::FAILURE
        }
    }
}

/// glibc's allocator hands buffers above 128 KiB to the kernel as fresh mappings and
/// returns them when freed, so each frame's activations (the front end's patch matrices,
/// a batch's feature maps) were mapped and zeroed page by page again on every frame. With
/// the mapping threshold at 64 MiB and the trim threshold at 256 MiB the freed buffers are
/// reused instead: in the front end's bench (run with the same settings through
/// `GLIBC_TUNABLES`) one 300 × 300 frame on one core took 1.63–2.04 ms against 2.40–2.60
/// ms. Memory is kept for reuse rather than returned, which no stage's peak exceeds. Other
/// C libraries are left as they are.
#[allow(unsafe_code)]
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only sets the allocator's parameters; called first in `main`,
    // before any other thread allocates.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

/// Fixes the thread counts once, before any thread exists. candle's CPU matrix product
/// asks on every call how many threads to use, and with `RAYON_NUM_THREADS` unset it counts
/// the physical cores afresh, reading and parsing `/proc/cpuinfo` (4,225 reads in two
/// seconds of the front end's batch bench; a 300 × 300 frame on two threads 3.50 → 3.11 ms
/// with the variable set). Setting the variable to the count candle would choose makes that
/// a lookup and changes no count: rayon's global pool is built here with its own default,
/// every logical core, which the variable would otherwise override. A variable the user
/// set is left alone.
#[allow(unsafe_code)]
fn pin_thread_counts() {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return;
    }
    let candle = candle_core::utils::get_num_threads();
    let logical = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    // SAFETY: called first in `main`, so no other thread exists that could read the
    // environment while it changes (the reason `set_var` is unsafe).
    unsafe { std::env::set_var("RAYON_NUM_THREADS", candle.to_string()) };
    // Nothing has used rayon yet, so this cannot fail; if it did, the pool would take the
    // variable's count, which is candle's.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(logical)
        .build_global();
}

/// Runs one command (`ddn run` runs its stages through this too).
pub(crate) fn dispatch(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Run(args) => run_cmd::run(args),
        Command::Dataset(cmd) => dataset_cmd::run(cmd),
        Command::Sim(cmd) => sim_cmd::run(cmd),
        Command::Eval(args) => eval_cmd::eval(args),
        Command::Collect(args) => eval_cmd::collect(args),
        Command::Merge(args) => merge_cmd::merge(args),
        Command::Models(cmd) => models_cmd::run(cmd),
        Command::Validate(args) => policy_cmd::validate(args),
        Command::LearningCurve(args) => curve_cmd::learning_curve(args),
        Command::Compare(args) => compare_cmd::compare(args),
        Command::Train(cmd) => train_cmd::run(cmd),
    }
}

/// A message line cut in the middle when it is long (a 1 MB demand quoted in an error), so
/// both its start and the end that says what would be valid stay readable.
pub fn shorten_line(line: &str) -> String {
    const HEAD: usize = 400;
    const TAIL: usize = 200;
    let n = line.chars().count();
    if n <= HEAD + TAIL + 40 {
        return line.to_owned();
    }
    let head: String = line.chars().take(HEAD).collect();
    let tail: String = line.chars().skip(n - TAIL).collect();
    format!(
        "{head} … ({} characters left out) … {tail}",
        n - HEAD - TAIL
    )
}
