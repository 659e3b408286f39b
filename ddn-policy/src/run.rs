//! The evaluation run folder: one owner for its layout, its writes and its resume rules.
//!
//! ```text
//! DIR/.ddn-lock      advisory lock: one process writes the folder at a time
//! DIR/run.json       what produced the folder (command, agent, settings, dataset, version)
//! DIR/episodes.json  the fixed episode lists, drawn once
//! DIR/records.jsonl  one judged episode per line, appended and synced per batch
//! DIR/results.{md,csv,json}  the table
//! ```
//!
//! A rerun with the same identity resumes; one with any field different is refused, naming
//! the field. A torn last record (a run killed mid-write) is cut away; a second record for
//! the same (seed, episode) is an error, never counted twice.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use ddn_dataset::Dataset;
use ddn_dataset::io::{DirLock, check_identity, write_atomic};
use ddn_metrics::{EpisodeRecord, ResultsTable};

use crate::episodes::{EpisodeListConfig, EpisodeLists, HouseSet, make_episode_lists};
use crate::error::{PolicyError, Result};

/// The fixed episode lists of a run folder.
pub const EPISODES_FILE: &str = "episodes.json";
/// The per-episode records of a run folder.
pub const RECORDS_FILE: &str = "records.jsonl";

/// A locked evaluation run folder (see the [module docs](self)).
#[derive(Debug)]
pub struct RunFolder {
    lock: DirLock,
}

impl RunFolder {
    /// Creates and locks `dir` for `holder` (the command line, shown to a second process),
    /// then writes or checks its identity.
    pub fn open(dir: &Path, holder: &str, identity: &serde_json::Value) -> Result<RunFolder> {
        let lock = DirLock::acquire(dir, holder)?;
        check_identity(dir, identity)?;
        Ok(RunFolder { lock })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        self.lock.dir()
    }

    /// A file of the folder.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir().join(name)
    }

    /// Writes a file of the folder atomically.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        Ok(write_atomic(&self.path(name), bytes)?)
    }

    /// The folder's episode lists: read back if drawn before (and drawn with `cfg`), else
    /// drawn now and written. Returns whether they were drawn now.
    pub fn episode_lists(
        &self,
        dataset: &Dataset,
        cfg: &EpisodeListConfig,
        houses: &HouseSet,
    ) -> Result<(EpisodeLists, bool)> {
        let path = self.path(EPISODES_FILE);
        if path.exists() {
            let text = std::fs::read_to_string(&path).map_err(|source| PolicyError::Io {
                path: path.clone(),
                source,
            })?;
            let lists: EpisodeLists =
                serde_json::from_str(&text).map_err(|e| PolicyError::Json {
                    path: path.clone(),
                    line: e.line(),
                    message: format!("not an episode list written by ddn: {e}"),
                })?;
            if lists.config != *cfg {
                return Err(PolicyError::Episodes(format!(
                    "{} was drawn with other settings (episodes {}, houses {}, dataset {}); use another folder",
                    path.display(),
                    lists.config.per_setting,
                    lists.config.houses_per_split,
                    lists.config.dataset
                )));
            }
            return Ok((lists, false));
        }
        let lists = make_episode_lists(dataset, cfg, houses)?;
        let text = serde_json::to_string(&lists).map_err(|e| PolicyError::Json {
            path: path.clone(),
            line: 0,
            message: e.to_string(),
        })?;
        self.write(EPISODES_FILE, text.as_bytes())?;
        Ok((lists, true))
    }

    /// The folder's record log, opened for appending.
    pub fn records(&self) -> Result<RecordLog> {
        RecordLog::open(&self.path(RECORDS_FILE))
    }

    /// Writes the table as `results.md` (under `caption`), `results.csv` and `results.json`.
    pub fn write_results(&self, table: &ResultsTable, caption: &str) -> Result<()> {
        let md = format!("{caption}\n\n{}", table.to_markdown());
        self.write("results.md", md.as_bytes())?;
        self.write("results.csv", table.to_csv().as_bytes())?;
        self.write("results.json", table.to_json()?.as_bytes())
    }
}

/// An append-only log of episode records, one JSON line each, keyed by (seed, episode id).
#[derive(Debug)]
pub struct RecordLog {
    path: PathBuf,
    records: Vec<EpisodeRecord>,
    /// (seed, episode id) → 1-based line.
    lines: HashMap<(u64, String), usize>,
    /// The 1-based line the next appended record gets.
    next_line: usize,
    /// The file ends in a complete record without its newline (edited by hand): the next
    /// append starts with one, so two records never share a line.
    needs_newline: bool,
}

