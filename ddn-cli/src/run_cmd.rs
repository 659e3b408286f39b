//! `ddn run`: the whole experiment as one resumable command.
//!
//! A run is a list of stages, each one `ddn` subcommand with its own folder under the run
//! folder (collect, attribute, perception, features, a policy run per row, grounding, an
//! evaluation per row) and then the report. The settings come from a preset (TOML, compiled
//! in), a config file and `--set table.key=value`, in that order; the keys of a stage's table
//! are the flags of its command, so every value is checked by that command's own parser
//! before anything runs. Each stage records in `STAGE/stage.json` its command line, its
//! fingerprint (the command line, the fingerprints of the stages it reads and the ddn
//! version) and whether it finished:
//!
//! - finished with the same fingerprint: skipped;
//! - started with the same fingerprint (a killed run): the command runs again and resumes
//!   from its own checkpoints;
//! - another fingerprint (a setting of it or of a stage it reads changed): it runs again;
//!   where its folder holds work of other settings that the command would refuse, the folder
//!   is cleared first.
//!
//! So a changed setting reruns exactly the stages downstream of it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, ValueEnum};
use ddn_dataset::hash::{FNV_OFFSET, fnv64_words};
use ddn_dataset::io::DirLock;
use ddn_metrics::ResultsTable;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use toml::{Table, Value};

use crate::args::{Display, holder, write_atomic};

/// The quick preset: every key of every stage.
pub const QUICK: &str = include_str!("../presets/quick.toml");
/// The paper preset: what it changes of the quick one.
pub const PAPER: &str = include_str!("../presets/paper.toml");
/// A stage's record in its folder.
pub const STAGE_FILE: &str = "stage.json";
/// The resolved config, in the run folder.
pub const CONFIG_FILE: &str = "config.toml";
/// What stands for the run folder in the command lines that are fingerprinted.
const RUN_PLACEHOLDER: &str = "$RUN";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// The smallest sizes that still train every stage (bundled dataset, 25 episodes per
    /// setting, one seed).
    Quick,
    /// The paper's experiment: 500 episodes per setting, 3 seeds, the ablation rows, DAgger.
    Paper,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The preset the settings start from.
    #[arg(long, value_enum, default_value_t = PresetArg::Quick)]
    preset: PresetArg,
    /// The run folder (required unless --print-config). Rerunning resumes; a changed setting
    /// reruns the stages downstream of it.
    #[arg(long, value_name = "DIR", required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// A TOML file of settings over the preset (same tables and keys as --print-config).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// One setting, TABLE.KEY=VALUE (a TOML value; a bare word is a string), over the preset
    /// and the config file; repeatable.
    #[arg(long = "set", value_name = "TABLE.KEY=VALUE")]
    sets: Vec<String>,
    /// Print the resolved config (TOML) and exit.
    #[arg(long)]
    print_config: bool,
    /// Print the stages, their command lines and whether each would run, and exit.
    #[arg(long)]
    dry_run: bool,
    /// No progress display: only each stage's summary and the final table.
    #[arg(long, conflicts_with = "plain")]
    quiet: bool,
    /// A plain log instead of progress bars (one line per stage event, with times), for CI
    /// and cluster logs.
    #[arg(long)]
    plain: bool,
}

/// Where a setting's value came from, for error messages.
#[derive(Debug, Clone)]
struct Origin(String);

/// The keys whose lists hold whole numbers (every other list holds strings).
const INTEGER_LISTS: [&str; 1] = ["curve.trajectories"];

/// The resolved settings: the preset, then the file, then `--set`.
#[derive(Debug, Clone)]
pub struct Config {
    table: Table,
    origins: BTreeMap<String, Origin>,
}

fn line_of(text: &str, table: &str, key: &str) -> Option<usize> {
    let mut current = String::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if let Some(h) = t.strip_prefix('[').and_then(|r| r.split(']').next()) {
            current = h.trim().to_owned();
            continue;
        }
        let matches_key = t
            .strip_prefix(key)
            .is_some_and(|r| r.trim_start().starts_with('='));
        if matches_key && (current == table || table.is_empty()) {
            return Some(i + 1);
        }
    }
    None
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a number",
        Value::Boolean(_) => "true or false",
        Value::Datetime(_) => "a date",
        Value::Array(_) => "a list",
        Value::Table(_) => "a table",
    }
}

impl Config {
    /// The preset's settings.
    pub fn preset(preset: PresetArg) -> Result<Config> {
        let mut c = Config {
            table: toml::from_str(QUICK).context("the quick preset does not parse")?,
            origins: BTreeMap::new(),
        };
        if preset == PresetArg::Paper {
            let over: Table = toml::from_str(PAPER).context("the paper preset does not parse")?;
            c.overlay(&over, &|_, _| "preset paper".to_owned())?;
        }
        Ok(c)
    }

    /// The valid keys of `table`, for messages.
    fn keys_of(&self, table: &str) -> String {
        self.table
            .get(table)
            .and_then(Value::as_table)
            .map(|t| t.keys().cloned().collect::<Vec<_>>().join(", "))
            .unwrap_or_default()
    }

    fn tables(&self) -> String {
        self.table.keys().cloned().collect::<Vec<_>>().join(", ")
    }

    /// Sets `table.key` to `value` (a key of the preset, of the preset's type).
    fn set(&mut self, table: &str, key: &str, value: Value, origin: String) -> Result<()> {
        let tables = self.tables();
        let keys = self.keys_of(table);
        let Some(t) = self.table.get_mut(table).and_then(Value::as_table_mut) else {
            bail!("{origin}: unknown table [{table}]; the tables are {tables}");
        };
        let Some(old) = t.get(key) else {
            bail!("{origin}: unknown key {table}.{key}; the keys of [{table}] are {keys}");
        };
        let value = match (old, value) {
            (Value::Float(_), Value::Integer(i)) => Value::Float(i as f64),
            (old, v) if std::mem::discriminant(old) == std::mem::discriminant(&v) => v,
            (old, v) => bail!(
                "{origin}: {table}.{key} = {v} is {}, it must be {} (the preset has {old})",
                kind(&v),
                kind(old)
            ),
        };
        if let Value::Array(items) = &value {
            let numbers = INTEGER_LISTS.contains(&format!("{table}.{key}").as_str());
            if numbers {
                if let Some(bad) = items.iter().find(|v| v.as_integer().is_none_or(|i| i < 1)) {
                    bail!("{origin}: {table}.{key} lists {bad}, which is not a whole number ≥ 1");
                }
            } else if let Some(bad) = items.iter().find(|v| !v.is_str()) {
                bail!("{origin}: {table}.{key} lists {bad}, which is not a string");
            }
        }
        t.insert(key.to_owned(), value);
        self.origins
            .insert(format!("{table}.{key}"), Origin(origin));
        Ok(())
    }

    fn overlay(&mut self, over: &Table, origin: &dyn Fn(&str, &str) -> String) -> Result<()> {
        for (table, v) in over {
            let Some(t) = v.as_table() else {
                bail!(
                    "{}: {table} = {v} is not a table; settings go in tables ({})",
                    origin("", table),
                    self.tables()
                );
            };
            for (key, value) in t {
                self.set(table, key, value.clone(), origin(table, key))?;
            }
        }
        Ok(())
    }

