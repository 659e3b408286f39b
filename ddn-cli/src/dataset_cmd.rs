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
    /// Grow a new dataset with a language model, as the paper did: demand instructions, their
    /// satisfying types among the 109 (WG) and free-form objects (LG), asked of an
    /// OpenAI-compatible chat-completions endpoint (vLLM, llama.cpp's server, Ollama, hosted
    /// services). Every answer is validated and cached in OUT/llm-cache.jsonl (a rerun
    /// resumes and asks nothing twice); the official layout is written at the end, each file
    /// atomically, and only when every answer was good. The API key, if the server wants one,
    /// comes from the environment variable --api-key-env names.
    Generate(GenerateArgs),
}

#[derive(Debug, clap::Args)]
pub struct GenerateArgs {
    /// The endpoint: its base URL (http://localhost:8000/v1) or the full
    /// .../chat/completions URL.
    #[arg(long, value_name = "URL")]
    endpoint: String,
    /// The model name the server knows.
    #[arg(long, value_name = "NAME")]
    model: String,
    /// The dataset folder to write.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Demand instructions to generate (20..=100000).
    #[arg(long, default_value_t = 200, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(ddn_dataset::generate::MIN_DEMANDS as u64..=ddn_dataset::generate::MAX_DEMANDS as u64))]
    demands: usize,
    /// Instructions asked for in one request (1..=50).
    #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=50))]
    per_request: usize,
    /// Attempts per request before a bad answer or a failed request is reported (1..=20).
    #[arg(long, default_value_t = 4, value_parser = clap::builder::RangedU64ValueParser::<u32>::new().range(1..=20))]
    attempts: u32,
    /// Seconds to wait for one answer (1..=3600).
    #[arg(long, default_value_t = 120, value_parser = clap::builder::RangedU64ValueParser::<u64>::new().range(1..=3600))]
    timeout: u64,
    /// The seed of the splits.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The environment variable that holds the API key (sent as a Bearer token when set).
    #[arg(long, value_name = "VAR", default_value = "OPENAI_API_KEY")]
    api_key_env: String,
}

/// An OpenAI-compatible chat-completions endpoint.
struct HttpChat {
    url: String,
    model: String,
    key: Option<String>,
    timeout: u64,
    agent: ureq::Agent,
}

impl HttpChat {
    fn new(args: &GenerateArgs) -> HttpChat {
        let base = args.endpoint.trim_end_matches('/');
        let url = if base.ends_with("/chat/completions") {
            base.to_owned()
        } else {
            format!("{base}/chat/completions")
        };
        HttpChat {
            url,
            model: args.model.clone(),
            key: std::env::var(&args.api_key_env)
                .ok()
                .filter(|k| !k.is_empty()),
            timeout: args.timeout,
            agent: ureq::AgentBuilder::new()
                .timeout(std::time::Duration::from_secs(args.timeout))
                .build(),
        }
    }
}

impl ddn_dataset::generate::ChatModel for HttpChat {
    fn name(&self) -> &str {
        &self.model
    }

    fn complete(
        &self,
        messages: &[ddn_dataset::generate::ChatMessage],
    ) -> std::result::Result<String, ddn_dataset::generate::ChatError> {
        use ddn_dataset::generate::ChatError;
        let body = serde_json::json!({
            "model": self.model,
            "messages": messages,
            "temperature": 0.7,
        });
        let mut req = self.agent.post(&self.url);
        if let Some(k) = &self.key {
            req = req.set("Authorization", &format!("Bearer {k}"));
        }
        let resp = match req.send_json(body) {
            Ok(r) => r,
            Err(ureq::Error::Status(status, r)) => {
                let body = r.into_string().unwrap_or_default();
                return Err(ChatError::Http {
                    status,
                    body: ddn_dataset::io::shorten(&body, 300),
                });
            }
            Err(ureq::Error::Transport(t)) => {
                let timed_out = std::error::Error::source(&t)
                    .and_then(|s| s.downcast_ref::<std::io::Error>())
                    .is_some_and(|e| {
                        matches!(
                            e.kind(),
                            std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                        )
                    });
                return Err(if timed_out {
                    ChatError::Timeout(self.timeout)
                } else {
                    ChatError::Connection(t.to_string())
                });
            }
        };
        let text = resp
            .into_string()
            .map_err(|e| ChatError::Connection(e.to_string()))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
            ChatError::Malformed(format!("{e}: {}", ddn_dataset::io::shorten(&text, 200)))
        })?;
        v.pointer("/choices/0/message/content")
            .and_then(serde_json::Value::as_str)
            .map(str::to_owned)
            .ok_or_else(|| {
                ChatError::Malformed(format!(
                    "no choices[0].message.content in {}",
                    ddn_dataset::io::shorten(&text, 200)
                ))
            })
    }
}

/// The cache of `ddn dataset generate`, inside its --out folder.
pub const LLM_CACHE: &str = "llm-cache.jsonl";

fn generate(args: GenerateArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let chat = HttpChat::new(&args);
    let mut cache = ddn_dataset::generate::ResponseCache::open(&args.out.join(LLM_CACHE))?;
    let cfg = ddn_dataset::generate::GenerateConfig {
        demands: args.demands,
        per_request: args.per_request,
        attempts: args.attempts,
        seed: args.seed,
        ..Default::default()
    };
    let pb = crate::args::bar(args.demands as u64, "instructions");
    let name = args.out.display().to_string();
    let (dataset, report) =
        ddn_dataset::generate::generate(&chat, &cfg, &name, &mut cache, &mut |done, _| {
            pb.set_position(done as u64)
        })
        .with_context(|| format!("generating with {} at {}", args.model, chat.url))?;
    pb.finish_and_clear();
    let written = ddn_dataset::official::export(&dataset, &args.out)?;
    let (back, load) = ddn_dataset::official::load(&args.out).with_context(|| {
        format!(
            "the generated folder {} does not load back",
            args.out.display()
        )
    })?;
    out!(
        "{}: {} instructions, {} pairs, {} files; {} requests asked, {} answers from the cache, {} retried, {} duplicate instructions dropped; {:.1} s",
        args.out.display(),
        back.demands().len(),
        back.num_pairs(),
        written.len(),
        report.asked,
        report.cached,
        report.retried,
        report.duplicates,
        t0.elapsed().as_secs_f64()
    );
    print_quirks(&load.quirks);
    Ok(())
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
        DatasetCommand::Generate(args) => generate(args),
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
