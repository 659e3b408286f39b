//! The official DDN dataset folder: loading with every check, and export in the same layout.
//!
//! The layout (from the DDN repository's `dataset/` folder):
//!
//! | file | content |
//! | --- | --- |
//! | `instruction.json` | WG: demand → satisfying object types |
//! | `answer.json` | the inverse: object type → demands |
//! | `instruction_small.json` (+ `answer_small.json`) | seen instructions (policy training) |
//! | `instruction_unseen.json` (+ `answer_unseen.json`) | unseen instructions (navigation tests) |
//! | `instruction_{train,val,test}_check.json` | attribute-module splits |
//! | `LGO_all.json` | LG: demand → ten free-text object names |
//!
//! The `answer_*` files are checked when present; all others are required, and
//! `instruction.json` and each split file must list at least one demand.

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::dataset::{Dataset, Demand, DemandId, Quirk, Split, Splits};
use crate::error::{DatasetError, Result};
use crate::io::write_atomic;
use crate::json::{self, OrderedMap};
use crate::object::ObjectType;

/// The WG file.
pub const INSTRUCTION_FILE: &str = "instruction.json";
/// The inverse WG file.
pub const ANSWER_FILE: &str = "answer.json";
/// The LG file.
pub const LG_FILE: &str = "LGO_all.json";

/// The file that lists the members of `split`, and its optional inverse file.
pub const fn split_files(split: Split) -> (&'static str, Option<&'static str>) {
    match split {
        Split::Seen => ("instruction_small.json", Some("answer_small.json")),
        Split::Unseen => ("instruction_unseen.json", Some("answer_unseen.json")),
        Split::AttributeTrain => ("instruction_train_check.json", None),
        Split::AttributeVal => ("instruction_val_check.json", None),
        Split::AttributeTest => ("instruction_test_check.json", None),
    }
}

/// What loading found besides the dataset itself.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct LoadReport {
    /// The files read.
    pub files: Vec<PathBuf>,
    /// (demand, type) pairs as listed in `instruction.json`, repeats included.
    pub listed_pairs: usize,
    /// Every soft problem found, with the offending entry.
    pub quirks: Vec<Quirk>,
}

type WgMap = Vec<(String, Vec<ObjectType>)>;

/// Reads a file of the shape `{"demand": ["Type", ...], ...}`, resolving type names with
/// the exact position of any unknown one.
fn read_wg(path: &Path) -> Result<(String, WgMap)> {
    let text = json::read(path)?;
    let raw: OrderedMap<String, Vec<String>> = json::parse(path, &text)?;
    let mut out = Vec::with_capacity(raw.0.len());
    let mut cursor = 0;
    for (demand, names) in raw.0 {
        // Keys come in file order, so each search starts where the previous key was found.
        let key_at = json::find_json_string(&text, cursor, &demand);
        cursor = key_at.unwrap_or(cursor);
        let mut types = Vec::with_capacity(names.len());
        for name in names {
            match ObjectType::parse(&name) {
                Ok(t) => types.push(t),
                Err(_) => {
                    let (line, column) = key_at
                        .and_then(|k| json::find_json_string(&text, k + demand.len(), &name))
                        .map_or((0, 0), |at| json::line_col(&text, at));
                    return Err(DatasetError::UnknownObjectInFile {
                        path: path.to_owned(),
                        line,
                        column,
                        context: format!("demand {demand:?}"),
                        suggestions: ObjectType::suggestions(&name),
                        name,
                    });
                }
            }
        }
        out.push((demand, types));
    }
    Ok((text, out))
}

