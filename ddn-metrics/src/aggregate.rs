//! NSR, NSPL and SSR per setting and seed, then mean and sample standard deviation over
//! seeds, and the paper-style table.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::error::{MetricsError, Result};
use crate::record::{EpisodeRecord, Judge, Setting};

/// Running sums for one (setting, seed) cell.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Acc {
    episodes: u64,
    navigation: u64,
    selection: u64,
    spl: f64,
}

/// The rates of one setting under one seed, as fractions in `[0, 1]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeedRates {
    /// The setting.
    pub setting: Setting,
    /// The seed.
    pub seed: u64,
    /// Episodes judged.
    pub episodes: u64,
    /// Navigation success rate.
    pub nsr: f64,
    /// Navigation success weighted by path length.
    pub nspl: f64,
    /// Selection success rate.
    pub ssr: f64,
}

/// A mean over seeds and its sample standard deviation (`None` for a single seed, where
/// it is undefined).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// The mean.
    pub mean: f64,
    /// Sample standard deviation (n − 1 in the denominator).
    pub std: Option<f64>,
}

impl MeanStd {
    /// Mean and sample standard deviation of `xs`, or `None` when it is empty.
    pub fn of(xs: &[f64]) -> Option<MeanStd> {
        if xs.is_empty() {
            return None;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let std = (xs.len() > 1)
            .then(|| (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
        Some(MeanStd { mean, std })
    }

    /// As percent with two decimals, the paper's "mean(std)"; a single seed shows "(-)".
    pub fn percent(&self) -> String {
        match self.std {
            Some(s) => format!("{:.2}({:.2})", 100.0 * self.mean, 100.0 * s),
            None => format!("{:.2}(-)", 100.0 * self.mean),
        }
    }
}

/// One setting, over all its seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SettingSummary {
    /// The setting.
    pub setting: Setting,
    /// Seeds that contributed.
    pub seeds: Vec<u64>,
    /// Episodes over all seeds.
    pub episodes: u64,
    /// Navigation success rate.
    pub nsr: MeanStd,
    /// Success weighted by path length.
    pub nspl: MeanStd,
    /// Selection success rate.
    pub ssr: MeanStd,
}

/// The judged results of one method: per seed, and per setting over seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The rule set used.
    pub judge: Judge,
    /// One entry per (setting, seed), in setting then seed order.
    pub per_seed: Vec<SeedRates>,
    /// One entry per setting that had episodes, in the paper's order.
    pub per_setting: Vec<SettingSummary>,
}

impl Summary {
    /// Judges every record and aggregates. Each seed's rates are computed first; the mean
    /// and standard deviation are then taken over seeds (as the paper reports them).
    /// Zero records is an error, never NaN.
    ///
    /// ```
    /// use ddn_metrics::{Judge, Summary};
    /// assert!(Summary::from_records(std::iter::empty(), Judge::DDN).is_err());
    /// ```
    pub fn from_records<'a>(
        records: impl IntoIterator<Item = &'a EpisodeRecord>,
        judge: Judge,
    ) -> Result<Summary> {
        let mut cells: BTreeMap<(Setting, u64), Acc> = BTreeMap::new();
        let mut last: Option<((Setting, u64), Acc)> = None;
        for r in records {
            let key = (r.setting, r.seed);
            let s = judge.score(r);
            // Records arrive grouped by setting and seed; keep the current cell out of the
            // map so the common case does no lookup.
            let acc = match &mut last {
                Some((k, acc)) if *k == key => acc,
                _ => {
                    if let Some((k, acc)) = last.take() {
                        merge(cells.entry(k).or_default(), acc);
                    }
                    &mut last.insert((key, Acc::default())).1
                }
            };
            acc.episodes += 1;
            acc.navigation += u64::from(s.navigation);
            acc.selection += u64::from(s.selection);
            acc.spl += f64::from(s.spl);
        }
        if let Some((k, acc)) = last {
            merge(cells.entry(k).or_default(), acc);
        }
        if cells.is_empty() {
            return Err(MetricsError::NoEpisodes);
        }
        let per_seed: Vec<SeedRates> = cells
            .iter()
            .map(|(&(setting, seed), a)| {
                let n = a.episodes as f64;
                SeedRates {
                    setting,
                    seed,
                    episodes: a.episodes,
                    nsr: a.navigation as f64 / n,
                    nspl: a.spl / n,
                    ssr: a.selection as f64 / n,
                }
            })
            .collect();
        let mut per_setting = Vec::new();
        for setting in Setting::ALL {
            let rows: Vec<&SeedRates> = per_seed.iter().filter(|r| r.setting == setting).collect();
            let col = |f: fn(&SeedRates) -> f64| rows.iter().map(|r| f(r)).collect::<Vec<f64>>();
            if let (Some(nsr), Some(nspl), Some(ssr)) = (
                MeanStd::of(&col(|r| r.nsr)),
                MeanStd::of(&col(|r| r.nspl)),
                MeanStd::of(&col(|r| r.ssr)),
            ) {
                per_setting.push(SettingSummary {
                    setting,
                    seeds: rows.iter().map(|r| r.seed).collect(),
                    episodes: rows.iter().map(|r| r.episodes).sum(),
                    nsr,
                    nspl,
                    ssr,
                });
            }
        }
        Ok(Summary {
            judge,
            per_seed,
            per_setting,
        })
    }

    /// The summary of `setting`, if it had episodes.
    pub fn setting(&self, setting: Setting) -> Option<&SettingSummary> {
        self.per_setting.iter().find(|s| s.setting == setting)
    }
}

fn merge(into: &mut Acc, from: Acc) {
    into.episodes += from.episodes;
    into.navigation += from.navigation;
    into.selection += from.selection;
    into.spl += from.spl;
}

