//! Growing a DDN dataset with a language model, as the paper built its own: demand
//! instructions, the object types among the 109 that satisfy each (WG) and free-form object
//! names (LG), asked of any chat model behind the [`ChatModel`] trait (`ddn dataset
//! generate` gives it an OpenAI-compatible HTTP endpoint).
//!
//! - **Prompts** are ddn's own ([`SYSTEM_PROMPT`], [`request_prompt`]): each request asks
//!   for a batch of instructions around a few object types (rotating through all 109, so the
//!   dataset covers the vocabulary), each with its WG types and ten LG names, as JSON.
//! - **Validation** ([`parse_answer`]): the answer must be JSON (a fenced code block is
//!   accepted), every WG type one of the 109 (spelling and spacing forgiven: `"arm chair"` is
//!   `ArmChair`; anything else is an error that names it), no list empty. A bad answer is asked
//!   again, up to [`GenerateConfig::attempts`] times per batch, then reported with its text.
//! - **Resumable**: every answer, good or bad, goes into a [`ResponseCache`] (JSON lines,
//!   synced per answer) keyed by the request and the attempt, so a rerun asks nothing it has
//!   asked before and yields the same dataset.
//! - The result is a [`Dataset`] with seeded random splits, which
//!   [`crate::official::export`] writes in the official layout.

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, Demand, SplitSizes, Splits};
use crate::error::{DatasetError, Result};
use crate::hash::fnv1a;
use crate::object::ObjectType;

/// One message of a chat.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChatMessage {
    /// `system` or `user`.
    pub role: String,
    /// The text.
    pub content: String,
}

/// Why a chat request gave no answer.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ChatError {
    /// No answer within the timeout.
    #[error("no answer within {0} s")]
    Timeout(u64),
    /// The server answered with an HTTP error.
    #[error("HTTP {status}: {body}")]
    Http {
        /// The status code.
        status: u16,
        /// The start of the body.
        body: String,
    },
    /// The connection failed or was closed before an answer.
    #[error("connection: {0}")]
    Connection(String),
    /// The server's answer is not a chat completion.
    #[error("not a chat completion: {0}")]
    Malformed(String),
}

/// A chat model: messages in, the assistant's text out.
pub trait ChatModel {
    /// A name for the cache key and reports (the model's name).
    fn name(&self) -> &str;

    /// One completion of `messages`.
    fn complete(&self, messages: &[ChatMessage]) -> std::result::Result<String, ChatError>;
}

/// The system prompt of every request.
pub const SYSTEM_PROMPT: &str = "You help build a benchmark for household robots. A person \
states a need in one short first-person sentence (a demand instruction, such as \"I am \
thirsty.\"), and the robot must find an object in the house that meets it. You write such \
instructions and say which objects meet them. Answer with JSON only.";

/// How many instructions, how they are asked for, and how the splits are drawn.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GenerateConfig {
    /// Demands to generate (20..=100,000).
    pub demands: usize,
    /// Instructions asked for per request.
    pub per_request: usize,
    /// Object types a request centres on.
    pub focus_types: usize,
    /// Attempts per request before a bad answer is reported.
    pub attempts: u32,
    /// The seed of the splits.
    pub seed: u64,
}

impl Default for GenerateConfig {
    fn default() -> Self {
        GenerateConfig {
            demands: 200,
            per_request: 10,
            focus_types: 3,
            attempts: 4,
            seed: 0,
        }
    }
}

/// The smallest dataset `generate` makes: every split needs a member.
pub const MIN_DEMANDS: usize = 20;
/// The largest.
pub const MAX_DEMANDS: usize = 100_000;

/// One instruction of an answer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Generated {
    /// The instruction.
    pub text: String,
    /// WG: satisfying types among the 109.
    pub objects: Vec<ObjectType>,
    /// LG: free-form object names.
    pub lg: Vec<String>,
}