    /// Applies a TOML file: every table and key must be the preset's.
    pub fn apply_file(&mut self, path: &Path) -> Result<()> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the config file {}", path.display()))?;
        let over: Table = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: not a TOML config: {e}", path.display()))?;
        self.overlay(&over, &|table, key| match line_of(&text, table, key) {
            Some(l) => format!("{}:{l}", path.display()),
            None => path.display().to_string(),
        })
    }

    /// Applies one `TABLE.KEY=VALUE`.
    pub fn apply_set(&mut self, s: &str) -> Result<()> {
        let origin = format!("--set {s}");
        let Some((path, raw)) = s.split_once('=') else {
            bail!("{origin}: not TABLE.KEY=VALUE (e.g. policy.epochs=8)");
        };
        let Some((table, key)) = path.trim().split_once('.') else {
            bail!(
                "{origin}: {path:?} is not TABLE.KEY; the tables are {}",
                self.tables()
            );
        };
        let raw = raw.trim();
        let value = toml::from_str::<Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| Value::String(raw.to_owned()));
        self.set(table.trim(), key.trim(), value, origin)
    }

    fn get(&self, table: &str, key: &str) -> Result<&Value> {
        self.table
            .get(table)
            .and_then(|t| t.get(key))
            .with_context(|| format!("the config has no {table}.{key}"))
    }

    fn str_of(&self, table: &str, key: &str) -> Result<String> {
        Ok(match self.get(table, key)? {
            Value::String(s) => s.clone(),
            v => v.to_string(),
        })
    }

    fn int(&self, table: &str, key: &str) -> Result<i64> {
        self.get(table, key)?
            .as_integer()
            .with_context(|| format!("{table}.{key} is not an integer"))
    }

    fn int_list(&self, table: &str, key: &str) -> Result<Vec<i64>> {
        Ok(self
            .get(table, key)?
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_integer).collect())
            .unwrap_or_default())
    }

    fn list(&self, table: &str, key: &str) -> Result<Vec<String>> {
        Ok(self
            .get(table, key)?
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|v| v.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default())
    }

    /// The flags of a stage table: `key = v` is `--key v` (underscores as dashes), in the
    /// table's order, leaving out `skip`.
    fn flags(&self, table: &str, skip: &[&str]) -> Result<Vec<String>> {
        let t = self
            .table
            .get(table)
            .and_then(Value::as_table)
            .with_context(|| format!("the config has no [{table}]"))?;
        let mut out = Vec::new();
        for (k, v) in t {
            if skip.contains(&k.as_str()) {
                continue;
            }
            let flag = format!("--{}", k.replace('_', "-"));
            match v {
                // A switch: named when on, absent when off (so a key that is off leaves the
                // command line, and the stage's fingerprint, as they were without it).
                Value::Boolean(true) => out.push(flag),
                Value::Boolean(false) => {}
                Value::String(s) => out.extend([flag, s.clone()]),
                v => out.extend([flag, v.to_string()]),
            }
        }
        Ok(out)
    }

    fn origin(&self, key: &str) -> String {
        self.origins
            .get(key)
            .map_or_else(|| "the preset".to_owned(), |o| o.0.clone())
    }

    /// The resolved settings as TOML.
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string(&self.table)?)
    }
}

/// One stage: a `ddn` command line with its folder and the stages it reads.
#[derive(Debug, Clone)]
struct Stage {
    /// Its folder under the run folder, and its name (`policy/ddn`).
    name: String,
    /// The config table whose keys are its flags (for errors).
    table: &'static str,
    /// The command line after `ddn`.
    argv: Vec<String>,
    /// The stages it reads.
    after: Vec<String>,
    /// Whether a changed fingerprint clears its folder first (the command would refuse, or
    /// keep state of other settings).
    clear_on_change: bool,
}

/// What `STAGE/stage.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StageRecord {
    stage: String,
    command: String,
    fingerprint: String,
    inputs: BTreeMap<String, String>,
    finished: bool,
    seconds: Option<f64>,
    peak_rss_mb: Option<f64>,
}