/// The paper's results table: one row per method, four settings × NSR / NSPL / SSR, each
/// cell "mean(std)" in percent over seeds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResultsTable {
    /// (method name, its summary), in row order.
    pub rows: Vec<(String, Summary)>,
}

const METRICS: [&str; 3] = ["NSR", "NSPL", "SSR"];

impl ResultsTable {
    /// Adds a row.
    pub fn push(&mut self, method: impl Into<String>, summary: Summary) {
        self.rows.push((method.into(), summary));
    }

    fn cells(summary: &Summary) -> Vec<String> {
        let mut out = Vec::with_capacity(12);
        for setting in Setting::ALL {
            match summary.setting(setting) {
                Some(s) => out.extend([s.nsr, s.nspl, s.ssr].iter().map(MeanStd::percent)),
                None => out.extend(["–".to_owned(), "–".to_owned(), "–".to_owned()]),
            }
        }
        out
    }

    /// The table in GitHub Markdown: a column per (setting, metric), values in percent.
    pub fn to_markdown(&self) -> String {
        let mut s = String::from("| Method |");
        for setting in Setting::ALL {
            for m in METRICS {
                let _ = write!(s, " {} {m} |", setting.label());
            }
        }
        s.push_str("\n|---|");
        s.push_str(&"---:|".repeat(12));
        s.push('\n');
        for (name, summary) in &self.rows {
            let _ = writeln!(s, "| {} | {} |", name, Self::cells(summary).join(" | "));
        }
        s.push_str("\nValues are percent, mean(sample std) over seeds; (-) marks a single seed.\n");
        s
    }

    /// The table as CSV in long form: `method,setting,metric,mean,std,seeds,episodes`
    /// (fractions, not percent; empty `std` for a single seed).
    pub fn to_csv(&self) -> String {
        let mut s = String::from("method,setting,metric,mean,std,seeds,episodes\n");
        for (name, summary) in &self.rows {
            for st in &summary.per_setting {
                for (m, v) in METRICS.iter().zip([st.nsr, st.nspl, st.ssr]) {
                    let _ = writeln!(
                        s,
                        "{},{},{m},{:.6},{},{},{}",
                        csv_field(name),
                        st.setting.name(),
                        v.mean,
                        v.std.map(|x| format!("{x:.6}")).unwrap_or_default(),
                        st.seeds.len(),
                        st.episodes
                    );
                }
            }
        }
        s
    }

    /// The table as pretty JSON (every row's full summary).
    pub fn to_json(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)?)
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{BBox, ObjectFact};

    fn rec(setting: Setting, seed: u64, success: bool) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: "x".into(),
            setting,
            seed,
            demand: "I am thirsty.".into(),
            satisfying_types: vec!["Cup".into()],
            called_done: true,
            steps: 3,
            objects: vec![ObjectFact {
                object_id: "Cup|1".into(),
                object_type: "Cup".into(),
                distance_m: if success { 1.0 } else { 3.0 },
                in_frame: true,
                bbox: Some(BBox::new(0.0, 0.0, 4.0, 4.0)),
            }],
            predicted_box: Some(BBox::new(0.0, 0.0, 4.0, 4.0)),
            path: vec![[0.0, 0.0], [0.0, 1.0]],
            shortest_path_m: 0.5,
            failure: None,
        }
    }

    #[test]
    fn mean_and_sample_std_over_seeds() {
        let s = Setting::UnseenHouseUnseenInstruction;
        // Seed 0: 1 of 2 succeed (0.5); seed 1: 2 of 2 (1.0).
        let records = [
            rec(s, 0, true),
            rec(s, 0, false),
            rec(s, 1, true),
            rec(s, 1, true),
        ];
        let sum = Summary::from_records(&records, Judge::DDN).unwrap();
        let st = sum.setting(s).unwrap();
        assert_eq!(st.episodes, 4);
        assert!((st.nsr.mean - 0.75).abs() < 1e-12);
        // sample std of {0.5, 1.0} = sqrt(0.125)
        assert!((st.nsr.std.unwrap() - 0.125f64.sqrt()).abs() < 1e-12);
        assert!((st.nspl.mean - 0.375).abs() < 1e-9);
        assert_eq!(st.ssr, st.nsr);
        assert!(sum.setting(Setting::SeenHouseSeenInstruction).is_none());
        let mut t = ResultsTable::default();
        t.push("oracle", sum);
        let md = t.to_markdown();
        assert!(md.contains("| oracle | – | – | – |"), "{md}");
        assert!(md.contains("75.00(35.36)"), "{md}");
        let csv = t.to_csv();
        assert!(csv.contains("oracle,unseen-house-unseen-instruction,NSR,0.750000,0.353553,2,4"));
        let back: ResultsTable = serde_json::from_str(&t.to_json().unwrap()).unwrap();
        assert_eq!(back, t);
    }

    #[test]
    fn interleaved_records_aggregate_like_sorted_ones() {
        let a = Setting::SeenHouseSeenInstruction;
        let b = Setting::SeenHouseUnseenInstruction;
        let mixed = [
            rec(a, 0, true),
            rec(b, 0, false),
            rec(a, 0, false),
            rec(b, 0, true),
        ];
        let sorted = [
            rec(a, 0, true),
            rec(a, 0, false),
            rec(b, 0, false),
            rec(b, 0, true),
        ];
        assert_eq!(
            Summary::from_records(&mixed, Judge::DDN).unwrap(),
            Summary::from_records(&sorted, Judge::DDN).unwrap()
        );
    }

    #[test]
    fn single_seed_has_no_std() {
        let m = MeanStd::of(&[0.25]).unwrap();
        assert_eq!(m.std, None);
        assert_eq!(m.percent(), "25.00(-)");
        assert!(MeanStd::of(&[]).is_none());
    }
}
