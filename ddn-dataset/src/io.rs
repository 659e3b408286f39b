//! Atomic file writes, one implementation for every crate that writes files.

use std::path::Path;

use crate::error::{DatasetError, Result};

/// Writes `bytes` to a temporary file beside `path`, syncs it, then renames it over `path`:
/// readers see the old file or the new one, never a part, and a crash leaves at most a
/// hidden `.NAME.tmpPID` file behind.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// [`write_atomic`] of what `write` writes, through a buffer: a large file need not be held
/// in memory whole. An error of `write` leaves `path` as it was (the temporary file is
/// removed).
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<()> {
    use std::io::Write;
    let io = |source| DatasetError::Io {
        path: path.to_owned(),
        source,
    };
    let file_name = path
        .file_name()
        .map_or_else(|| "out".to_owned(), |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(".{file_name}.tmp{}", std::process::id()));
    let written = (|| {
        let f = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
        write(&mut w)?;
        w.flush()?;
        let f = w
            .into_inner()
            .map_err(std::io::IntoInnerError::into_error)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    std::fs::rename(&tmp, path).map_err(io)
}

/// The lock file of a run folder.
pub const LOCK_FILE: &str = ".ddn-lock";
/// The identity file of a run folder.
pub const IDENTITY_FILE: &str = "run.json";

/// An advisory lock on a run folder: one process writes a folder at a time. The operating
/// system drops the lock when the process ends, however it ends (kill -9 included), so a
/// stale lock file never blocks a resume.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
    dir: std::path::PathBuf,
}

impl DirLock {
    /// Creates `dir` if needed and locks it, writing `holder` (who is running, e.g. the
    /// command line) into the lock file with the process id and the time. A folder held by
    /// another process is [`DatasetError::Locked`], naming that holder.
    pub fn acquire(dir: &Path, holder: &str) -> Result<DirLock> {
        use std::io::{Read, Seek, Write};
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| DatasetError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                // The holder writes its line right after it takes the lock: a reader that
                // comes in between finds the file empty (or half written), so it waits a
                // little for the whole line before naming the holder.
                let mut text = String::new();
                for _ in 0..50 {
                    text.clear();
                    let _ = file.rewind();
                    let _ = file.read_to_string(&mut text);
                    if is_holder_line(&text) {
                        break;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                let holder = text.trim();
                return Err(DatasetError::Locked {
                    dir: dir.to_owned(),
                    holder: if holder.is_empty() {
                        "holder unknown".to_owned()
                    } else {
                        holder.to_owned()
                    },
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
        }
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let text = format!(
            "pid {}, `{}`, since unix time {since}",
            std::process::id(),
            shorten(holder, 200)
        );
        file.set_len(0).map_err(io(&path))?;
        file.rewind().map_err(io(&path))?;
        file.write_all(text.as_bytes()).map_err(io(&path))?;
        file.flush().map_err(io(&path))?;
        Ok(DirLock {
            _file: file,
            dir: dir.to_owned(),
        })
    }

    /// The locked folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

/// Whether a lock file holds a whole holder line (`pid N, `...`, since unix time T`).
fn is_holder_line(text: &str) -> bool {
    text.starts_with("pid ")
        && text
            .rsplit_once("since unix time ")
            .is_some_and(|(_, t)| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit()))
}

/// Records what produced a run folder, or checks it: the first run writes `identity` as JSON
/// to `dir/run.json`; a later run with any field different (compared key by key, nested
/// objects by their dotted path) is refused with [`DatasetError::IdentityMismatch`] naming
/// the first field that differs. Call it before any work that writes into the folder.
pub fn check_identity(dir: &Path, identity: &serde_json::Value) -> Result<()> {
    let path = dir.join(IDENTITY_FILE);
    if !path.exists() {
        let text = serde_json::to_string_pretty(identity)
            .map_err(|e| DatasetError::Invalid(format!("{}: {e}", path.display())))?;
        return write_atomic(&path, format!("{text}\n").as_bytes());
    }
    let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Io {
        path: path.clone(),
        source,
    })?;
    let was: serde_json::Value = serde_json::from_str(&text).map_err(|e| DatasetError::Json {
        path: path.clone(),
        line: e.line(),
        column: e.column(),
        message: format!("not a run identity written by ddn: {e}"),
    })?;
    match first_difference("", &was, identity) {
        None => Ok(()),
        Some((field, was, now)) => Err(DatasetError::IdentityMismatch {
            path,
            field,
            was,
            now,
        }),
    }
}

fn first_difference(
    at: &str,
    was: &serde_json::Value,
    now: &serde_json::Value,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    let name = |k: &str| {
        if at.is_empty() {
            k.to_owned()
        } else {
            format!("{at}.{k}")
        }
    };
    match (was, now) {
        (Value::Object(a), Value::Object(b)) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| match (a.get(k), b.get(k)) {
                (Some(x), Some(y)) => first_difference(&name(k), x, y),
                (x, y) => Some((name(k), show(x), show(y))),
            })
        }
        _ if was == now => None,
        _ => Some((
            if at.is_empty() {
                "identity".to_owned()
            } else {
                at.to_owned()
            },
            show(Some(was)),
            show(Some(now)),
        )),
    }
}

fn show(v: Option<&serde_json::Value>) -> String {
    v.map_or_else(|| "(absent)".to_owned(), |v| shorten(&v.to_string(), 120))
}

/// `text` cut to at most `max` characters, with the number of characters left out, so a
/// message never echoes a megabyte of input.
pub fn shorten(text: &str, max: usize) -> String {
    let n = text.chars().count();
    if n <= max {
        return text.to_owned();
    }
    let head: String = text.chars().take(max).collect();
    format!("{head}… ({} more characters)", n - max)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_holder_line_is_whole_only_with_its_time() {
        assert!(is_holder_line(
            "pid 7, `ddn eval --out x`, since unix time 1797493096"
        ));
        for partial in [
            "",
            "pid 7, `ddn eval",
            "pid 7, `ddn eval`, since unix time ",
            "x",
        ] {
            assert!(!is_holder_line(partial), "{partial:?}");
        }
    }

    #[test]
    fn a_second_lock_is_refused_naming_the_holder() {
        let dir = tempfile::tempdir().unwrap();
        let a = DirLock::acquire(dir.path(), "ddn eval --agent random").unwrap();
        let e = DirLock::acquire(dir.path(), "ddn eval --agent oracle").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("in use by another ddn process"), "{msg}");
        assert!(msg.contains("ddn eval --agent random"), "{msg}");
        assert!(
            msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        drop(a);
        DirLock::acquire(dir.path(), "ddn eval --agent oracle").unwrap();
    }

    #[test]
    fn identity_is_written_once_then_checked_field_by_field() {
        let dir = tempfile::tempdir().unwrap();
        let id = serde_json::json!({"agent": "random", "episodes": {"per_setting": 5}});
        check_identity(dir.path(), &id).unwrap();
        check_identity(dir.path(), &id).unwrap();
        let other = serde_json::json!({"agent": "random", "episodes": {"per_setting": 6}});
        let e = check_identity(dir.path(), &other).unwrap_err().to_string();
        assert!(e.contains("episodes.per_setting = 5"), "{e}");
        assert!(e.contains("episodes.per_setting = 6"), "{e}");
        let more =
            serde_json::json!({"agent": "random", "episodes": {"per_setting": 5}, "size": 64});
        let e = check_identity(dir.path(), &more).unwrap_err().to_string();
        assert!(e.contains("size = (absent)"), "{e}");
    }

    #[test]
    fn long_values_are_cut() {
        assert_eq!(shorten("abc", 3), "abc");
        assert_eq!(shorten("abcdef", 3), "abc… (3 more characters)");
    }

    #[test]
    fn replaces_whole_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        super::write_atomic(&p, b"one").unwrap();
        super::write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