/// Every stage of a run in `dir`, in order.
fn stages(cfg: &Config, dir: &Path) -> Result<Vec<Stage>> {
    let p = |name: &str| dir.join(name).display().to_string();
    let dataset = cfg.str_of("run", "dataset")?;
    let int = |t: &str, k: &str| -> Result<String> { Ok(cfg.int(t, k)?.to_string()) };
    // The run-wide flags a command takes.
    let common = |model: bool, seed: bool, size: bool| -> Result<Vec<String>> {
        let mut v = Vec::new();
        if size {
            v.extend(["--size".to_owned(), int("run", "size")?]);
        }
        if model {
            v.extend(["--model".to_owned(), cfg.str_of("run", "model")?]);
        }
        if seed {
            v.extend(["--seed".to_owned(), int("run", "seed")?]);
        }
        if !dataset.is_empty() {
            v.extend(["--official".to_owned(), dataset.clone()]);
        }
        Ok(v)
    };
    // `head --out DIR/name`, the stages it reads as `--flag DIR/stage`, then `rest`.
    let line = |head: &[&str], name: &str, reads: &[(&str, &str)], rest: Vec<String>| {
        let mut v: Vec<String> = head.iter().map(|a| (*a).to_owned()).collect();
        v.extend(["--out".to_owned(), p(name)]);
        for (flag, stage) in reads {
            v.extend([(*flag).to_owned(), p(stage)]);
        }
        v.extend(rest);
        v
    };
    let stage =
        |name: &str, table: &'static str, argv: Vec<String>, after: &[&str], clear: bool| Stage {
            name: name.to_owned(),
            table,
            argv,
            after: after.iter().map(|a| (*a).to_owned()).collect(),
            clear_on_change: clear,
        };
    let join = |a: Vec<String>, b: Vec<String>| a.into_iter().chain(b).collect::<Vec<_>>();
    let mut out = Vec::new();

    out.push(stage(
        "collect",
        "collect",
        line(
            &["collect", "--split", "train"],
            "collect",
            &[],
            join(cfg.flags("collect", &[])?, common(false, true, true)?),
        ),
        &[],
        true,
    ));
    out.push(stage(
        "attribute",
        "attribute",
        line(
            &["train", "attribute"],
            "attribute",
            &[],
            join(cfg.flags("attribute", &[])?, common(true, true, false)?),
        ),
        &[],
        true,
    ));
    // The attribute run only feeds the transfer measurement: the command reuses its trained
    // front end when only that changed.
    out.push(stage(
        "perception",
        "perception",
        line(
            &["train", "perception"],
            "perception",
            &[("--attribute", "attribute")],
            join(cfg.flags("perception", &[])?, common(true, true, true)?),
        ),
        &["attribute"],
        false,
    ));
    let inputs = [
        ("--trajectories", "collect"),
        ("--attribute", "attribute"),
        ("--perception", "perception"),
        ("--features", "features/store"),
    ];
    let reads_inputs = ["collect", "attribute", "perception", "features"];
    // The feature stores are named by their inputs: a changed input adds a store.
    out.push(stage(
        "features",
        "features",
        line(
            &["train", "policy", "--features-only"],
            "features",
            &inputs,
            join(cfg.flags("features", &[])?, common(true, true, true)?),
        ),
        &reads_inputs[..3],
        false,
    ));

    let mut rows: Vec<(String, &'static str, Vec<String>)> =
        vec![("ddn".to_owned(), "policy", vec![])];
    for a in cfg.list("policy", "ablations")? {
        // The perception bound is a row of its own, not an ablation of the model.
        let flags = if a == "segmentation-boxes" {
            vec!["--boxes".to_owned(), "segmentation".to_owned()]
        } else {
            vec!["--ablation".to_owned(), a.clone()]
        };
        rows.push((a, "policy", flags));
    }
    let rounds = cfg.int("dagger", "rounds")?;
    if rounds > 0 {
        let extra = vec![
            "--dagger".to_owned(),
            rounds.to_string(),
            "--dagger-episodes".to_owned(),
            int("dagger", "episodes")?,
            "--dagger-epochs".to_owned(),
            int("dagger", "epochs")?,
        ];
        rows.push(("ddn-dagger".to_owned(), "dagger", extra));
    }
    for (row, table, extra) in &rows {
        let name = format!("policy/{row}");
        let mut rest = cfg.flags("policy", &["ablations"])?;
        rest.extend([
            "--val-trajectories".to_owned(),
            int("features", "val_trajectories")?,
        ]);
        rest.extend(extra.iter().cloned());
        rest.extend(common(true, true, true)?);
        out.push(stage(
            &name,
            table,
            line(&["train", "policy"], &name, &inputs, rest),
            &reads_inputs,
            false,
        ));
    }

    // The learning curve's points: the method on the first N collected trajectories.
    let total = cfg.int("collect", "episodes")?;
    let mut points = cfg.int_list("curve", "trajectories")?;
    points.sort_unstable();
    if let Some(w) = points.windows(2).find(|w| w[0] == w[1]) {
        bail!(
            "config: curve.trajectories (from {}) lists {} twice; each point once",
            cfg.origin("curve.trajectories"),
            w[0]
        );
    }
    if let Some(n) = points.iter().find(|&&n| n >= total) {
        bail!(
            "config: curve.trajectories (from {}) lists {n}, and each point must be below collect.episodes ({total}): the ddn row is the curve's last point",
            cfg.origin("curve.trajectories")
        );
    }
    let equal_steps = match cfg.get("curve", "equal_steps")? {
        Value::Boolean(b) => *b,
        v => bail!("config: curve.equal_steps = {v} must be true or false"),
    };
    for &n in &points {
        let name = format!("curve/policy-{n}");
        // Equal steps: every point takes the ddn row's optimiser steps (its epochs and
        // validation spacing scaled by the data), so only the data's size differs.
        let scale = |k: &str| -> Result<String> {
            let v = cfg.int("policy", k)?;
            Ok(if equal_steps {
                ((v * total + n - 1) / n).to_string()
            } else {
                v.to_string()
            })
        };
        let mut rest = cfg.flags("policy", &["ablations", "epochs", "eval_every"])?;
        rest.extend([
            "--epochs".to_owned(),
            scale("epochs")?,
            "--eval-every".to_owned(),
            scale("eval_every")?,
            "--first".to_owned(),
            n.to_string(),
            "--val-trajectories".to_owned(),
            int("features", "val_trajectories")?,
        ]);
        rest.extend(common(true, true, true)?);
        out.push(stage(
            &name,
            "policy",
            line(&["train", "policy"], &name, &inputs, rest),
            &reads_inputs,
            false,
        ));
    }

    out.push(stage(
        "grounding",
        "grounding",
        line(
            &["train", "grounding"],
            "grounding",
            &[
                ("--attribute", "attribute"),
                ("--perception", "perception"),
                ("--policy", "policy/ddn"),
            ],
            join(cfg.flags("grounding", &[])?, common(true, true, true)?),
        ),
        &["attribute", "perception", "policy/ddn"],
        false,
    ));

    // Rows in the paper's order: random, the learned rows, the privileged baselines.
    let baselines = cfg.list("eval", "baselines")?;
    let mut eval_rows: Vec<(String, Vec<String>, Option<String>)> = Vec::new();
    if baselines.iter().any(|b| b == "random") {
        eval_rows.push((
            "random".to_owned(),
            vec!["--agent".to_owned(), "random".to_owned()],
            None,
        ));
    }
    for (row, _, _) in &rows {
        let policy = format!("policy/{row}");
        let mut a = vec![
            "--agent".to_owned(),
            "ddn".to_owned(),
            "--checkpoint".to_owned(),
            p(&policy),
        ];
        if row == "ddn" {
            a.extend(["--save-episodes".to_owned(), int("eval", "save_episodes")?]);
        }
        eval_rows.push((row.clone(), a, Some(policy)));
    }
    for b in baselines.iter().filter(|b| *b != "random") {
        eval_rows.push((b.clone(), vec!["--agent".to_owned(), b.clone()], None));
    }
    // The Done gates to choose among on validation houses (none: no gate stage).
    let gates = cfg.list("gate", "done_gate")?;
    // The gate stage of a learned row: `ddn validate` over the gates, writing the choice
    // its evaluation acts by.
    let gate_stage = |name: &str, policy: &str| -> Result<Stage> {
        let mut rest = vec![
            "--checkpoint".to_owned(),
            p(policy),
            "--acting".to_owned(),
            cfg.str_of("policy", "acting")?,
        ];
        rest.extend(cfg.flags("gate", &["done_gate"])?);
        for g in &gates {
            rest.extend(["--done-gate".to_owned(), g.clone()]);
        }
        rest.extend(common(true, true, true)?);
        Ok(stage(
            name,
            "gate",
            line(&["validate"], name, &[], rest),
            &[policy],
            true,
        ))
    };
    // An evaluation of `agent` with the selector (the table's rows and the curve's points),
    // a learned one acting by its gate stage's choice when there is one.
    let eval_stage = |name: &str, agent: Vec<String>, policy: Option<&str>| -> Result<Vec<Stage>> {
        let mut rest = agent;
        let mut out = Vec::new();
        let mut after = vec!["grounding".to_owned()];
        if let Some(policy) = policy {
            after.push(policy.to_owned());
            if !gates.is_empty() {
                let gate = name.replacen("eval", "gate", 1);
                out.push(gate_stage(&gate, policy)?);
                rest.extend([
                    "--choice".to_owned(),
                    dir.join(&gate).join("choice.json").display().to_string(),
                ]);
                after.push(gate);
            }
        }
        rest.extend(["--grounding".to_owned(), p("grounding")]);
        rest.extend(cfg.flags("eval", &["baselines", "save_episodes"])?);
        rest.extend(common(true, false, true)?);
        let after: Vec<&str> = after.iter().map(String::as_str).collect();
        out.push(stage(
            name,
            "eval",
            line(&["eval"], name, &[], rest),
            &after,
            true,
        ));
        Ok(out)
    };
    for (row, agent, policy) in eval_rows {
        out.extend(eval_stage(
            &format!("eval/{row}"),
            agent,
            policy.as_deref(),
        )?);
    }
    if !points.is_empty() {
        let mut plot = vec!["learning-curve".to_owned()];
        let mut after = Vec::new();
        for &n in &points {
            let name = format!("curve/eval-{n}");
            let policy = format!("curve/policy-{n}");
            let agent = vec![
                "--agent".to_owned(),
                "ddn".to_owned(),
                "--checkpoint".to_owned(),
                p(&policy),
            ];
            out.extend(eval_stage(&name, agent, Some(&policy))?);
            plot.extend(["--point".to_owned(), format!("{n}={}", p(&name))]);
            after.push(name);
        }
        plot.extend(["--point".to_owned(), format!("{total}={}", p("eval/ddn"))]);
        after.push("eval/ddn".to_owned());
        if baselines.iter().any(|b| b == "random") {
            plot.extend([
                "--reference".to_owned(),
                format!("random={}", p("eval/random")),
            ]);
            after.push("eval/random".to_owned());
        }
        let after: Vec<&str> = after.iter().map(String::as_str).collect();
        out.push(stage(
            "curve/plot",
            "curve",
            line(
                &plot.iter().map(String::as_str).collect::<Vec<_>>(),
                "curve/plot",
                &[],
                vec![],
            ),
            &after,
            true,
        ));
    }
    Ok(out)
}