impl RecordLog {
    /// Reads `path` (missing: empty). A torn last line (a run killed mid-write) is dropped
    /// and the file cut back to the last complete record; any other bad line, and any
    /// second record of a (seed, episode), is an error naming the line.
    pub fn open(path: &Path) -> Result<RecordLog> {
        let mut log = RecordLog {
            path: path.to_owned(),
            records: Vec::new(),
            lines: HashMap::new(),
            next_line: 1,
            needs_newline: false,
        };
        if !path.exists() {
            return Ok(log);
        }
        let io = |source| PolicyError::Io {
            path: path.to_owned(),
            source,
        };
        let text = std::fs::read_to_string(path).map_err(io)?;
        let mut good_bytes = 0u64;
        let lines: Vec<&str> = text.split_inclusive('\n').collect();
        let n = lines.len();
        for (i, raw) in lines.iter().enumerate() {
            let line = raw.trim_end_matches('\n');
            if line.trim().is_empty() {
                good_bytes += raw.len() as u64;
                log.next_line = i + 2;
                log.needs_newline = !raw.ends_with('\n');
                continue;
            }
            match serde_json::from_str::<EpisodeRecord>(line) {
                Ok(r) => {
                    log.insert(r, i + 1)?;
                    good_bytes += raw.len() as u64;
                    log.next_line = i + 2;
                    log.needs_newline = !raw.ends_with('\n');
                }
                // Only an unterminated last line can be a torn write.
                Err(e) if i + 1 == n && !raw.ends_with('\n') => {
                    eprintln!(
                        "note: {}: dropping a torn last record ({e})",
                        path.display()
                    );
                    let f = std::fs::OpenOptions::new()
                        .write(true)
                        .open(path)
                        .map_err(io)?;
                    f.set_len(good_bytes).map_err(io)?;
                }
                Err(e) => {
                    return Err(PolicyError::Json {
                        path: path.to_owned(),
                        line: i + 1,
                        message: format!("not an episode record: {e}"),
                    });
                }
            }
        }
        Ok(log)
    }

    fn insert(&mut self, r: EpisodeRecord, line: usize) -> Result<()> {
        let key = (r.seed, r.episode_id.clone());
        if let Some(&first) = self.lines.get(&key) {
            return Err(PolicyError::DuplicateRecord {
                path: self.path.clone(),
                line,
                first,
                episode: key.1,
                seed: key.0,
            });
        }
        self.lines.insert(key, line);
        self.records.push(r);
        Ok(())
    }

    /// Whether (seed, episode) is recorded.
    pub fn contains(&self, seed: u64, episode: &str) -> bool {
        self.lines.contains_key(&(seed, episode.to_owned()))
    }

    /// Removes the records of episodes the simulator failed ([`EpisodeRecord::failure`]), so
    /// the next evaluation runs them again; the file is rewritten atomically. Returns how many
    /// were removed.
    pub fn drop_failed(&mut self) -> Result<usize> {
        let n = self.records.iter().filter(|r| r.failure.is_some()).count();
        if n == 0 {
            return Ok(0);
        }
        let mut text = String::new();
        for r in self.records.iter().filter(|r| r.failure.is_none()) {
            text.push_str(&serde_json::to_string(r).map_err(|e| PolicyError::Json {
                path: self.path.clone(),
                line: 0,
                message: e.to_string(),
            })?);
            text.push('\n');
        }
        ddn_dataset::io::write_atomic(&self.path, text.as_bytes())
            .map_err(|e| PolicyError::Episodes(e.to_string()))?;
        *self = RecordLog::open(&self.path)?;
        Ok(n)
    }

    /// Every record, in file order.
    pub fn records(&self) -> &[EpisodeRecord] {
        &self.records
    }

    /// Appends `batch` and syncs it to disk. A record already in the log is refused.
    pub fn append(&mut self, batch: Vec<EpisodeRecord>) -> Result<()> {
        let mut text = String::new();
        if self.needs_newline {
            text.push('\n');
        }
        let first_line = self.next_line;
        let n = batch.len();
        for (k, r) in batch.into_iter().enumerate() {
            text.push_str(&serde_json::to_string(&r).map_err(|e| PolicyError::Json {
                path: self.path.clone(),
                line: first_line + k,
                message: e.to_string(),
            })?);
            text.push('\n');
            self.insert(r, first_line + k)?;
        }
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| PolicyError::Io {
                path: dir.to_owned(),
                source,
            })?;
        }
        let io = |source| PolicyError::Io {
            path: self.path.clone(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .map_err(io)?;
        file.write_all(text.as_bytes())
            .and_then(|_| file.sync_data())
            .map_err(io)?;
        self.next_line += n;
        self.needs_newline = false;
        Ok(())
    }
}

/// Reads a records file (see [`RecordLog::open`]).
pub fn read_records(path: &Path) -> Result<Vec<EpisodeRecord>> {
    Ok(RecordLog::open(path)?.records)
}
