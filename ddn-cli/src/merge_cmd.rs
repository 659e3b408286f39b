//! `ddn merge DIR`: joins the finished shards of a sharded `ddn eval` or `ddn collect`
//! (`DIR/shards/shard-I-of-N`) into DIR, writing what one unsharded run writes there: the
//! same identity, episode lists, records (in the unsharded run's order) and table, or the
//! same trajectories file, byte for byte.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use ddn_dataset::io::{DirLock, check_identity};
use ddn_metrics::{EpisodeRecord, Judge, ResultsTable, Summary};
use ddn_policy::eval::{EpisodeLists, read_records};
use ddn_policy::run::{EPISODES_FILE, RECORDS_FILE, RunFolder};
use ddn_policy::shard::Shard;
use ddn_policy::trajectory::{TRAJECTORIES_FILE, read_trajectories, write_trajectories};
use serde_json::Value;

use crate::args::holder;
use crate::eval_cmd::SHARD_DONE;

#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The folder the shards were run with (`--out DIR --shard I/N`).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
}

struct Found {
    shard: Shard,
    dir: PathBuf,
    identity: Value,
    done: Value,
}

fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{}: not JSON written by ddn", path.display()))
}

/// Every shard folder of DIR, checked: one count N, all N present and finished, one identity.
fn shards(dir: &Path) -> Result<(Vec<Found>, Value)> {
    let root = dir.join(ddn_policy::shard::SHARDS_DIR);
    let entries = std::fs::read_dir(&root).with_context(|| {
        format!(
            "{} has no shards/ folder: run `ddn eval|collect --out {} --shard I/N` first",
            dir.display(),
            dir.display()
        )
    })?;
    let mut found = Vec::new();
    for e in entries {
        let path = e?.path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some(spec) = Shard::from_dir_name(&name) else {
            bail!("{}: not a shard folder (shard-I-of-N)", path.display());
        };
        let identity = read_json(&path.join(ddn_dataset::io::IDENTITY_FILE))?;
        let done_path = path.join(SHARD_DONE);
        if !done_path.exists() {
            bail!(
                "shard {spec} ({}) has not finished: rerun its command, then merge",
                path.display()
            );
        }
        let done = read_json(&done_path)?;
        found.push(Found {
            shard: spec,
            dir: path,
            identity,
            done,
        });
    }
    found.sort_by_key(|f| f.shard.index);
    let Some(first) = found.first() else {
        bail!("{} holds no shard", root.display());
    };
    let n = first.shard.count;
    if let Some(f) = found.iter().find(|f| f.shard.count != n) {
        bail!(
            "{}: shard of {} beside shards of {n}; one split per folder",
            f.dir.display(),
            f.shard.count
        );
    }
    let missing: Vec<String> = Shard::all(n)
        .filter(|s| !found.iter().any(|f| f.shard == *s))
        .map(|s| s.to_string())
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: shards {} of {n} are missing",
            root.display(),
            missing.join(", ")
        );
    }
    let strip = |v: &Value| {
        let mut v = v.clone();
        if let Some(o) = v.as_object_mut() {
            o.remove("shard");
        }
        v
    };
    let identity = strip(&first.identity);
    for f in &found {
        if strip(&f.identity) != identity {
            bail!(
                "{}: written with other settings than {} (compare their run.json)",
                f.dir.display(),
                first.dir.display()
            );
        }
    }
    Ok((found, identity))
}

/// A shard holds as many `what` as its done.json says it finished.
fn check_count(f: &Found, what: &str, got: usize) -> Result<()> {
    let want = f.done.get(what).and_then(Value::as_u64).unwrap_or(0) as usize;
    if got != want {
        bail!(
            "{}: {got} {what}, its done.json says {want}; rerun the shard",
            f.dir.display()
        );
    }
    Ok(())
}

pub fn merge(args: MergeArgs) -> Result<()> {
    let (found, identity) = shards(&args.dir)?;
    let command = identity
        .get("command")
        .and_then(Value::as_str)
        .unwrap_or_default()
        .to_owned();
    match command.as_str() {
        "eval" => merge_eval(&args.dir, &found, &identity),
        "collect" => merge_collect(&args.dir, &found, &identity),
        other => bail!(
            "{}: shards of {other:?}; only eval and collect are sharded",
            args.dir.display()
        ),
    }
}