/// Loads an official-layout dataset folder, checking that `instruction.json` and every split
/// file list at least one demand, that `answer.json` is the inverse of `instruction.json`,
/// that every split file agrees with `instruction.json`, and collecting
/// the quirks (repeated objects, empty or repeated LG names, LG entries without WG, split
/// overlaps across families, stray spaces in LG names, which are trimmed).
pub fn load(dir: impl AsRef<Path>) -> Result<(Dataset, LoadReport)> {
    let dir = dir.as_ref();
    if !dir.is_dir() {
        return Err(DatasetError::Io {
            path: dir.to_owned(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "not a folder of the official DDN layout (instruction.json, answer.json, LGO_all.json, ...)",
            ),
        });
    }
    let mut report = LoadReport::default();

    let wg_path = dir.join(INSTRUCTION_FILE);
    let (wg_text, wg) = read_wg(&wg_path)?;
    report.files.push(wg_path.clone());
    if wg.is_empty() {
        return Err(DatasetError::Empty {
            path: wg_path,
            message: "lists no demand; a dataset needs at least one".into(),
        });
    }

    let mut demands = Vec::with_capacity(wg.len());
    for (text, objects) in &wg {
        report.listed_pairs += objects.len();
        let mut kept: Vec<ObjectType> = Vec::with_capacity(objects.len());
        for o in objects {
            if kept.contains(o) {
                report.quirks.push(Quirk::DuplicateObject {
                    location: format!(
                        "{}:{}",
                        wg_path.display(),
                        json::line_of_json_string(&wg_text, text)
                    ),
                    demand: text.clone(),
                    object: *o,
                });
            } else {
                kept.push(*o);
            }
        }
        if kept.is_empty() {
            return Err(DatasetError::Inconsistent {
                path: wg_path.clone(),
                line: json::line_of_json_string(&wg_text, text),
                message: format!("demand {text:?} lists no object type"),
            });
        }
        demands.push(Demand {
            text: text.clone(),
            objects: kept,
            lg: Vec::new(),
        });
    }
    let by_text: std::collections::HashMap<String, usize> = demands
        .iter()
        .enumerate()
        .map(|(i, d)| (d.text.clone(), i))
        .collect();

    // answer.json must be the exact inverse (as sets: the repeated CounterTop of
    // "I need a workspace." is listed once there).
    let answer_path = dir.join(ANSWER_FILE);
    check_inverse(&answer_path, &demands, None, &mut report)?;

    // Splits.
    let mut members = Vec::new();
    for split in Split::ALL {
        let (file, answer) = split_files(split);
        let path = dir.join(file);
        let (text, map) = read_wg(&path)?;
        report.files.push(path.clone());
        if map.is_empty() {
            return Err(empty_split(path, split));
        }
        let mut ids = Vec::with_capacity(map.len());
        for (demand, objects) in &map {
            let line = || json::line_of_json_string(&text, demand);
            let Some(&i) = by_text.get(demand.as_str()) else {
                return Err(DatasetError::Inconsistent {
                    path: path.clone(),
                    line: line(),
                    message: format!(
                        "the {split} split names demand {demand:?}, which {INSTRUCTION_FILE} does not have"
                    ),
                });
            };
            let listed: BTreeSet<ObjectType> = objects.iter().copied().collect();
            let truth: BTreeSet<ObjectType> = demands[i].objects.iter().copied().collect();
            if listed != truth {
                return Err(DatasetError::Inconsistent {
                    path: path.clone(),
                    line: line(),
                    message: format!(
                        "demand {demand:?} lists {} here but {} in {INSTRUCTION_FILE}",
                        join(&listed),
                        join(&truth)
                    ),
                });
            }
            ids.push(DemandId(i as u32));
        }
        if let Some(answer) = answer {
            let answer_path = dir.join(answer);
            if answer_path.exists() {
                check_inverse(&answer_path, &demands, Some(&ids), &mut report)?;
            }
        }
        members.push((split, ids));
    }

    // LG: trim, drop repeats, set orphans aside.
    let lg_path = dir.join(LG_FILE);
    let lg_text = json::read(&lg_path)?;
    let lg: OrderedMap<String, Vec<String>> = json::parse(&lg_path, &lg_text)?;
    report.files.push(lg_path);
    let mut trimmed = 0;
    let mut orphans = Vec::new();
    let mut has_lg = vec![false; demands.len()];
    for (demand, names) in lg.0 {
        let mut kept: Vec<String> = Vec::with_capacity(names.len());
        let mut lower = HashSet::new();
        for n in names {
            let t = n.trim();
            if t.len() != n.len() {
                trimmed += 1;
            }
            if t.is_empty() {
                continue;
            }
            if !lower.insert(t.to_lowercase()) {
                report.quirks.push(Quirk::DuplicateLgName {
                    demand: demand.clone(),
                    name: t.to_owned(),
                });
                continue;
            }
            kept.push(t.to_owned());
        }
        match by_text.get(demand.as_str()) {
            Some(&i) => {
                has_lg[i] = true;
                demands[i].lg = kept;
            }
            None => orphans.push((demand, kept)),
        }
    }
    if trimmed > 0 {
        report.quirks.push(Quirk::LgTrimmed { count: trimmed });
    }
    for (d, has) in demands.iter().zip(&has_lg) {
        if !has {
            report.quirks.push(Quirk::WgWithoutLg {
                demand: d.text.clone(),
            });
        }
    }

    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let dataset = Dataset::new(name, demands, orphans, Splits::new(members))?;
    report.quirks.extend(dataset.quirks());
    Ok((dataset, report))
}

