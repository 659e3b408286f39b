//! Is the attribute space any good? A retrieval score on demands the module never saw.
//!
//! For a demand and one of its satisfying object types (the query), every other type of the
//! vocabulary is ranked by the cosine similarity of its feature to the query's; the relevant
//! ones are the demand's other satisfying types. In the attribute space the features are
//! those of (demand, type) pairs, so the ranking depends on the demand; in the raw text
//! space it does not. The score is the mean over queries of average precision (mAP) and of
//! recall@5 (relevant types among the top five, over all relevant types). Demands with one
//! satisfying type make no query.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{AttributeError, Result};
use crate::module::AttributeModule;
use crate::nn::l2_normalize;

/// A demand to evaluate: its text feature and the rows of its satisfying types in the type
/// table.
#[derive(Clone, Debug)]
pub struct EvalDemand {
    /// The demand's text feature.
    pub feature: Vec<f32>,
    /// Rows of the satisfying types in the type-feature table.
    pub types: Vec<usize>,
}

/// Where similarities are measured.
#[derive(Clone, Copy, Debug)]
pub enum Space<'a> {
    /// The object features themselves (no attribute module).
    Raw,
    /// Attribute features of (demand, type) from this module.
    Attribute(&'a AttributeModule),
}

/// Retrieval scores over a set of demands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RankingScore {
    /// Demands with at least two satisfying types.
    pub demands: usize,
    /// Queries (one per satisfying type of those demands).
    pub queries: usize,
    /// Mean average precision.
    pub map: f64,
    /// Mean recall@5.
    pub recall_at_5: f64,
}

/// Average precision and recall@k of one ranking (`ranked`: candidate ids, best first).
pub fn average_precision(ranked: &[usize], relevant: &[usize], k: usize) -> (f64, f64) {
    let mut hits = 0usize;
    let mut sum = 0.0;
    let mut at_k = 0usize;
    for (i, c) in ranked.iter().enumerate() {
        if relevant.contains(c) {
            hits += 1;
            sum += hits as f64 / (i + 1) as f64;
            if i < k {
                at_k += 1;
            }
        }
    }
    let n = relevant.len().max(1) as f64;
    (sum / n, at_k as f64 / n)
}

fn score_demand(sims: &[f32], n_types: usize, types: &[usize], acc: &mut (usize, f64, f64)) {
    for &q in types {
        let mut cand: Vec<usize> = (0..n_types).filter(|&t| t != q).collect();
        let row = &sims[q * n_types..(q + 1) * n_types];
        // Ties break by type index, so the ranking is a function of the scores alone.
        cand.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
        let relevant: Vec<usize> = types.iter().copied().filter(|&t| t != q).collect();
        let (ap, r5) = average_precision(&cand, &relevant, 5);
        acc.0 += 1;
        acc.1 += ap;
        acc.2 += r5;
    }
}

fn finish(demands: usize, acc: (usize, f64, f64)) -> Result<RankingScore> {
    if acc.0 == 0 {
        return Err(AttributeError::Mismatch(
            "no demand with two or more satisfying types to evaluate".into(),
        ));
    }
    Ok(RankingScore {
        demands,
        queries: acc.0,
        map: acc.1 / acc.0 as f64,
        recall_at_5: acc.2 / acc.0 as f64,
    })
}

/// Scores `demands` in `space`; `type_features` is the (types, object_dim) table of the
/// vocabulary's object features.
pub fn ranking(
    space: Space<'_>,
    demands: &[EvalDemand],
    type_features: &Tensor,
) -> Result<RankingScore> {
    let (n_types, _) = type_features.dims2()?;
    let usable: Vec<&EvalDemand> = demands.iter().filter(|d| d.types.len() >= 2).collect();
    let mut acc = (0usize, 0.0f64, 0.0f64);
    match space {
        Space::Raw => {
            let f = l2_normalize(type_features)?;
            let sims: Vec<f32> = f.matmul(&f.t()?)?.flatten_all()?.to_vec1()?;
            for d in &usable {
                score_demand(&sims, n_types, &d.types, &mut acc);
            }
        }
        Space::Attribute(module) => {
            const CHUNK: usize = 16;
            for chunk in usable.chunks(CHUNK) {
                let c = chunk.len();
                let dim = chunk[0].feature.len();
                let mut flat = Vec::with_capacity(c * n_types * dim);
                for d in chunk {
                    for _ in 0..n_types {
                        flat.extend_from_slice(&d.feature);
                    }
                }
                let dem = Tensor::from_vec(flat, (c * n_types, dim), type_features.device())?;
                let obj = type_features.repeat((c, 1))?;
                let y = l2_normalize(&module.forward(&dem, &obj)?)?;
                let out = y.dim(1)?;
                let y = y.reshape((c, n_types, out))?;
                let sims = y.matmul(&y.transpose(1, 2)?.contiguous()?)?; // (c, T, T)
                for (i, d) in chunk.iter().enumerate() {
                    let s: Vec<f32> = sims.get(i)?.flatten_all()?.to_vec1()?;
                    score_demand(&s, n_types, &d.types, &mut acc);
                }
            }
        }
    }
    finish(usable.len(), acc)
}