fn merge_eval(dir: &Path, found: &[Found], identity: &Value) -> Result<()> {
    let lists_bytes = std::fs::read(found[0].dir.join(EPISODES_FILE))
        .with_context(|| format!("cannot read {}", found[0].dir.join(EPISODES_FILE).display()))?;
    let seeds = found[0].done.get("seeds").cloned().unwrap_or(Value::Null);
    for f in found {
        if std::fs::read(f.dir.join(EPISODES_FILE)).ok().as_deref() != Some(&lists_bytes[..]) {
            bail!(
                "{}: its episode lists differ from shard 0's",
                f.dir.display()
            );
        }
        if f.done.get("seeds") != Some(&seeds) {
            bail!(
                "{}: run with other seeds than shard 0 ({seeds})",
                f.dir.display()
            );
        }
    }
    let lists: EpisodeLists = serde_json::from_slice(&lists_bytes).context("episodes.json")?;
    let seeds: Vec<u64> = serde_json::from_value(seeds).context("done.json seeds")?;
    let order: BTreeMap<&str, usize> = lists
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.id.as_str(), i))
        .collect();
    let mut records: Vec<EpisodeRecord> = Vec::new();
    for f in found {
        let rs = read_records(&f.dir.join(RECORDS_FILE))?;
        check_count(f, "records", rs.len())?;
        records.extend(rs);
    }
    if records.len() != seeds.len() * lists.episodes.len() {
        bail!(
            "the shards hold {} records, {} seeds x {} episodes want {}",
            records.len(),
            seeds.len(),
            lists.episodes.len(),
            seeds.len() * lists.episodes.len()
        );
    }
    let at = |r: &EpisodeRecord| {
        order
            .get(r.episode_id.as_str())
            .copied()
            .unwrap_or(usize::MAX)
    };
    // The unsharded run appends seed by seed, each in list order.
    records.sort_by_key(|r| (seeds.iter().position(|s| *s == r.seed), at(r)));
    let run = RunFolder::open(dir, &format!("{} (merge)", holder()), identity)?;
    run.write(EPISODES_FILE, &lists_bytes)?;
    let mut text = String::new();
    for r in &records {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    run.write(RECORDS_FILE, text.as_bytes())?;
    records.sort_by_key(|r| (r.setting, r.seed, at(r)));
    let name = found[0]
        .done
        .get("agent")
        .and_then(Value::as_str)
        .unwrap_or("agent")
        .to_owned();
    let caption = found[0]
        .done
        .get("caption")
        .and_then(Value::as_str)
        .unwrap_or_default()
        .to_owned();
    let mut table = ResultsTable::default();
    table.push(name, Summary::from_records(&records, Judge::DDN)?);
    run.write_results(&table, &caption)?;
    out_raw!("{caption}\n\n{}", table.to_markdown());
    note!(
        "merged {} shards ({} records) into {}",
        found.len(),
        records.len(),
        dir.display()
    );
    Ok(())
}

fn merge_collect(dir: &Path, found: &[Found], identity: &Value) -> Result<()> {
    let _lock = DirLock::acquire(dir, &holder())?;
    let mut all = Vec::new();
    for f in found {
        let ts = read_trajectories(&f.dir.join(TRAJECTORIES_FILE))?;
        check_count(f, "trajectories", ts.len())?;
        all.extend(ts);
    }
    // Ids end in the trajectory's index (`train/000042`): the unsharded order.
    let index = |id: &str| -> u64 {
        id.rsplit('/')
            .next()
            .and_then(|k| k.parse().ok())
            .unwrap_or(u64::MAX)
    };
    all.sort_by_key(|t| index(&t.id));
    check_identity(dir, identity)?;
    write_trajectories(&dir.join(TRAJECTORIES_FILE), &all)?;
    out!(
        "merged {} shards ({} trajectories) into {}",
        found.len(),
        all.len(),
        dir.join(TRAJECTORIES_FILE).display()
    );
    Ok(())
}
