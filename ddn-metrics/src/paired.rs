//! Two agents on the same episodes, compared episode by episode.
//!
//! At the rates DDN agents reach (5–15%), 100 episodes a setting give each rate a standard
//! error of 2–4 points, and two rows of a table are "within noise" of each other more often
//! than not. When both rows ran the *same* episodes (the fixed lists, the same evaluation
//! seeds), the comparison can be paired: only the episodes where one agent succeeds and the
//! other fails carry information about which is better, and the test on them (McNemar's,
//! exact) is far sharper than comparing two independent rates. This module pairs the records
//! of two runs by (setting, seed, episode id) and gives, per setting and over all settings:
//! each agent's rate, the difference with a 95% interval, the discordant counts and the
//! exact two-sided McNemar p-value for the binary metrics (NSR, SSR).
//!
//! ```
//! use ddn_metrics::paired::{mcnemar_exact, paired_binary};
//! // 12 episodes only B solved, 3 only A: B is better at p ≈ 0.035.
//! let p = mcnemar_exact(3, 12);
//! assert!((p - 0.0352).abs() < 1e-3);
//! let a: Vec<bool> = (0..100).map(|i| i < 8).collect();
//! let b: Vec<bool> = (0..100).map(|i| (5..20).contains(&i)).collect();
//! let r = paired_binary(&a, &b).unwrap();
//! assert_eq!((r.only_a, r.only_b), (5, 12));
//! assert!((r.diff - 0.07).abs() < 1e-12);
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{MetricsError, Result};
use crate::record::{EpisodeRecord, Judge, Setting};

/// The normal quantile of a two-sided 95% interval.
const Z95: f64 = 1.959_963_984_540_054;

/// One metric of two agents over the same episodes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedRates {
    /// Episodes paired.
    pub episodes: usize,
    /// Agent A's mean (a rate in [0, 1] for the binary metrics).
    pub a: f64,
    /// Agent B's mean.
    pub b: f64,
    /// B − A.
    pub diff: f64,
    /// A 95% interval for B − A: Wald's for a paired difference (binary metrics; the
    /// variance is that of the per-episode differences, so with no discordant episode it
    /// is [0, 0]) or the normal interval of the mean per-episode difference (NSPL).
    pub ci95: (f64, f64),
    /// Episodes where A scores above B (A succeeds and B fails, for the binary metrics).
    pub only_a: usize,
    /// Episodes where B scores above A.
    pub only_b: usize,
    /// The exact two-sided McNemar p-value of the binary metrics (None for NSPL).
    pub p_value: Option<f64>,
}

/// The exact two-sided McNemar p-value for `only_a` and `only_b` discordant pairs: twice
/// the binomial(n, ½) probability of a split at least as uneven, capped at 1 (1 with no
/// discordant pair). Computed in log space, so any count is exact to rounding.
pub fn mcnemar_exact(only_a: usize, only_b: usize) -> f64 {
    let n = only_a + only_b;
    if n == 0 {
        return 1.0;
    }
    let k = only_a.min(only_b);
    // ln C(n, i) · 2^−n, from i = 0 upwards.
    let mut ln_term = n as f64 * 0.5f64.ln();
    let mut tail = 0.0;
    for i in 0..=k {
        tail += ln_term.exp();
        ln_term += ((n - i) as f64).ln() - ((i + 1) as f64).ln();
    }
    (2.0 * tail).min(1.0)
}

/// Mean and its interval of per-episode differences `d` (B − A), with the counts of each
/// sign.
fn paired(a: &[f64], b: &[f64]) -> Result<PairedRates> {
    if a.len() != b.len() {
        return Err(MetricsError::Unpaired(format!(
            "{} scores of A against {} of B",
            a.len(),
            b.len()
        )));
    }
    let n = a.len();
    if n == 0 {
        return Err(MetricsError::NoEpisodes);
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| y - x).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n as f64;
    let diff = mean(&d);
    // The variance of the mean difference (population variance / n: for 0–1 scores this
    // is Wald's paired interval).
    let var = d.iter().map(|x| (x - diff).powi(2)).sum::<f64>() / n as f64 / n as f64;
    let half = Z95 * var.sqrt();
    Ok(PairedRates {
        episodes: n,
        a: mean(a),
        b: mean(b),
        diff,
        ci95: (diff - half, diff + half),
        only_a: d.iter().filter(|&&x| x < 0.0).count(),
        only_b: d.iter().filter(|&&x| x > 0.0).count(),
        p_value: None,
    })
}