fn empty_split(path: PathBuf, split: Split) -> DatasetError {
    DatasetError::Empty {
        path,
        message: format!(
            "the {split} split lists no demand; each of the five splits needs at least one"
        ),
    }
}

/// Checks that the answer file at `path` is the inverse of the WG mapping restricted to
/// `subset` (all demands when `None`).
fn check_inverse(
    path: &Path,
    demands: &[Demand],
    subset: Option<&[DemandId]>,
    report: &mut LoadReport,
) -> Result<()> {
    let text = json::read(path)?;
    let raw: OrderedMap<String, Vec<String>> = json::parse(path, &text)?;
    report.files.push(path.to_owned());
    let mut answer = Vec::with_capacity(raw.0.len());
    for (name, listed) in raw.0 {
        let t = ObjectType::parse(&name).map_err(|_| {
            let (line, column) = json::find_json_string(&text, 0, &name)
                .map_or((0, 0), |at| json::line_col(&text, at));
            DatasetError::UnknownObjectInFile {
                path: path.to_owned(),
                line,
                column,
                context: "a key".to_owned(),
                suggestions: ObjectType::suggestions(&name),
                name: name.clone(),
            }
        })?;
        answer.push((t, listed));
    }
    let ids: Vec<usize> = match subset {
        Some(s) => s.iter().map(|i| i.index()).collect(),
        None => (0..demands.len()).collect(),
    };
    let mut truth: Vec<BTreeSet<&str>> = vec![BTreeSet::new(); crate::NUM_OBJECT_TYPES];
    for i in ids {
        for o in &demands[i].objects {
            truth[o.index()].insert(demands[i].text.as_str());
        }
    }
    let mut listed_types = BTreeSet::new();
    for (t, listed) in &answer {
        listed_types.insert(*t);
        let listed: BTreeSet<&str> = listed.iter().map(String::as_str).collect();
        let want = &truth[t.index()];
        if &listed != want {
            let extra: Vec<&&str> = listed.difference(want).take(3).collect();
            let missing: Vec<&&str> = want.difference(&listed).take(3).collect();
            return Err(DatasetError::Inconsistent {
                path: path.to_owned(),
                line: json::line_of_json_string(&text, t.as_str()),
                message: format!(
                    "{t} is not the inverse of the instruction file: it lists {} demands, the instructions give {}; extra {extra:?}, missing {missing:?}",
                    listed.len(),
                    want.len()
                ),
            });
        }
    }
    if let Some(t) = crate::ObjectType::ALL
        .iter()
        .find(|t| !truth[t.index()].is_empty() && !listed_types.contains(t))
    {
        return Err(DatasetError::Inconsistent {
            path: path.to_owned(),
            line: 0,
            message: format!(
                "{t} satisfies {} demands but has no entry",
                truth[t.index()].len()
            ),
        });
    }
    Ok(())
}

