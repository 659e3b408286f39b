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
    let (ia, ib) = (index(a, "A")?, index(b, "B")?);
    for (key, other, name) in [(&ia, &ib, "B"), (&ib, &ia, "A")] {
        if let Some(k) = key.keys().find(|k| !other.contains_key(*k)) {
            return Err(MetricsError::Unpaired(format!(
                "episode {} (seed {}, {}) is in one run and not in {name}: compare runs of the same episode lists and seeds ({} records against {})",
                k.2,
                k.1,
                k.0.label(),
                ia.len(),
                ib.len()
            )));
        }
    }
    let mut per: BTreeMap<Option<Setting>, [Vec<f64>; 6]> = BTreeMap::new();
    for (key, ra) in &ia {
        let rb = ib[key];
        if ra.demand != rb.demand {
            return Err(MetricsError::Unpaired(format!(
                "episode {} (seed {}) has demand {:?} in A and {:?} in B: not the same episodes",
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
}