/// A binary metric (success or not) of two agents over the same episodes, in order.
pub fn paired_binary(a: &[bool], b: &[bool]) -> Result<PairedRates> {
    let f = |v: &[bool]| {
        v.iter()
            .map(|&x| f64::from(u8::from(x)))
            .collect::<Vec<f64>>()
    };
    let mut r = paired(&f(a), &f(b))?;
    r.p_value = Some(mcnemar_exact(r.only_a, r.only_b));
    Ok(r)
}

/// A score in [0, 1] (SPL) of two agents over the same episodes, in order.
pub fn paired_scores(a: &[f64], b: &[f64]) -> Result<PairedRates> {
    paired(a, b)
}

/// The three metrics of two agents over one setting's episodes (`setting` None: all
/// settings pooled).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedComparison {
    /// The setting, or None for all settings together.
    pub setting: Option<Setting>,
    /// Navigation success.
    pub nsr: PairedRates,
    /// Success weighted by path length.
    pub nspl: PairedRates,
    /// Selection success.
    pub ssr: PairedRates,
}

type Key<'a> = (Setting, u64, &'a str);

/// The records of run `name` by key; a key twice is an error.
fn index<'a>(rs: &'a [EpisodeRecord], name: &str) -> Result<BTreeMap<Key<'a>, &'a EpisodeRecord>> {
    let mut m = BTreeMap::new();
    for r in rs {
        if m.insert((r.setting, r.seed, r.episode_id.as_str()), r)
            .is_some()
        {
            return Err(MetricsError::Unpaired(format!(
                "{name} holds episode {} (seed {}) twice",
                r.episode_id, r.seed
            )));
        }
    }
    Ok(m)
}

/// Pairs the records of two runs by (setting, seed, episode id) and compares them per
/// setting (in [`Setting::ALL`]'s order, those with episodes) and over all settings (last).
/// The two runs must hold the same episodes: a key in one run only, or a key whose demand
/// differs, is an error naming it. Records the simulator failed
/// ([`EpisodeRecord::failure`]) count as they are judged (no success).
pub fn compare_records(
    a: &[EpisodeRecord],
    b: &[EpisodeRecord],
    judge: Judge,
) -> Result<Vec<PairedComparison>> {
    compare_pairs(&[(a, b)], judge)
}

/// The per-episode scores of every group (each setting, and `None` for all settings): A's
/// and B's NSR, NSPL and SSR, in that order.
type Scores = BTreeMap<Option<Setting>, [Vec<f64>; 6]>;

/// Pairs one run of A with one run of B (as [`compare_records`] does) and appends their
/// scores to `per`. `which` prefixes the errors ("" for a single pair).
fn pair_into(
    a: &[EpisodeRecord],
    b: &[EpisodeRecord],
    judge: Judge,
    which: &str,
    per: &mut Scores,
) -> Result<()> {
    let (ia, ib) = (index(a, "A")?, index(b, "B")?);
    for (key, other, name) in [(&ia, &ib, "B"), (&ib, &ia, "A")] {
        if let Some(k) = key.keys().find(|k| !other.contains_key(*k)) {
            return Err(MetricsError::Unpaired(format!(
                "{which}episode {} (seed {}, {}) is in one run and not in {name}: compare runs of the same episode lists and seeds ({} records against {})",
                k.2,
                k.1,
                k.0.label(),
                ia.len(),
                ib.len()
            )));
        }
    }
    for (key, ra) in &ia {
        let rb = ib[key];
        if ra.demand != rb.demand {
            return Err(MetricsError::Unpaired(format!(
                "{which}episode {} (seed {}) has demand {:?} in A and {:?} in B: not the same episodes",
                key.2, key.1, ra.demand, rb.demand
            )));
        }
        let (sa, sb) = (judge.score(ra), judge.score(rb));
        for group in [Some(key.0), None] {
            let v = per.entry(group).or_default();
            let bit = |x: bool| f64::from(u8::from(x));
            v[0].push(bit(sa.navigation));
            v[1].push(bit(sb.navigation));
            v[2].push(f64::from(sa.spl));
            v[3].push(f64::from(sb.spl));
            v[4].push(bit(sa.selection));
            v[5].push(bit(sb.selection));
        }
    }
    Ok(())
}