fn join(set: &BTreeSet<ObjectType>) -> String {
    let v: Vec<&str> = set.iter().map(|t| t.as_str()).collect();
    format!("[{}]", v.join(", "))
}

/// The files [`export`] writes, in the order it writes them.
pub fn file_names() -> Vec<&'static str> {
    let mut v = vec![INSTRUCTION_FILE, ANSWER_FILE];
    for split in Split::ALL {
        let (file, answer) = split_files(split);
        v.push(file);
        v.extend(answer);
    }
    v.push(LG_FILE);
    v
}

/// Writes `dataset` in the official layout into `dir` (created if needed), every file
/// written to a temporary name and renamed, so a reader never sees half a file. Returns the
/// files written. A dataset with an empty split is refused before anything is written:
/// [`load`] would refuse the folder.
pub fn export(dataset: &Dataset, dir: impl AsRef<Path>) -> Result<Vec<PathBuf>> {
    let dir = dir.as_ref();
    if let Some(split) = Split::ALL
        .into_iter()
        .find(|s| dataset.splits().get(*s).is_empty())
    {
        return Err(empty_split(dir.join(split_files(split).0), split));
    }
    std::fs::create_dir_all(dir).map_err(|source| DatasetError::Io {
        path: dir.to_owned(),
        source,
    })?;
    let mut written = Vec::new();
    let all: Vec<DemandId> = dataset.ids().collect();
    let mut put = |file: &str, value: &serde_json::Value| -> Result<()> {
        let path = dir.join(file);
        write_json_atomic(&path, value)?;
        written.push(path);
        Ok(())
    };
    put(INSTRUCTION_FILE, &wg_json(dataset, &all))?;
    put(ANSWER_FILE, &answer_json(dataset, &all))?;
    for split in Split::ALL {
        let (file, answer) = split_files(split);
        let ids = dataset.splits().get(split);
        put(file, &wg_json(dataset, ids))?;
        if let Some(answer) = answer {
            put(answer, &answer_json(dataset, ids))?;
        }
    }
    let mut lg = serde_json::Map::new();
    for d in dataset.demands() {
        lg.insert(d.text.clone(), serde_json::json!(d.lg));
    }
    for (text, names) in dataset.lg_orphans() {
        lg.insert(text.clone(), serde_json::json!(names));
    }
    put(LG_FILE, &serde_json::Value::Object(lg))?;
    Ok(written)
}

fn wg_json(dataset: &Dataset, ids: &[DemandId]) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for id in ids {
        let d = dataset.demand(*id);
        m.insert(d.text.clone(), serde_json::json!(d.objects));
    }
    serde_json::Value::Object(m)
}

fn answer_json(dataset: &Dataset, ids: &[DemandId]) -> serde_json::Value {
    let mut by_type: Vec<Vec<&str>> = vec![Vec::new(); crate::NUM_OBJECT_TYPES];
    for id in ids {
        let d = dataset.demand(*id);
        for o in &d.objects {
            by_type[o.index()].push(d.text.as_str());
        }
    }
    let mut m = serde_json::Map::new();
    for t in ObjectType::ALL {
        if !by_type[t.index()].is_empty() {
            m.insert(t.as_str().to_owned(), serde_json::json!(by_type[t.index()]));
        }
    }
    serde_json::Value::Object(m)
}

/// Writes `value` as JSON with four-space indentation (the official files' style) to a
/// temporary file beside `path`, then renames it over `path`.
pub fn write_json_atomic(path: &Path, value: &impl Serialize) -> Result<()> {
    let mut buf = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut buf, fmt);
    value
        .serialize(&mut ser)
        .map_err(|e| DatasetError::Invalid(format!("{}: {e}", path.display())))?;
    buf.push(b'\n');
    write_atomic(path, &buf)
}