/// The expected average precision of a uniformly random ranking of `n` candidates of which
/// `r` are relevant, in closed form: the item at rank `k` is relevant with probability
/// `r / n`, and given that, `1 + (r − 1)(k − 1)/(n − 1)` relevant items are expected among
/// the first `k`; so `E[AP] = (1/n) Σₖ (1 + (r − 1)(k − 1)/(n − 1)) / k`. No candidates or
/// no relevant one: 0.
pub fn chance_average_precision(n: usize, r: usize) -> f64 {
    if n == 0 || r == 0 {
        return 0.0;
    }
    let (nf, r) = (n as f64, r as f64);
    (1..=n)
        .map(|k| {
            let others = if n > 1 {
                (r - 1.0) * (k - 1) as f64 / (nf - 1.0)
            } else {
                0.0
            };
            (1.0 + others) / k as f64
        })
        .sum::<f64>()
        / nf
}

/// The expected score of a uniformly random ranking, in closed form: the mean of
/// [`chance_average_precision`] over the queries, and `E[recall@5] = min(5, n) / n`.
pub fn chance(demands: &[EvalDemand], n_types: usize) -> Result<RankingScore> {
    let usable: Vec<&EvalDemand> = demands.iter().filter(|d| d.types.len() >= 2).collect();
    let n = n_types.saturating_sub(1);
    let mut acc = (0usize, 0.0f64, 0.0f64);
    for d in &usable {
        let nf = n.max(1) as f64;
        let ap = chance_average_precision(n, d.types.len() - 1);
        let r5 = 5.min(n) as f64 / nf;
        acc.0 += d.types.len();
        acc.1 += ap * d.types.len() as f64;
        acc.2 += r5 * d.types.len() as f64;
    }
    finish(usable.len(), acc)
}