/// The user prompt of request `k`: `n` instructions around the focus types.
pub fn request_prompt(k: usize, n: usize, focus: &[ObjectType]) -> String {
    let names: Vec<&str> = ObjectType::ALL.iter().map(|t| t.as_str()).collect();
    let focus: Vec<&str> = focus.iter().map(|t| t.as_str()).collect();
    format!(
        "Batch {k}. Write {n} different demand instructions: needs that objects such as {} \
can meet, in everyday words, without naming the object itself. For each, list every object \
type from the list below that meets the need (at least one), and name ten objects of any \
kind, in or out of the list, that would meet it.\n\n\
Object types: {}.\n\n\
Answer with one JSON object of this form and nothing else:\n\
{{\"demands\": [{{\"instruction\": \"I am thirsty.\", \"objects\": [\"Cup\", \"Mug\"], \
\"language_objects\": [\"glass of water\", \"water bottle\", \"...\"]}}]}}",
        focus.join(", "),
        names.join(", ")
    )
}

/// The answer's JSON, with a Markdown code fence around it removed.
fn strip_fence(text: &str) -> &str {
    let t = text.trim();
    let Some(rest) = t.strip_prefix("```") else {
        return t;
    };
    let rest = rest.trim_start_matches(|c: char| c.is_ascii_alphanumeric());
    rest.strip_suffix("```").unwrap_or(rest).trim()
}

/// A type name as a model may write it: exact, or the same letters ignoring case, spaces,
/// hyphens and underscores (`"arm chair"`, `"Arm-Chair"` → `ArmChair`).
pub fn forgiving_type(name: &str) -> Option<ObjectType> {
    let key = |s: &str| -> String {
        s.chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .map(|c| c.to_ascii_lowercase())
            .collect()
    };
    let k = key(name);
    ObjectType::parse(name.trim())
        .ok()
        .or_else(|| ObjectType::ALL.into_iter().find(|t| key(t.as_str()) == k))
}

/// Parses and validates one answer: what is wrong with it, or its instructions.
pub fn parse_answer(text: &str) -> std::result::Result<Vec<Generated>, String> {
    #[derive(Deserialize)]
    struct Item {
        instruction: String,
        objects: Vec<String>,
        #[serde(default)]
        language_objects: Vec<String>,
    }
    #[derive(Deserialize)]
    struct Answer {
        demands: Vec<Item>,
    }
    let answer: Answer = serde_json::from_str(strip_fence(text)).map_err(|e| {
        format!("not JSON of the form {{\"demands\": [{{\"instruction\", \"objects\", \"language_objects\"}}]}}: {e}")
    })?;
    if answer.demands.is_empty() {
        return Err("the demands list is empty".into());
    }
    let mut out = Vec::with_capacity(answer.demands.len());
    for (i, item) in answer.demands.into_iter().enumerate() {
        let text = item.instruction.trim().to_owned();
        if text.is_empty() {
            return Err(format!("demands[{i}] has an empty instruction"));
        }
        if item.objects.is_empty() {
            return Err(format!("demands[{i}] ({text:?}) lists no object type"));
        }
        let mut objects = Vec::new();
        for name in &item.objects {
            let t = forgiving_type(name).ok_or_else(|| {
                let near = ObjectType::suggestions(name);
                format!(
                    "demands[{i}] ({text:?}) names {name:?}, which is not one of the 109 object types{}",
                    if near.is_empty() {
                        String::new()
                    } else {
                        format!(" (nearest: {})", near.join(", "))
                    }
                )
            })?;
            if !objects.contains(&t) {
                objects.push(t);
            }
        }
        let lg: Vec<String> = item
            .language_objects
            .iter()
            .map(|s| s.trim().to_owned())
            .filter(|s| !s.is_empty() && s != "...")
            .collect();
        if lg.is_empty() {
            return Err(format!("demands[{i}] ({text:?}) names no language objects"));
        }
        out.push(Generated { text, objects, lg });
    }
    Ok(out)
}