/// Several pairs of runs compared as one: each pair is a run of A and a run of B on the
/// same episodes (as in [`compare_records`]), typically the same two recipes trained with
/// another seed each. The pairs' episodes are pooled, so the interval and the McNemar test
/// are those of *these* trained agents on these episodes: they hold the training seeds
/// fixed and do not measure how far another seed would land (that is
/// [`spread_over_pairs`]). The pairs need not share episodes with each other. An error
/// names the pair (from 1) when there is more than one.
pub fn compare_pairs(
    pairs: &[(&[EpisodeRecord], &[EpisodeRecord])],
    judge: Judge,
) -> Result<Vec<PairedComparison>> {
    let mut per = Scores::new();
    for (i, (a, b)) in pairs.iter().enumerate() {
        let which = if pairs.len() > 1 {
            format!("pair {}: ", i + 1)
        } else {
            String::new()
        };
        pair_into(a, b, judge, &which, &mut per)?;
    }
    if per.is_empty() {
        return Err(MetricsError::NoEpisodes);
    }
    let groups = Setting::ALL.iter().map(|&s| Some(s)).chain([None]);
    groups
        .filter_map(|g| per.get(&g).map(|v| (g, v)))
        .map(|(setting, v)| {
            let bits = |x: &[f64]| x.iter().map(|&y| y > 0.5).collect::<Vec<bool>>();
            Ok(PairedComparison {
                setting,
                nsr: paired_binary(&bits(&v[0]), &bits(&v[1]))?,
                nspl: paired_scores(&v[2], &v[3])?,
                ssr: paired_binary(&bits(&v[4]), &bits(&v[5]))?,
            })
        })
        .collect()
}

/// The two-sided 95% quantile of Student's t with `df` degrees of freedom (`df` ≥ 1): the
/// tabled value to three decimals up to 30, above it the Cornish–Fisher expansion around
/// the normal quantile (within 0.001 of the exact value there).
pub fn student_t95(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    assert!(df >= 1, "Student's t needs at least one degree of freedom");
    if df <= TABLE.len() {
        return TABLE[df - 1];
    }
    let (z, n) = (Z95, df as f64);
    let (z3, z5) = (z.powi(3), z.powi(5));
    z + (z3 + z) / (4.0 * n)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * n * n)
        + (3.0 * z.powi(7) + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * n.powi(3))
}

/// One metric's B − A over several pairs of runs, one difference a pair: how far the
/// difference moves when both recipes are trained again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairSpread {
    /// Each pair's B − A (its mean over the group's episodes), in the pairs' order.
    pub diffs: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// Their standard deviation (n − 1 in the denominator; 0 for one pair).
    pub sd: f64,
    /// The t interval of the mean over pairs (mean ± t₀.₉₇₅(n − 1) · sd / √n), which
    /// counts the training seeds as the sample; None for a single pair.
    pub ci95: Option<(f64, f64)>,
}

impl PairSpread {
    fn of(diffs: Vec<f64>) -> Self {
        let n = diffs.len();
        let mean = diffs.iter().sum::<f64>() / n as f64;
        let (sd, ci95) = if n > 1 {
            let var = diffs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let half = student_t95(n - 1) * (var / n as f64).sqrt();
            (var.sqrt(), Some((mean - half, mean + half)))
        } else {
            (0.0, None)
        };
        Self {
            diffs,
            mean,
            sd,
            ci95,
        }
    }
}

/// The three metrics' [`PairSpread`] in one setting (`None`: all settings pooled).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SpreadComparison {
    /// The setting, or None for all settings together.
    pub setting: Option<Setting>,
    /// Navigation success.
    pub nsr: PairSpread,
    /// Success weighted by path length.
    pub nspl: PairSpread,
    /// Selection success.
    pub ssr: PairSpread,
}

/// The spread of B − A over pairs of runs, from each pair's own comparison (one
/// [`compare_records`] result a pair): per setting present in every pair, and over all
/// settings. Where [`compare_pairs`] pools the episodes of the pairs, this takes each pair
/// as one observation, so its interval also holds the variation between trainings.
pub fn spread_over_pairs(per_pair: &[Vec<PairedComparison>]) -> Result<Vec<SpreadComparison>> {
    let Some(first) = per_pair.first() else {
        return Err(MetricsError::NoEpisodes);
    };
    let mut out = Vec::new();
    for group in first.iter().map(|r| r.setting) {
        let rows: Option<Vec<&PairedComparison>> = per_pair
            .iter()
            .map(|rows| rows.iter().find(|r| r.setting == group))
            .collect();
        let Some(rows) = rows else {
            continue;
        };
        let of =
            |f: fn(&PairedComparison) -> f64| PairSpread::of(rows.iter().map(|r| f(r)).collect());
        out.push(SpreadComparison {
            setting: group,
            nsr: of(|r| r.nsr.diff),
            nspl: of(|r| r.nspl.diff),
            ssr: of(|r| r.ssr.diff),
        });
    }
    Ok(out)
}