/// Checks every stage's command line with its command's own parser, so a bad value is
/// reported before anything runs, naming the config key it came from.
fn check_stages(cfg: &Config, stages: &[Stage]) -> Result<()> {
    for st in stages {
        if let Err(e) = crate::Cli::try_parse_from(
            std::iter::once("ddn").chain(st.argv.iter().map(String::as_str)),
        ) {
            let first = e
                .to_string()
                .lines()
                .next()
                .unwrap_or_default()
                .trim_start_matches("error: ")
                .to_owned();
            let flag = match e.get(clap::error::ContextKind::InvalidArg) {
                Some(clap::error::ContextValue::String(f)) => f
                    .trim_start_matches("--")
                    .split([' ', '='])
                    .next()
                    .unwrap_or_default()
                    .replace('-', "_"),
                _ => String::new(),
            };
            let table = ["run", st.table]
                .into_iter()
                .find(|t| cfg.get(t, &flag).is_ok())
                .unwrap_or(st.table);
            let key = format!("{table}.{flag}");
            match cfg.get(table, &flag) {
                Ok(v) => bail!(
                    "config: {key} = {v} (from {}) is not valid for stage {}: {first}",
                    cfg.origin(&key),
                    st.name
                ),
                Err(_) => bail!("config: stage {} is not valid: {first}", st.name),
            }
        }
    }
    Ok(())
}

fn fingerprint(st: &Stage, inputs: &BTreeMap<String, String>) -> String {
    let id = serde_json::json!({
        "argv": st.argv,
        "inputs": inputs,
        "ddn_version": env!("CARGO_PKG_VERSION"),
    })
    .to_string();
    format!("{:016x}", fnv64_words(FNV_OFFSET, id.as_bytes()))
}

/// Each stage's inputs (the fingerprints of the stages it reads) and its own fingerprint,
/// in order: a stage reads only stages before it.
fn fingerprints(plan: &[Stage]) -> Vec<(BTreeMap<String, String>, String)> {
    let mut fps: BTreeMap<String, String> = BTreeMap::new();
    plan.iter()
        .map(|st| {
            let inputs: BTreeMap<String, String> = st
                .after
                .iter()
                .map(|a| (a.clone(), fps.get(a).cloned().unwrap_or_default()))
                .collect();
            let fp = fingerprint(st, &inputs);
            fps.insert(st.name.clone(), fp.clone());
            (inputs, fp)
        })
        .collect()
}