/// One cached answer: what was asked (its key) and what came back.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Cached {
    key: String,
    attempt: u32,
    /// The answer's text, or the reason there was none.
    answer: std::result::Result<String, String>,
}

/// Every answer of a generation, in a JSON-lines file synced after each one, so a killed run
/// resumes without asking again. A torn last line is cut off the file when it is opened.
#[derive(Debug)]
pub struct ResponseCache {
    path: PathBuf,
    entries: HashMap<(String, u32), std::result::Result<String, String>>,
    /// The file ends in a torn line (a killed run): the next answer starts a line of its own.
    needs_newline: bool,
}

impl ResponseCache {
    /// Opens (or starts) the cache at `path`.
    pub fn open(path: &Path) -> Result<ResponseCache> {
        let mut entries = HashMap::new();
        let mut needs_newline = false;
        if path.exists() {
            let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
                path: path.to_owned(),
                source,
            })?;
            // A complete last line without its newline (edited by hand) needs one before
            // the next answer; a torn last line (a killed run) is cut off the file.
            let io = |source| DatasetError::Io {
                path: path.to_owned(),
                source,
            };
            let raw: Vec<&str> = text.split_inclusive('\n').collect();
            let mut start = 0usize;
            for (i, r) in raw.iter().enumerate() {
                let line = r.trim_end_matches('\n');
                let last_torn = i + 1 == raw.len() && !r.ends_with('\n');
                needs_newline = last_torn;
                if !line.trim().is_empty() {
                    match serde_json::from_str::<Cached>(line) {
                        Ok(c) => {
                            entries.insert((c.key, c.attempt), c.answer);
                        }
                        Err(_) if last_torn => {
                            let f = std::fs::OpenOptions::new()
                                .write(true)
                                .open(path)
                                .map_err(io)?;
                            f.set_len(start as u64).map_err(io)?;
                            needs_newline = false;
                        }
                        Err(e) => {
                            return Err(DatasetError::Json {
                                path: path.to_owned(),
                                line: i + 1,
                                column: e.column(),
                                message: format!("not a cached answer: {e}"),
                            });
                        }
                    }
                }
                start += r.len();
            }
        }
        Ok(ResponseCache {
            path: path.to_owned(),
            entries,
            needs_newline,
        })
    }

    /// Answers held.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    fn get(&self, key: &str, attempt: u32) -> Option<&std::result::Result<String, String>> {
        self.entries.get(&(key.to_owned(), attempt))
    }

    fn put(
        &mut self,
        key: &str,
        attempt: u32,
        answer: std::result::Result<String, String>,
    ) -> Result<()> {
        let line = serde_json::to_string(&Cached {
            key: key.to_owned(),
            attempt,
            answer: answer.clone(),
        })
        .map_err(|e| DatasetError::Invalid(e.to_string()))?;
        let io = |source| DatasetError::Io {
            path: self.path.clone(),
            source,
        };
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .map_err(io)?;
        let text = format!("{}{line}\n", if self.needs_newline { "\n" } else { "" });
        f.write_all(text.as_bytes())
            .and_then(|()| f.sync_data())
            .map_err(io)?;
        self.needs_newline = false;
        self.entries.insert((key.to_owned(), attempt), answer);
        Ok(())
    }
}

/// What a generation asked and got.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct GenerateReport {
    /// Requests sent to the model in this run.
    pub asked: usize,
    /// Answers taken from the cache.
    pub cached: usize,
    /// Answers that were bad (not JSON, unknown types, ...) or missing, and asked again.
    pub retried: usize,
    /// Instructions dropped because an earlier answer had them already.
    pub duplicates: usize,
}