/// A 2-D principal-component projection of `points` (rows of one length), with the share of
/// variance each axis explains. Deterministic: power iteration on the Gram matrix from a
/// fixed start, each axis's sign fixed so that its largest coordinate is positive.
pub fn pca_2d(points: &[Vec<f32>]) -> Result<(Vec<[f64; 2]>, [f64; 2])> {
    let n = points.len();
    if n < 3 {
        return Err(AttributeError::Mismatch(format!(
            "a 2-D projection needs at least 3 points, got {n}"
        )));
    }
    let d = points[0].len();
    let mut mean = vec![0.0f64; d];
    for p in points {
        if p.len() != d {
            return Err(AttributeError::Mismatch(
                "points of different lengths".into(),
            ));
        }
        for (m, x) in mean.iter_mut().zip(p) {
            *m += f64::from(*x) / n as f64;
        }
    }
    let centred: Vec<Vec<f64>> = points
        .iter()
        .map(|p| {
            p.iter()
                .zip(&mean)
                .map(|(x, m)| f64::from(*x) - m)
                .collect()
        })
        .collect();
    let mut gram = vec![0.0f64; n * n];
    for i in 0..n {
        for j in i..n {
            let v: f64 = centred[i].iter().zip(&centred[j]).map(|(a, b)| a * b).sum();
            gram[i * n + j] = v;
            gram[j * n + i] = v;
        }
    }
    let total: f64 = (0..n).map(|i| gram[i * n + i]).sum();
    let mut axes: Vec<(Vec<f64>, f64)> = Vec::new();
    for _ in 0..2 {
        let mut u: Vec<f64> = (0..n).map(|i| 1.0 + (i as f64 * 0.618).fract()).collect();
        let mut lambda = 0.0;
        for _ in 0..1000 {
            let mut w: Vec<f64> = (0..n)
                .map(|i| (0..n).map(|j| gram[i * n + j] * u[j]).sum())
                .collect();
            for (prev, _) in &axes {
                let dot: f64 = w.iter().zip(prev).map(|(a, b)| a * b).sum();
                for (x, p) in w.iter_mut().zip(prev) {
                    *x -= dot * p;
                }
            }
            let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm < 1e-30 {
                break;
            }
            w.iter_mut().for_each(|x| *x /= norm);
            let delta: f64 = w.iter().zip(&u).map(|(a, b)| (a - b).abs()).sum();
            u = w;
            lambda = norm;
            if delta < 1e-12 {
                break;
            }
        }
        let big = u
            .iter()
            .copied()
            .fold(0.0f64, |m, x| if x.abs() > m.abs() { x } else { m });
        if big < 0.0 {
            u.iter_mut().for_each(|x| *x = -*x);
        }
        axes.push((u, lambda));
    }
    let coords = (0..n)
        .map(|i| {
            [
                axes[0].0[i] * axes[0].1.sqrt(),
                axes[1].0[i] * axes[1].1.sqrt(),
            ]
        })
        .collect();
    let share = if total > 0.0 {
        [axes[0].1 / total, axes[1].1 / total]
    } else {
        [0.0, 0.0]
    };
    Ok((coords, share))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn average_precision_by_hand() {
        // Relevant {1, 3}: found at ranks 1 and 4 → AP = (1/1 + 2/4) / 2 = 0.75; recall@2 = 1/2.
        let (ap, r) = average_precision(&[1, 0, 2, 3, 4], &[1, 3], 2);
        assert!((ap - 0.75).abs() < 1e-12);
        assert!((r - 0.5).abs() < 1e-12);
        let (ap, r) = average_precision(&[0, 2, 4], &[1], 5);
        assert_eq!((ap, r), (0.0, 0.0));
    }

    #[test]
    fn raw_space_ranks_by_cosine() {
        // Types 0 and 1 are near each other, 2 and 3 elsewhere.
        let t = Tensor::new(
            &[[1.0f32, 0.0], [0.9, 0.1], [0.0, 1.0], [-0.1, 1.0]],
            &Device::Cpu,
        )
        .unwrap();
        let good = EvalDemand {
            feature: vec![],
            types: vec![0, 1],
        };
        let s = ranking(Space::Raw, std::slice::from_ref(&good), &t).unwrap();
        assert_eq!((s.demands, s.queries), (1, 2));
        assert!((s.map - 1.0).abs() < 1e-12 && (s.recall_at_5 - 1.0).abs() < 1e-12);
        let bad = EvalDemand {
            feature: vec![],
            types: vec![0, 2],
        };
        let s = ranking(Space::Raw, &[bad], &t).unwrap();
        // From 0: 1, 2, 3 (AP 1/2); from 2: 3, 1, 0 (AP 1/3).
        assert!((s.map - (0.5 + 1.0 / 3.0) / 2.0).abs() < 1e-12, "{}", s.map);
        let one = EvalDemand {
            feature: vec![],
            types: vec![0],
        };
        assert!(ranking(Space::Raw, &[one], &t).is_err());
    }

    #[test]
    fn chance_is_the_random_expectation() {
        // One relevant among 4 candidates: E[AP] = (1 + 1/2 + 1/3 + 1/4) / 4 = 0.5208.
        let d = EvalDemand {
            feature: vec![],
            types: vec![0, 1],
        };
        let s = chance(std::slice::from_ref(&d), 5).unwrap();
        assert!((s.map - 0.520_833_333).abs() < 1e-6, "{}", s.map);
        assert!((s.recall_at_5 - 1.0).abs() < 1e-12);
        // Three relevant among 19: against seeded shuffles.
        let d = EvalDemand {
            feature: vec![],
            types: vec![0, 1, 2, 3],
        };
        let exact = chance(std::slice::from_ref(&d), 20).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (mut ap, mut r5, rounds) = (0.0, 0.0, 20_000);
        let mut cand: Vec<usize> = (1..20).collect();
        for _ in 0..rounds {
            for i in (1..cand.len()).rev() {
                cand.swap(i, rng.random_range(0..=i));
            }
            let (a, r) = average_precision(&cand, &[1, 2, 3], 5);
            ap += a / f64::from(rounds);
            r5 += r / f64::from(rounds);
        }
        assert!((exact.map - ap).abs() < 0.005, "{} vs {ap}", exact.map);
        assert!((exact.recall_at_5 - 5.0 / 19.0).abs() < 1e-12);
        assert!((exact.recall_at_5 - r5).abs() < 0.005, "{r5}");
    }

    #[test]
    fn pca_finds_the_main_axes() {
        // Points spread along (1, 1, 0) far more than along (0, 0, 1); the ±0.5 pattern
        // (+ − − +) is uncorrelated with the position, so the axes are exact.
        let pts: Vec<Vec<f32>> = (0..20)
            .map(|i| {
                let t = i as f32;
                vec![t, t, if i % 4 == 0 || i % 4 == 3 { 0.5 } else { -0.5 }]
            })
            .collect();
        let (xy, share) = pca_2d(&pts).unwrap();
        assert!(share[0] > 0.99 && share[0] + share[1] > 0.999, "{share:?}");
        // First coordinate is the position along (1, 1, 0) · √2.
        for (i, p) in xy.iter().enumerate() {
            let t = (i as f64 - 9.5) * 2f64.sqrt();
            assert!((p[0].abs() - t.abs()).abs() < 1e-6, "{p:?} vs {t}");
            assert!((p[1].abs() - 0.5).abs() < 1e-6);
        }
        assert!(pca_2d(&pts[..2]).is_err());
    }
}