fn read_record(dir: &Path) -> Option<StageRecord> {
    let text = std::fs::read_to_string(dir.join(STAGE_FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

fn write_record(dir: &Path, r: &StageRecord) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    write_atomic(&dir.join(STAGE_FILE), &serde_json::to_string_pretty(r)?)
}

/// The peak resident memory of this process since the last reset, in MB (Linux).
fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Resets the peak-memory mark (Linux ≥ 4.0), so each stage reports its own peak.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn is_identity_refusal(e: &anyhow::Error) -> bool {
    e.chain()
        .any(|c| c.to_string().contains("this folder was written with"))
}

/// Seconds a stage is expected to take: its last run's, else the quick preset's measured
/// figure on a 2-core machine scaled by the sizes that drive it.
fn expected_s(st: &Stage, cfg: &Config, last: Option<&StageRecord>) -> f64 {
    if let Some(s) = last.and_then(|r| r.seconds) {
        return s;
    }
    let i = |t: &str, k: &str| cfg.int(t, k).unwrap_or(1) as f64;
    let root = st.name.split('/').next().unwrap_or_default();
    match root {
        "collect" => 2.0 + 0.03 * i("collect", "episodes"),
        "attribute" => 20.0 + 0.35 * i("attribute", "steps"),
        "perception" => {
            // The box refiner: about 0.1 s a step of 128 crops (measured), 0 steps for none.
            let refine = cfg.int("perception", "refine_steps").unwrap_or(0) as f64;
            15.0 + 0.7 * i("perception", "steps") + 0.1 * refine
        }
        "features" => 0.12 * i("collect", "episodes"),
        "policy" => {
            40.0 + 0.012 * i("collect", "episodes") * i("policy", "epochs")
                + 0.8 * i("policy", "val_episodes")
        }
        "curve" if st.name.starts_with("curve/policy") => {
            40.0 + 0.012 * i("collect", "episodes") * i("policy", "epochs")
                + 0.8 * i("policy", "val_episodes")
        }
        "curve" if st.name.starts_with("curve/eval") => {
            5.0 + 0.3 * 4.0 * i("eval", "episodes") * i("eval", "seeds")
        }
        // The gate stages of the rows (gate/ROW) and of the curve's points (curve/gate-N).
        "gate" | "curve" if root == "gate" || st.name.starts_with("curve/gate") => {
            5.0 + 0.45
                * i("gate", "episodes")
                * cfg
                    .list("gate", "done_gate")
                    .map_or(1.0, |g| g.len() as f64)
        }
        "curve" => 1.0,
        "grounding" => 10.0 + 0.05 * i("grounding", "episodes") * i("grounding", "epochs") / 15.0,
        "eval" => {
            let n = 4.0 * i("eval", "episodes") * i("eval", "seeds");
            if st.name.ends_with("random") || st.name.ends_with("oracle") {
                2.0 + 0.01 * n
            } else {
                5.0 + 0.3 * n
            }
        }
        _ => 10.0,
    }
}

fn hms(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

pub fn run(args: RunArgs) -> Result<()> {
    let mut cfg = Config::preset(args.preset)?;
    if let Some(f) = &args.config {
        cfg.apply_file(f)?;
    }
    for s in &args.sets {
        cfg.apply_set(s)?;
    }
    let preset_name = match args.preset {
        PresetArg::Quick => "quick",
        PresetArg::Paper => "paper",
    };
    if args.print_config {
        // Checked too, so a printed config is one that runs.
        let st = stages(&cfg, Path::new("DIR"))?;
        check_stages(&cfg, &st)?;
        print!(
            "# ddn run: the resolved config (preset {preset_name}{}{})\n\n{}",
            args.config
                .as_ref()
                .map(|f| format!(", file {}", f.display()))
                .unwrap_or_default(),
            if args.sets.is_empty() {
                String::new()
            } else {
                format!(", --set {}", args.sets.join(" --set "))
            },
            cfg.to_toml()?
        );
        return Ok(());
    }
    let Some(dir) = args.out.clone() else {
        bail!("--out DIR is required");
    };
    let plan = stages(&cfg, &dir)?;
    check_stages(&cfg, &plan)?;
    let display = if args.quiet {
        Display::Quiet
    } else if args.plain || !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        // Bars drawn to no terminal are hidden, and their lines with them: a log instead.
        Display::Plain
    } else {
        Display::Bars
    };

    let mut todo = Vec::new();
    // Fingerprinted with the run folder as a placeholder, so a moved or copied run folder
    // keeps its finished stages.
    let placeholder = stages(&cfg, Path::new(RUN_PLACEHOLDER))?;
    for (st, (inputs, fp)) in plan.iter().zip(fingerprints(&placeholder)) {
        let last = read_record(&dir.join(&st.name));
        todo.push((st, inputs, fp, last));
    }
    if args.dry_run {
        for (st, _, fp, last) in &todo {
            let what = match last {
                Some(r) if r.fingerprint == *fp && r.finished => "done, skipped",
                Some(r) if r.fingerprint == *fp => "started, resumes",
                Some(_) => "settings changed, reruns",
                None => "runs",
            };
            println!("{:<22} {what:<26} ddn {}", st.name, st.argv.join(" "));
        }
        return Ok(());
    }

    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let _lock = DirLock::acquire(&dir, &holder())?;
    write_atomic(
        &dir.join(CONFIG_FILE),
        &format!(
            "# ddn run --preset {preset_name}: the resolved config of this run folder\n\n{}",
            cfg.to_toml()?
        ),
    )?;
    let multi = crate::args::set_display(display);
    let t0 = Instant::now();
    let expected: Vec<f64> = todo
        .iter()
        .map(|(st, _, fp, last)| match last {
            Some(r) if r.fingerprint == *fp && r.finished => 0.0,
            _ => expected_s(st, &cfg, last.as_ref()),
        })
        .collect();
    let total_expected: f64 = expected.iter().sum();
    let overall = match (display, multi) {
        (Display::Bars, Some(m)) => {
            let pb = m.add(ProgressBar::new(todo.len() as u64));
            pb.set_style(
                ProgressStyle::with_template(
                    "{prefix:>12} [{bar:40}] {pos}/{len} stages ({elapsed_precise} of ~{msg})",
                )
                .map(|s| s.progress_chars("#> "))
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            pb.enable_steady_tick(Duration::from_millis(500));
            pb
        }
        _ => ProgressBar::hidden(),
    };
    let say = |line: String| match display {
        Display::Bars => overall.println(line),
        Display::Plain => eprintln!("{line}"),
        Display::Quiet => {}
    };
    let mut done_s = 0.0;
    let mut remaining: f64 = total_expected;
    let n = todo.len();
    for (k, (st, inputs, fp, last)) in todo.iter().enumerate() {
        let sdir = dir.join(&st.name);
        overall.set_prefix(st.name.clone());
        overall.set_message(hms(t0.elapsed().as_secs_f64() + remaining));
        if let Some(r) = last
            && r.fingerprint == *fp
            && r.finished
        {
            say(format!(
                "[{}/{n}] {}: done before with these settings, skipped",
                k + 1,
                st.name
            ));
            overall.inc(1);
            continue;
        }
        let changed = last.as_ref().is_some_and(|r| r.fingerprint != *fp);
        if changed && st.clear_on_change {
            say(format!(
                "[{}/{n}] {}: its settings or inputs changed; clearing {}",
                k + 1,
                st.name,
                sdir.display()
            ));
            clear(&dir, &sdir)?;
        }
        let resumes = last.as_ref().is_some_and(|r| r.fingerprint == *fp);
        say(format!(
            "[{}/{n}] {}: {}ddn {} (run {} so far, ~{} to go)",
            k + 1,
            st.name,
            if resumes {
                "started before with these settings, resuming: "
            } else {
                ""
            },
            st.argv.join(" "),
            hms(t0.elapsed().as_secs_f64()),
            hms(remaining)
        ));
        let mut record = StageRecord {
            stage: st.name.clone(),
            command: format!("ddn {}", st.argv.join(" ")),
            fingerprint: fp.clone(),
            inputs: inputs.clone(),
            finished: false,
            seconds: None,
            peak_rss_mb: None,
        };
        write_record(&sdir, &record)?;
        let per_stage_rss = reset_peak_rss();
        let ts = Instant::now();
        let mut result = run_stage(st);
        if let Err(e) = &result
            && is_identity_refusal(e)
        {
            say(format!(
                "[{}/{n}] {}: the folder holds work of other settings; clearing it and starting the stage again",
                k + 1,
                st.name
            ));
            clear(&dir, &sdir)?;
            write_record(&sdir, &record)?;
            result = run_stage(st);
        }
        result.with_context(|| format!("stage {} failed (ddn {})", st.name, st.argv.join(" ")))?;
        let secs = ts.elapsed().as_secs_f64();
        done_s += secs;
        record.finished = true;
        record.seconds = Some(secs);
        record.peak_rss_mb = peak_rss_mb().filter(|_| per_stage_rss);
        write_record(&sdir, &record)?;
        remaining = (remaining - expected[k]).max(0.0);
        say(format!(
            "[{}/{n}] {}: done in {:.1} s{}",
            k + 1,
            st.name,
            secs,
            record
                .peak_rss_mb
                .map(|m| format!(", peak RSS {m:.0} MB"))
                .unwrap_or_default()
        ));
        overall.inc(1);
    }
    overall.finish_and_clear();
    let table = report(&dir, &plan, &cfg, preset_name)?;
    println!(
        "\n{}\nstages {done_s:.1} s this time, whole command {:.1} s; report: {}",
        table,
        t0.elapsed().as_secs_f64(),
        dir.join("report.md").display()
    );
    Ok(())
}

/// Runs one stage's command in this process.
fn run_stage(st: &Stage) -> Result<()> {
    let cli = crate::Cli::try_parse_from(
        std::iter::once("ddn").chain(st.argv.iter().map(String::as_str)),
    )
    .map_err(|e| anyhow::anyhow!("stage {}: {e}", st.name))?;
    crate::dispatch(cli.command)
}

/// Removes a stage folder (moved aside first, so a crash mid-removal leaves no half folder
/// where the stage will write).
fn clear(run: &Path, stage: &Path) -> Result<()> {
    if !stage.exists() {
        return Ok(());
    }
    let aside = run.join(format!(
        ".stale-{}-{}",
        stage
            .strip_prefix(run)
            .unwrap_or(stage)
            .display()
            .to_string()
            .replace('/', "_"),
        std::process::id()
    ));
    std::fs::rename(stage, &aside)
        .with_context(|| format!("cannot move {} aside", stage.display()))?;
    std::fs::remove_dir_all(&aside).with_context(|| format!("cannot remove {}", aside.display()))
}

fn rel(dir: &Path, p: &Path) -> String {
    p.strip_prefix(dir).unwrap_or(p).display().to_string()
}

fn image_line(dir: &Path, path: &Path, alt: &str) -> Option<String> {
    path.is_file()
        .then(|| format!("![{alt}]({})\n", rel(dir, path)))
}

fn read_json(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// The report's reads of a stage's JSON: field `k` of `v`, or 0 where it is missing or no
/// count.
fn json_u64(v: &serde_json::Value, k: &str) -> u64 {
    v.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0)
}

/// Field `k` of `v`, or NaN where it is missing or no number.
fn json_f64(v: &serde_json::Value, k: &str) -> f64 {
    v.get(k)
        .and_then(serde_json::Value::as_f64)
        .unwrap_or(f64::NAN)
}

/// Field `k` of `v`, or `default` where it is missing or no string.
fn json_str<'a>(v: &'a serde_json::Value, k: &str, default: &'a str) -> &'a str {
    v.get(k)
        .and_then(serde_json::Value::as_str)
        .unwrap_or(default)
}

/// The elements of array field `k` of `v` (none where it is missing or no array).
fn json_items<'a>(
    v: &'a serde_json::Value,
    k: &str,
) -> impl Iterator<Item = &'a serde_json::Value> {
    v.get(k)
        .and_then(serde_json::Value::as_array)
        .into_iter()
        .flatten()
}

/// Writes `DIR/report.md` and `DIR/results.{md,csv,json}` from the stage folders, and returns
/// the table in Markdown.
fn report(dir: &Path, plan: &[Stage], cfg: &Config, preset: &str) -> Result<String> {
    let mut table = ResultsTable::default();
    let mut captions = Vec::new();
    for st in plan.iter().filter(|s| s.name.starts_with("eval/")) {
        let d = dir.join(&st.name);
        let path = d.join("results.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let t: ResultsTable = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a results table", path.display()))?;
        table.rows.extend(t.rows);
        if let Some(c) = std::fs::read_to_string(d.join("results.md"))
            .ok()
            .and_then(|m| m.lines().next().map(str::to_owned))
        {
            captions.push((st.name.clone(), c));
        }
    }
    let md = table.to_markdown();
    write_atomic(&dir.join("results.md"), &md)?;
    write_atomic(&dir.join("results.csv"), &table.to_csv())?;
    write_atomic(&dir.join("results.json"), &table.to_json()?)?;

    let mut r = String::new();
    let _ = writeln!(
        r,
        "# ddn run: preset {preset}\n\nddn {} · dataset {} · {} episodes per setting × {} seed(s) · written by `ddn run`; the settings are in [config.toml](config.toml), each stage's command line in its `stage.json`.\n",
        env!("CARGO_PKG_VERSION"),
        match cfg.str_of("run", "dataset")?.as_str() {
            "" => "bundled".to_owned(),
            d => format!("official ({d})"),
        },
        cfg.int("eval", "episodes")?,
        cfg.int("eval", "seeds")?
    );
    let _ = writeln!(
        r,
        "## Results\n\nNSR, NSPL and SSR in percent, mean(std) over evaluation seeds; \\* marks privileged agents (oracle facts for navigation; every row names its box with the trained selector).\n\n{md}"
    );
    let mut distinct: Vec<&String> = captions.iter().map(|(_, c)| c).collect();
    distinct.dedup();
    if distinct.len() == 1 {
        let _ = writeln!(r, "{}", distinct[0]);
    } else {
        for (stage, c) in &captions {
            let _ = writeln!(r, "- {stage}: {c}");
        }
    }
    let _ = writeln!(
        r,
        "\n## Stages\n\nEach stage's wall time when it last ran and the peak resident memory of the process while it ran (the mark is reset at each stage's start, so memory still held from the stages before counts).\n\n| stage | seconds | peak RSS (MB) |\n|---|---:|---:|"
    );
    let mut total = 0.0;
    for st in plan {
        let rec = read_record(&dir.join(&st.name));
        let secs = rec.as_ref().and_then(|r| r.seconds);
        total += secs.unwrap_or(0.0);
        let _ = writeln!(
            r,
            "| {} | {} | {} |",
            st.name,
            secs.map_or_else(|| "–".to_owned(), |s| format!("{s:.1}")),
            rec.and_then(|r| r.peak_rss_mb)
                .map_or_else(|| "–".to_owned(), |m| format!("{m:.0}"))
        );
    }
    let _ = writeln!(r, "| all stages | {total:.1} | |\n");

    let _ = writeln!(r, "## Attribute space\n");
    if let Ok(m) = std::fs::read_to_string(dir.join("attribute/eval.md")) {
        let _ = writeln!(r, "{m}");
    }
    for (f, alt) in [
        ("loss.png", "attribute loss"),
        ("attributes.png", "attribute-space projection"),
    ] {
        r.extend(image_line(dir, &dir.join("attribute").join(f), alt));
    }
    let _ = writeln!(r, "\n## Perception\n");
    if let Some(v) = read_json(&dir.join("perception/eval.json")) {
        let f = |x: &serde_json::Value, k: &str| {
            x.get(k)
                .and_then(serde_json::Value::as_f64)
                .map_or_else(|| "–".to_owned(), |v| format!("{v:.3}"))
        };
        let _ = writeln!(
            r,
            "Test frames: {}; top {} proposals at IoU >= 0.5 (perception/eval.json).\n\n| objects | n | box recall@k | type top-1 | type top-5 |\n|---|---:|---:|---:|---:|",
            json_u64(&v, "frames"),
            json_u64(&v, "k")
        );
        for b in json_items(&v, "bins") {
            let _ = writeln!(
                r,
                "| {} | {} | {} | {} | {} |",
                json_str(b, "bin", "?"),
                json_u64(b, "objects"),
                f(b, "box_recall_at_k"),
                f(b, "type_top1"),
                f(b, "type_top5")
            );
        }
        if let Some(w) = v.get("without_refiner") {
            let recall: Vec<String> = json_items(w, "bins")
                .map(|b| format!("{} {}", json_str(b, "bin", "?"), f(b, "box_recall_at_k")))
                .collect();
            let _ = writeln!(
                r,
                "\nThe box refiner's second look: without it, box recall@k {}; precision {} without it, {} with it.",
                recall.join(", "),
                f(w, "box_precision_at_k"),
                f(&v, "box_precision_at_k")
            );
        }
        if let Some(m) = v.get("large_misses") {
            let n = |k: &str| json_u64(m, k);
            let _ = writeln!(
                r,
                "\nObjects of >= 400 px that the top proposals miss: {} of {}. Where the decoding loses them: no heatmap peak {}, a loose box (IoU 0.3-0.5) {}, under the score floor {}, suppressed by a better box {}, beyond the top k {}.",
                n("missed"),
                n("objects"),
                n("no_peak"),
                n("loose_box"),
                n("below_min_score"),
                n("suppressed"),
                n("beyond_k")
            );
        }
        if let Some(t) = v.get("transfer") {
            let _ = writeln!(
                r,
                "\nLanguage to vision: a satisfying proposal ranked first for {} of queries in the attribute space, {} in the raw text space, {} by chance (mAP {} / {} / {}).",
                f(t, "attribute_top1"),
                f(t, "raw_top1"),
                f(t, "chance_top1"),
                f(t, "attribute_map"),
                f(t, "raw_map"),
                f(t, "chance_map")
            );
        }
        let _ = writeln!(r);
    }
    r.extend(image_line(
        dir,
        &dir.join("perception/loss.png"),
        "perception loss",
    ));
    r.extend(image_line(
        dir,
        &dir.join("perception/refiner.png"),
        "box refiner loss",
    ));
    if let Ok(rd) = std::fs::read_dir(dir.join("perception/examples")) {
        let mut ex: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "png"))
            .collect();
        ex.sort();
        for p in ex.iter().take(4) {
            r.extend(image_line(dir, p, "perception example"));
        }
    }
    let _ = writeln!(r, "\n## Policy\n");
    for st in plan.iter().filter(|s| s.name.starts_with("policy/")) {
        let d = dir.join(&st.name);
        if let Some(v) = read_json(&d.join("eval.json")) {
            let _ = writeln!(
                r,
                "- {}: best closed-loop validation NSR {:.3} over {} validation episodes, {} training trajectories.",
                st.name,
                json_f64(&v, "best_validation_nsr"),
                json_u64(&v, "validation_episodes"),
                json_u64(&v, "training_trajectories")
            );
        }
    }
    let gates: Vec<&Stage> = plan.iter().filter(|s| s.table == "gate").collect();
    if !gates.is_empty() {
        let _ = writeln!(
            r,
            "\nThe Done gate of each learned row (`gate.done_gate`, beyond the paper), chosen by closed-loop NSR on validation-house episodes (`ddn validate`; a tie goes to the gate listed first):\n\n| stage | validation episodes | chosen gate | its validation NSR | every gate's |\n|---|---:|---|---:|---|"
        );
        for st in gates {
            let d = dir.join(&st.name);
            let (Some(c), Some(v)) = (
                read_json(&d.join("choice.json")),
                read_json(&d.join("validation.json")),
            ) else {
                continue;
            };
            let all: Vec<String> = json_items(&v, "rows")
                .map(|row| {
                    format!(
                        "{} {:.3}",
                        json_str(row, "done_gate", "?"),
                        json_f64(row, "validation_nsr")
                    )
                })
                .collect();
            let _ = writeln!(
                r,
                "| {} | {} | {} | {:.3} | {} |",
                st.name,
                json_u64(&c, "episodes"),
                json_str(&c, "done_gate", "none"),
                json_f64(&c, "validation_nsr"),
                all.join(", ")
            );
        }
    }
    let _ = writeln!(r);
    r.extend(image_line(
        dir,
        &dir.join("policy/ddn/bc-curves.png"),
        "policy loss, offline accuracy and closed-loop validation NSR",
    ));
    let _ = writeln!(r, "\n## Learning curve\n");
    match std::fs::read_to_string(dir.join("curve/plot/learning_curve.md")) {
        Ok(m) => {
            let _ = writeln!(
                r,
                "The method retrained on the first N collected trajectories (`curve.trajectories`; the last point is the ddn row), each evaluated on the same episodes as the table.\n\n{m}"
            );
            r.extend(image_line(
                dir,
                &dir.join("curve/plot/learning_curve.png"),
                "NSR against training trajectories",
            ));
        }
        Err(_) => {
            let _ = writeln!(
                r,
                "Not drawn in this run: `curve.trajectories` lists no points (e.g. `--set 'curve.trajectories=[100, 200]'`)."
            );
        }
    }
    let _ = writeln!(r, "\n## Visual grounding\n");
    if let Ok(m) = std::fs::read_to_string(dir.join("grounding/eval.md")) {
        let _ = writeln!(r, "{m}");
    }
    for (f, alt) in [
        ("curves.png", "selector curves"),
        ("examples.png", "selector examples"),
    ] {
        r.extend(image_line(dir, &dir.join("grounding").join(f), alt));
    }
    let _ = writeln!(r, "\n## Episodes of the method\n");
    if let Ok(rd) = std::fs::read_dir(dir.join("eval/ddn/episodes")) {
        let mut gifs: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "gif"))
            .collect();
        gifs.sort();
        for g in gifs {
            let stem = g
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let map = g.with_file_name(format!("{stem}_map.png"));
            let _ = writeln!(r, "**{stem}**\n");
            r.extend(image_line(dir, &g, "first-person frames"));
            r.extend(image_line(dir, &map, "top-down map with the path"));
            let _ = writeln!(r);
        }
    }
    write_atomic(&dir.join("report.md"), &r)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_every_stage_command_line_is_valid() {
        for p in [PresetArg::Quick, PresetArg::Paper] {
            let cfg = Config::preset(p).unwrap();
            let st = stages(&cfg, Path::new("/tmp/x")).unwrap();
            check_stages(&cfg, &st).unwrap();
            assert!(st.iter().any(|s| s.name == "eval/ddn"));
        }
        let paper = Config::preset(PresetArg::Paper).unwrap();
        let names: Vec<String> = stages(&paper, Path::new("D"))
            .unwrap()
            .into_iter()
            .map(|s| s.name)
            .collect();
        assert!(names.contains(&"policy/ddn-dagger".to_owned()));
        assert!(names.contains(&"eval/no-attribute-module".to_owned()));
        assert!(names.contains(&"eval/no-text-encoder".to_owned()));
        let seg = stages(&paper, Path::new("D"))
            .unwrap()
            .into_iter()
            .find(|s| s.name == "policy/segmentation-boxes")
            .expect("the paper preset has the segmentation-boxes* row");
        let args = seg.argv.join(" ");
        assert!(
            args.contains("--boxes segmentation") && !args.contains("--ablation"),
            "{args}"
        );
    }

    #[test]
    fn each_learned_row_acts_by_a_gate_chosen_on_validation_houses() {
        let paper = Config::preset(PresetArg::Paper).unwrap();
        let plan = stages(&paper, Path::new("D")).unwrap();
        let st = |n: &str| {
            plan.iter()
                .find(|s| s.name == n)
                .unwrap_or_else(|| panic!("no stage {n}"))
        };
        // Every learned row and curve point has its gate stage, validating its own weights
        // over every listed gate; the baselines have none.
        for (gate, policy, eval) in [
            ("gate/ddn", "policy/ddn", "eval/ddn"),
            ("gate/ddn-dagger", "policy/ddn-dagger", "eval/ddn-dagger"),
            (
                "gate/no-text-encoder",
                "policy/no-text-encoder",
                "eval/no-text-encoder",
            ),
            ("curve/gate-1000", "curve/policy-1000", "curve/eval-1000"),
        ] {
            let g = st(gate);
            let line = g.argv.join(" ");
            assert!(
                line.starts_with("validate --out D/gate")
                    || line.starts_with("validate --out D/curve/gate"),
                "{line}"
            );
            assert!(
                line.contains(&format!("--checkpoint D/{policy} ")),
                "{line}"
            );
            assert!(
                line.contains("--episodes 200") && line.contains("--acting greedy"),
                "{line}"
            );
            assert!(
                line.contains(
                    "--done-gate none --done-gate score=0.7,depth=1 --done-gate score=0.8,depth=1"
                ),
                "{line}"
            );
            assert_eq!(g.after, vec![policy.to_owned()]);
            let e = st(eval);
            assert!(
                e.argv
                    .join(" ")
                    .contains(&format!("--choice D/{gate}/choice.json")),
                "{:?}",
                e.argv
            );
            assert!(e.after.contains(&gate.to_owned()), "{:?}", e.after);
            let at = |n: &str| plan.iter().position(|s| s.name == n).unwrap();
            assert!(at(gate) < at(eval) && at(policy) < at(gate));
        }
        assert!(
            !plan
                .iter()
                .any(|s| s.name == "gate/random" || s.name == "gate/oracle")
        );
        assert!(!st("eval/random").argv.contains(&"--choice".to_owned()));

        // A changed gate setting reruns the gate stages and the learned rows' evaluations
        // (and the curve drawn from them), nothing else.
        let mut changed = paper.clone();
        changed.apply_set("gate.episodes=100").unwrap();
        let before = fingerprints(&plan);
        let after = fingerprints(&stages(&changed, Path::new("D")).unwrap());
        let moved: Vec<&str> = plan
            .iter()
            .zip(before.iter().zip(&after))
            .filter(|(_, (b, a))| b.1 != a.1)
            .map(|(s, _)| s.name.as_str())
            .collect();
        assert!(
            moved
                .iter()
                .all(|n| n.contains("gate") || n.contains("eval") || *n == "curve/plot"),
            "{moved:?}"
        );
        assert!(
            moved.contains(&"eval/ddn") && !moved.contains(&"eval/random"),
            "{moved:?}"
        );

        // No gates: no gate stage, and the rows act by their training run's settings.
        let mut none = paper.clone();
        none.apply_set("gate.done_gate=[]").unwrap();
        let plan = stages(&none, Path::new("D")).unwrap();
        assert!(!plan.iter().any(|s| s.table == "gate"));
        assert!(!plan.iter().any(|s| s.argv.contains(&"--choice".to_owned())));

        // A bad gate is refused before anything runs, naming the key.
        let mut bad = Config::preset(PresetArg::Quick).unwrap();
        bad.apply_set("gate.done_gate=[\"none\", \"score=2\"]")
            .unwrap();
        let e = check_stages(&bad, &stages(&bad, Path::new("D")).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("gate.done_gate") && e.contains("score=2"), "{e}");
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key_and_what_is_valid() {
        let mut cfg = Config::preset(PresetArg::Quick).unwrap();
        let e = cfg.apply_set("policy.epoch=3").unwrap_err().to_string();
        assert!(
            e.contains("unknown key policy.epoch") && e.contains("epochs"),
            "{e}"
        );
        let e = cfg.apply_set("polcy.epochs=3").unwrap_err().to_string();
        assert!(e.contains("unknown table [polcy]"), "{e}");
        let e = cfg
            .apply_set("policy.epochs=\"many\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("must be an integer"), "{e}");
        cfg.apply_set("policy.epochs=0").unwrap();
        let st = stages(&cfg, Path::new("D")).unwrap();
        let e = check_stages(&cfg, &st).unwrap_err().to_string();
        assert!(
            e.contains("policy.epochs = 0")
                && e.contains("--set policy.epochs=0")
                && e.contains("1..=1000"),
            "{e}"
        );
        cfg.apply_set("policy.epochs=8").unwrap();
        cfg.apply_set("policy.lr=1").unwrap();
        assert_eq!(cfg.get("policy", "lr").unwrap().as_float(), Some(1.0));
    }

    #[test]
    fn a_config_file_error_names_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("c.toml");
        std::fs::write(
            &f,
            "[eval]\nseeds = 2\n\n[policy]\nepochs = 4\nlearning_rate = 0.1\n",
        )
        .unwrap();
        let mut cfg = Config::preset(PresetArg::Quick).unwrap();
        let e = cfg.apply_file(&f).unwrap_err().to_string();
        assert!(
            e.contains("c.toml:6") && e.contains("unknown key policy.learning_rate"),
            "{e}"
        );
        std::fs::write(&f, "[eval]\nseeds = 2\n").unwrap();
        cfg.apply_file(&f).unwrap();
        assert_eq!(cfg.int("eval", "seeds").unwrap(), 2);
        assert_eq!(cfg.origin("eval.seeds"), format!("{}:2", f.display()));
    }

    #[test]
    fn a_changed_setting_changes_exactly_the_fingerprints_downstream_of_it() {
        let fps = |cfg: &Config| -> BTreeMap<String, String> {
            let plan = stages(cfg, Path::new("D")).unwrap();
            let names = plan.iter().map(|st| st.name.clone());
            names
                .zip(fingerprints(&plan).into_iter().map(|(_, fp)| fp))
                .collect()
        };
        let base = Config::preset(PresetArg::Quick).unwrap();
        let a = fps(&base);
        let mut changed = base.clone();
        changed.apply_set("grounding.epochs=3").unwrap();
        let b = fps(&changed);
        let differ: Vec<&String> = a.keys().filter(|k| a[*k] != b[*k]).collect();
        assert_eq!(
            differ,
            [
                "eval/ddn",
                "eval/fbe",
                "eval/oracle",
                "eval/random",
                "grounding"
            ]
        );
        let mut changed = base.clone();
        changed.apply_set("collect.episodes=300").unwrap();
        let b = fps(&changed);
        assert_eq!(a["attribute"], b["attribute"]);
        assert_eq!(a["perception"], b["perception"]);
        assert_ne!(a["features"], b["features"]);
        assert_ne!(a["eval/random"], b["eval/random"]);
    }

    #[test]
    fn bare_words_in_set_are_strings() {
        let mut cfg = Config::preset(PresetArg::Quick).unwrap();
        cfg.apply_set("run.dataset=../shared/ddn-official-dataset")
            .unwrap();
        assert_eq!(
            cfg.str_of("run", "dataset").unwrap(),
            "../shared/ddn-official-dataset"
        );
        cfg.apply_set("policy.ablations=[\"no-attr-pretrain\"]")
            .unwrap();
        assert_eq!(
            cfg.list("policy", "ablations").unwrap(),
            ["no-attr-pretrain"]
        );
        let e = cfg
            .apply_set("policy.ablations=[1]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a string"), "{e}");
    }

    #[test]
    fn a_learning_curve_adds_a_policy_and_an_eval_per_point_and_a_plot() {
        let mut cfg = Config::preset(PresetArg::Quick).unwrap();
        cfg.apply_set("curve.trajectories=[200, 100]").unwrap();
        let plan = stages(&cfg, Path::new("D")).unwrap();
        check_stages(&cfg, &plan).unwrap();
        let st = |name: &str| plan.iter().find(|s| s.name == name).unwrap().argv.join(" ");
        // Equal steps: 400 collected trajectories, 12 epochs and validation every 6.
        let p100 = st("curve/policy-100");
        assert!(
            p100.contains("--epochs 48 --eval-every 24 --first 100"),
            "{p100}"
        );
        assert!(st("curve/policy-200").contains("--epochs 24 --eval-every 12 --first 200"));
        assert!(st("curve/eval-100").contains("--checkpoint D/curve/policy-100"));
        let plot = st("curve/plot");
        assert!(
            plot.starts_with("learning-curve --point")
                && plot.ends_with("--out D/curve/plot")
                && plot.contains("--point 100=D/curve/eval-100 --point 200=D/curve/eval-200 --point 400=D/eval/ddn")
                && plot.contains("--reference random=D/eval/random"),
            "{plot}"
        );
        // The table's rows stay the same: the points are not eval/ stages.
        let evals = plan.iter().filter(|s| s.name.starts_with("eval/")).count();
        let base = stages(&Config::preset(PresetArg::Quick).unwrap(), Path::new("D")).unwrap();
        assert_eq!(
            evals,
            base.iter().filter(|s| s.name.starts_with("eval/")).count()
        );
        cfg.apply_set("curve.equal_steps=false").unwrap();
        let plan = stages(&cfg, Path::new("D")).unwrap();
        let p = plan.iter().find(|s| s.name == "curve/policy-100").unwrap();
        assert!(
            p.argv
                .join(" ")
                .contains("--epochs 12 --eval-every 6 --first 100")
        );
        // Points at or past the collected set, repeated points and non-numbers are refused.
        cfg.apply_set("curve.trajectories=[400]").unwrap();
        let e = stages(&cfg, Path::new("D")).unwrap_err().to_string();
        assert!(
            e.contains("curve.trajectories") && e.contains("below collect.episodes (400)"),
            "{e}"
        );
        cfg.apply_set("curve.trajectories=[100, 100]").unwrap();
        let e = stages(&cfg, Path::new("D")).unwrap_err().to_string();
        assert!(e.contains("lists 100 twice"), "{e}");
        let e = cfg
            .apply_set("curve.trajectories=[\"many\"]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a whole number"), "{e}");
        let e = cfg
            .apply_set("curve.trajectories=[0]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a whole number ≥ 1"), "{e}");
    }

    #[test]
    fn parses_as_a_subcommand() {
        let cli = crate::Cli::try_parse_from(["ddn", "run", "--print-config"]).unwrap();
        assert!(matches!(cli.command, crate::Command::Run(_)));
    }
}