/// The splits of `n` generated demands: the bundled dataset's proportions (seen 200 and
/// unseen 300 of 2,000, the rest 70 / 10 / 20 % for the attribute module), at least one each.
pub fn split_sizes(n: usize) -> SplitSizes {
    SplitSizes {
        seen: (n / 10).max(1),
        unseen: (n * 3 / 20).max(1),
        attribute_per_mille: SplitSizes::BUNDLED.attribute_per_mille,
    }
}

/// Asks `model` for `cfg.demands` instructions and builds the dataset `name` from them.
///
/// Request `k` is the same text on every run (it centres on types `k·f .. k·f + f` of the
/// 109, in order), and its answer for attempt `a` is looked up in `cache` before the model
/// is asked, so a rerun resumes where a killed one stopped and gives the same dataset. A
/// request whose answer is bad `cfg.attempts` times in a row is an error that quotes the
/// last answer. `progress(done, total)` is called after each request.
pub fn generate(
    model: &dyn ChatModel,
    cfg: &GenerateConfig,
    name: &str,
    cache: &mut ResponseCache,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Dataset, GenerateReport)> {
    if !(MIN_DEMANDS..=MAX_DEMANDS).contains(&cfg.demands) {
        return Err(DatasetError::Invalid(format!(
            "demands = {} is not in {MIN_DEMANDS}..={MAX_DEMANDS}",
            cfg.demands
        )));
    }
    if cfg.per_request == 0 || cfg.focus_types == 0 || cfg.attempts == 0 {
        return Err(DatasetError::Invalid(
            "per_request, focus_types and attempts must be at least 1".into(),
        ));
    }
    let mut report = GenerateReport::default();
    let mut demands: Vec<Demand> = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    // Requests beyond the first N / per_request make up for duplicates; give up when they
    // bring nothing new for long.
    let budget = cfg.demands.div_ceil(cfg.per_request) * 4 + 8;
    let mut k = 0;
    while demands.len() < cfg.demands {
        if k == budget {
            return Err(DatasetError::Invalid(format!(
                "{} requests gave {} distinct instructions of the {} asked for; the model repeats itself (ask for fewer with --demands)",
                k,
                demands.len(),
                cfg.demands
            )));
        }
        let focus: Vec<ObjectType> = (0..cfg.focus_types)
            .map(|j| ObjectType::ALL[(k * cfg.focus_types + j) % ObjectType::ALL.len()])
            .collect();
        let want = cfg.per_request.min(cfg.demands - demands.len()).max(1);
        let messages = vec![
            ChatMessage {
                role: "system".into(),
                content: SYSTEM_PROMPT.into(),
            },
            ChatMessage {
                role: "user".into(),
                content: request_prompt(k, want, &focus),
            },
        ];
        let key = request_key(model.name(), &messages);
        let mut last = String::new();
        let mut got = None;
        for attempt in 0..cfg.attempts {
            let answer = match cache.get(&key, attempt) {
                Some(a) => {
                    report.cached += 1;
                    a.clone()
                }
                None => {
                    report.asked += 1;
                    let a = model.complete(&messages).map_err(|e| e.to_string());
                    cache.put(&key, attempt, a.clone())?;
                    a
                }
            };
            match answer.map(|t| (parse_answer(&t), t)) {
                Ok((Ok(items), _)) => {
                    got = Some(items);
                    break;
                }
                Ok((Err(why), text)) => {
                    last = format!("{why}; the answer was: {}", crate::io::shorten(&text, 600));
                }
                Err(why) => last = format!("the request failed: {why}"),
            }
            report.retried += 1;
        }
        let Some(items) = got else {
            return Err(DatasetError::Invalid(format!(
                "request {k} got no usable answer in {} attempts; the last: {last}",
                cfg.attempts
            )));
        };
        for g in items {
            if demands.len() == cfg.demands {
                break;
            }
            if !seen.insert(g.text.to_lowercase()) {
                report.duplicates += 1;
                continue;
            }
            demands.push(Demand {
                text: g.text,
                objects: g.objects,
                lg: g.lg,
            });
        }
        k += 1;
        progress(demands.len(), cfg.demands);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let splits = Splits::random(demands.len(), split_sizes(demands.len()), &mut rng)?;
    let dataset = Dataset::new(name, demands, Vec::new(), splits)?;
    Ok((dataset, report))
}

/// The cache key of a request: the model and the messages.
fn request_key(model: &str, messages: &[ChatMessage]) -> String {
    let mut h = fnv1a(0xcbf2_9ce4_8422_2325, model.as_bytes());
    for m in messages {
        h = fnv1a(h, &[0xff]);
        h = fnv1a(h, m.role.as_bytes());
        h = fnv1a(h, &[0xfe]);
        h = fnv1a(h, m.content.as_bytes());
    }
    format!("{h:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_are_parsed_forgivingly_and_refused_with_the_reason() {
        let good = "```json\n{\"demands\": [{\"instruction\": \" I am thirsty. \", \"objects\": [\"Cup\", \"arm chair\", \"Cup\"], \"language_objects\": [\" glass \", \"...\"]}]}\n```";
        let g = parse_answer(good).unwrap_or_default();
        assert_eq!(g.len(), 1);
        assert_eq!(g[0].text, "I am thirsty.");
        assert_eq!(g[0].objects, [ObjectType::Cup, ObjectType::ArmChair]);
        assert_eq!(g[0].lg, ["glass"]);
        for (bad, why) in [
            ("Sure! Here you go.", "not JSON"),
            ("{\"demands\": []}", "empty"),
            (
                "{\"demands\": [{\"instruction\": \"x\", \"objects\": [\"Spaceship\"], \"language_objects\": [\"a\"]}]}",
                "\"Spaceship\", which is not one of the 109",
            ),
            (
                "{\"demands\": [{\"instruction\": \"x\", \"objects\": [], \"language_objects\": [\"a\"]}]}",
                "lists no object type",
            ),
            (
                "{\"demands\": [{\"instruction\": \"x\", \"objects\": [\"Cup\"]}]}",
                "no language objects",
            ),
        ] {
            let e = parse_answer(bad).err().unwrap_or_default();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn a_torn_cache_line_is_dropped_and_the_next_answer_starts_its_own_line() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("cache.jsonl");
        let mut cache = ResponseCache::open(&path).unwrap_or_else(|e| panic!("{e}"));
        cache
            .put("k", 0, Ok("one".into()))
            .unwrap_or_else(|e| panic!("{e}"));
        // A run killed mid-write leaves half a line.
        let mut text = std::fs::read_to_string(&path).unwrap_or_default();
        text.push_str("{\"key\": \"k\", \"att");
        std::fs::write(&path, text).unwrap_or_else(|e| panic!("{e}"));
        let mut cache = ResponseCache::open(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cache.len(), 1);
        cache
            .put("k", 1, Err("timeout".into()))
            .unwrap_or_else(|e| panic!("{e}"));
        cache
            .put("k", 2, Ok("three".into()))
            .unwrap_or_else(|e| panic!("{e}"));
        let cache = ResponseCache::open(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cache.len(), 3);
        assert_eq!(cache.get("k", 2), Some(&Ok("three".to_owned())));
    }

    #[test]
    fn prompts_are_fixed_per_request_and_cover_the_types() {
        let a = request_prompt(3, 10, &[ObjectType::Cup, ObjectType::Bed]);
        assert_eq!(
            a,
            request_prompt(3, 10, &[ObjectType::Cup, ObjectType::Bed])
        );
        assert!(a.contains("Cup, Bed") && a.contains("ArmChair") && a.contains("Write 10"));
        // The smallest dataset has a member in every split.
        let n = MIN_DEMANDS;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let splits = Splits::random(n, split_sizes(n), &mut rng).unwrap_or_default();
        for s in crate::Split::ALL {
            assert!(!splits.get(s).is_empty(), "{s:?}");
        }
    }
}