/// A markdown table of [`spread_over_pairs`]'s rows for agents named `a` and `b`, in
/// percent: each pair's B − A, their mean and the t interval over pairs.
pub fn spread_to_markdown(rows: &[SpreadComparison], a: &str, b: &str) -> String {
    let mut s = format!(
        "| setting | pairs | NSR {b} − {a}, each pair | mean (sd) | 95% CI over pairs | NSPL mean (95% CI) | SSR mean (95% CI) |\n|---|---:|---|---:|---:|---:|---:|\n"
    );
    let ci = |r: &PairSpread| {
        r.ci95.map_or("-".to_owned(), |(lo, hi)| {
            format!("({:+.2}, {:+.2})", 100.0 * lo, 100.0 * hi)
        })
    };
    for r in rows {
        let each: Vec<String> = r
            .nsr
            .diffs
            .iter()
            .map(|d| format!("{:+.2}", 100.0 * d))
            .collect();
        s.push_str(&format!(
            "| {} | {} | {} | {:+.2} ({:.2}) | {} | {:+.2} {} | {:+.2} {} |\n",
            r.setting.map_or("all settings", |x| x.label()),
            r.nsr.diffs.len(),
            each.join(", "),
            100.0 * r.nsr.mean,
            100.0 * r.nsr.sd,
            ci(&r.nsr),
            100.0 * r.nspl.mean,
            ci(&r.nspl),
            100.0 * r.ssr.mean,
            ci(&r.ssr),
        ));
    }
    s
}

/// A p-value for a table: three decimals, or two significant digits below 0.001 (where
/// three decimals would print 0.000 for a result a reader must be able to tell apart).
pub fn format_p(p: f64) -> String {
    if p >= 0.001 || p == 0.0 {
        format!("{p:.3}")
    } else {
        format!("{p:.1e}")
    }
}

/// A markdown table of `rows` (from [`compare_records`]) for agents named `a` and `b`, in
/// percent.
pub fn to_markdown(rows: &[PairedComparison], a: &str, b: &str) -> String {
    let mut s = format!(
        "| setting | episodes | NSR {a} | NSR {b} | NSR {b} − {a} (95% CI) | only {a} | only {b} | p (McNemar) | NSPL {b} − {a} (95% CI) | SSR {b} − {a} (95% CI) | p (McNemar) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    );
    let pc = |x: f64| format!("{:.2}", 100.0 * x);
    let ci = |r: &PairedRates| {
        format!(
            "{:+.2} ({:+.2}, {:+.2})",
            100.0 * r.diff,
            100.0 * r.ci95.0,
            100.0 * r.ci95.1
        )
    };
    let p = |r: &PairedRates| r.p_value.map_or("-".to_owned(), format_p);
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.setting.map_or("all settings", |x| x.label()),
            r.nsr.episodes,
            pc(r.nsr.a),
            pc(r.nsr.b),
            ci(&r.nsr),
            r.nsr.only_a,
            r.nsr.only_b,
            p(&r.nsr),
            ci(&r.nspl),
            ci(&r.ssr),
            p(&r.ssr),
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::ObjectFact;

    fn binom_two_sided(a: usize, b: usize) -> f64 {
        // Direct sum with exact binomial coefficients (small n only).
        let n = a + b;
        let k = a.min(b);
        let mut c = 1f64;
        let mut tail = 0f64;
        for i in 0..=k {
            if i > 0 {
                c = c * (n - i + 1) as f64 / i as f64;
            }
            tail += c;
        }
        (2.0 * tail / 2f64.powi(n as i32)).min(1.0)
    }

    #[test]
    fn small_p_values_keep_two_significant_digits() {
        assert_eq!(format_p(0.2222), "0.222");
        assert_eq!(format_p(0.001), "0.001");
        // 11 against 40 discordant episodes: three decimals would say 0.000.
        assert_eq!(format_p(mcnemar_exact(11, 40)), "5.7e-5");
        assert_eq!(format_p(0.0), "0.000");
    }

    #[test]
    fn mcnemar_matches_the_binomial_sum_and_is_symmetric() {
        for (a, b) in [
            (0, 0),
            (0, 1),
            (1, 1),
            (0, 6),
            (3, 12),
            (10, 10),
            (2, 30),
            (25, 40),
        ] {
            let p = mcnemar_exact(a, b);
            assert!((p - binom_two_sided(a, b)).abs() < 1e-9, "{a} {b}");
            assert_eq!(p, mcnemar_exact(b, a));
            assert!((0.0..=1.0).contains(&p));
        }
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // 0 against 6: 2 · 2^−6.
        assert!((mcnemar_exact(0, 6) - 0.03125).abs() < 1e-12);
        // Large counts stay finite and exact to rounding.
        let p = mcnemar_exact(900, 1100);
        assert!(p > 0.0 && p < 1e-5, "{p}");
        assert!((mcnemar_exact(1000, 1000) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn paired_rates_count_the_discordant_episodes() {
        let a = [true, true, false, false, false];
        let b = [true, false, true, true, false];
        let r = paired_binary(&a, &b).unwrap();
        assert_eq!((r.episodes, r.only_a, r.only_b), (5, 1, 2));
        assert!((r.a - 0.4).abs() < 1e-12 && (r.b - 0.6).abs() < 1e-12);
        assert!((r.diff - 0.2).abs() < 1e-12);
        assert!(r.ci95.0 < r.diff && r.diff < r.ci95.1);
        assert_eq!(r.p_value, Some(1.0));
        // The same agent twice: no difference, an empty interval, p = 1.
        let same = paired_binary(&a, &a).unwrap();
        assert_eq!(
            (same.diff, same.ci95, same.p_value),
            (0.0, (0.0, 0.0), Some(1.0))
        );
        assert!(paired_binary(&a, &b[..4]).is_err());
        assert!(matches!(
            paired_binary(&[], &[]),
            Err(MetricsError::NoEpisodes)
        ));
        let s = paired_scores(&[0.5, 0.0, 1.0], &[0.25, 0.5, 1.0]).unwrap();
        assert_eq!((s.only_a, s.only_b, s.p_value), (1, 1, None));
        assert!((s.diff - 0.25 / 3.0).abs() < 1e-12);
    }

    fn record(setting: Setting, id: &str, seed: u64, success: bool) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: id.into(),
            setting,
            seed,
            demand: format!("demand {id}"),
            satisfying_types: vec!["Mug".into()],
            called_done: true,
            steps: 5,
            objects: vec![ObjectFact {
                object_id: "Mug|1".into(),
                object_type: "Mug".into(),
                distance_m: if success { 1.0 } else { 3.0 },
                in_frame: true,
                bbox: None,
            }],
            predicted_box: None,
            path: vec![[0.0, 0.0], [0.0, 0.25]],
            shortest_path_m: 0.25,
            failure: None,
        }
    }

    #[test]
    fn records_pair_by_episode_per_setting_and_over_all() {
        let (s1, s2) = (Setting::ALL[0], Setting::ALL[3]);
        let a = vec![
            record(s1, "0", 0, true),
            record(s1, "1", 0, false),
            record(s2, "0", 0, false),
            record(s2, "0", 1, false),
        ];
        // B in another order, better on s2.
        let b = vec![
            record(s2, "0", 1, true),
            record(s2, "0", 0, true),
            record(s1, "1", 0, false),
            record(s1, "0", 0, true),
        ];
        let rows = compare_records(&a, &b, Judge::DDN).unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].setting, Some(s1));
        assert_eq!((rows[0].nsr.only_a, rows[0].nsr.only_b), (0, 0));
        assert_eq!(rows[1].setting, Some(s2));
        assert_eq!((rows[1].nsr.only_a, rows[1].nsr.only_b), (0, 2));
        assert_eq!(rows[2].setting, None);
        assert_eq!(rows[2].nsr.episodes, 4);
        assert!((rows[2].nsr.diff - 0.5).abs() < 1e-12);
        assert!((rows[2].nspl.diff - 0.5).abs() < 1e-12);
        let md = to_markdown(&rows, "a", "b");
        assert!(
            md.contains("| all settings | 4 | 25.00 | 75.00 | +50.00"),
            "{md}"
        );

        // Other episodes, another demand, a duplicate: refused, naming the episode.
        let mut other = b.clone();
        other[0].episode_id = "9".into();
        let e = compare_records(&a, &other, Judge::DDN)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("episode 0 (seed 1") || e.contains("episode 9"),
            "{e}"
        );
        let mut odd = b.clone();
        odd[2].demand = "another".into();
        let e = compare_records(&a, &odd, Judge::DDN)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not the same episodes"), "{e}");
        let mut twice = a.clone();
        twice.push(a[0].clone());
        let e = compare_records(&twice, &b, Judge::DDN)
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice"), "{e}");
    }

    #[test]
    fn student_t_is_tabled_then_expanded_and_falls_to_the_normal() {
        assert_eq!(student_t95(1), 12.706);
        assert_eq!(student_t95(2), 4.303);
        // Exact values above the table: df 40 2.0211, 60 2.0003, 120 1.9799.
        for (df, exact) in [(31, 2.0395), (40, 2.0211), (60, 2.0003), (120, 1.9799)] {
            assert!(
                (student_t95(df) - exact).abs() < 1e-3,
                "df {df}: {}",
                student_t95(df)
            );
        }
        assert!(student_t95(30) > student_t95(31));
        assert!((student_t95(100_000) - Z95).abs() < 1e-4);
    }

    #[test]
    fn pairs_pool_their_episodes_and_spread_counts_each_pair_once() {
        let s = Setting::ALL[0];
        let run = |wins: &[bool]| -> Vec<EpisodeRecord> {
            wins.iter()
                .enumerate()
                .map(|(i, &w)| record(s, &i.to_string(), 0, w))
                .collect()
        };
        // Pair 1: B solves 2 more of 4; pair 2: 1 more; pair 3: the same.
        let (a1, b1) = (run(&[false; 4]), run(&[true, true, false, false]));
        let (a2, b2) = (
            run(&[true, false, false, false]),
            run(&[true, true, false, false]),
        );
        let (a3, b3) = (
            run(&[true, false, false, false]),
            run(&[false, true, false, false]),
        );
        let pairs: Vec<(&[EpisodeRecord], &[EpisodeRecord])> =
            vec![(&a1, &b1), (&a2, &b2), (&a3, &b3)];
        let pooled = compare_pairs(&pairs, Judge::DDN).unwrap();
        let all = pooled.last().unwrap();
        assert_eq!(all.setting, None);
        assert_eq!(all.nsr.episodes, 12);
        assert_eq!((all.nsr.only_a, all.nsr.only_b), (1, 4));
        assert!((all.nsr.diff - 3.0 / 12.0).abs() < 1e-12);
        // One pair alone is compare_records.
        assert_eq!(
            compare_pairs(&pairs[..1], Judge::DDN).unwrap(),
            compare_records(&a1, &b1, Judge::DDN).unwrap()
        );

        let each: Vec<_> = pairs
            .iter()
            .map(|(a, b)| compare_records(a, b, Judge::DDN).unwrap())
            .collect();
        let spread = spread_over_pairs(&each).unwrap();
        assert_eq!(spread.len(), 2);
        let all = &spread[1].nsr;
        assert_eq!(all.diffs, vec![0.5, 0.25, 0.0]);
        assert!((all.mean - 0.25).abs() < 1e-12);
        assert!((all.sd - 0.25).abs() < 1e-12);
        let (lo, hi) = all.ci95.unwrap();
        let half = 4.303 * 0.25 / 3f64.sqrt();
        assert!((lo - (0.25 - half)).abs() < 1e-12 && (hi - (0.25 + half)).abs() < 1e-12);
        let md = spread_to_markdown(&spread, "a", "b");
        assert!(
            md.contains("| all settings | 3 | +50.00, +25.00, +0.00 | +25.00 (25.00) |"),
            "{md}"
        );
        // A single pair has no interval over pairs.
        let one = spread_over_pairs(&each[..1]).unwrap();
        assert_eq!((one[1].nsr.sd, one[1].nsr.ci95), (0.0, None));

        // A bad pair is named.
        let short = run(&[true]);
        let bad: Vec<(&[EpisodeRecord], &[EpisodeRecord])> = vec![(&a1, &b1), (&a2, &short)];
        let e = compare_pairs(&bad, Judge::DDN).unwrap_err().to_string();
        assert!(e.contains("pair 2: episode"), "{e}");
        assert!(matches!(
            compare_pairs(&[], Judge::DDN),
            Err(MetricsError::NoEpisodes)
        ));
        assert!(spread_over_pairs(&[]).is_err());
    }
}
