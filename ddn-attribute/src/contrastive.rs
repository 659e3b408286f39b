//! Demand-conditioned contrastive learning (paper, Section 4.1): batches of demand-object
//! pairs and the InfoNCE loss over them.
//!
//! For a demand *d* with satisfying objects *a* ≠ *p*, the anchor is the attribute feature of
//! (*d*, *a*) and the positive that of (*d*, *p*). Its negatives are the paper's three kinds:
//! 1. the same demand with an object that does not satisfy it, (*d*, *n*);
//! 2. the same object with a demand it does not satisfy, (*d'*, *a*);
//! 3. a different demand with a different object: the other anchors and positives of the
//!    batch, (*d_j*, *a_j*) and (*d_j*, *p_j*) with *j* ≠ *i* (masked out where *a_j* or *p_j*
//!    is the anchor's own object, since that pair is neither kind).
//!
//! The loss is symmetric: each positive is also an anchor with the original anchor as its
//! positive, with kind-2 negatives of its own object, (*d'*, *p*).

use std::collections::HashMap;

use candle_core::{D, Device, Tensor};
use rand::{Rng, RngExt};

use crate::error::{AttributeError, Result};
use crate::nn::l2_normalize;

/// The additive mask value for pairs excluded from the softmax.
const MASKED: f32 = -1e9;

/// A canonical key for a free-text object name, so that "A recliner chair", "recliner chair"
/// and "Recliner chair." count as one object: lower case, inner whitespace collapsed, a
/// leading article and trailing punctuation dropped.
pub fn object_key(name: &str) -> String {
    let lower = name.to_lowercase();
    let mut words: Vec<&str> = lower.split_whitespace().collect();
    if words.len() > 1 && matches!(words[0], "a" | "an" | "the") {
        words.remove(0);
    }
    let joined = words.join(" ");
    joined
        .trim_end_matches(|c: char| c.is_ascii_punctuation())
        .to_owned()
}

/// Demands and the objects that satisfy them, as rows of a demand-feature table and an
/// object-feature table.
#[derive(Clone, Debug)]
pub struct PairSet {
    demands: Vec<u32>,
    objects: Vec<Vec<u32>>,
    anchors: Vec<usize>,
    pool: Vec<u32>,
}

impl PairSet {
    /// From (demand row, satisfying object rows) entries; repeats among an entry's objects
    /// are dropped. Entries with at least two objects can be anchors; every entry can serve
    /// as a kind-2 negative demand; every object is in the kind-1 negative pool.
    pub fn new(entries: impl IntoIterator<Item = (u32, Vec<u32>)>) -> PairSet {
        let mut demands = Vec::new();
        let mut objects = Vec::new();
        for (d, mut o) in entries {
            o.sort_unstable();
            o.dedup();
            demands.push(d);
            objects.push(o);
        }
        let anchors = (0..demands.len())
            .filter(|&i| objects[i].len() >= 2)
            .collect();
        let mut pool: Vec<u32> = objects.iter().flatten().copied().collect();
        pool.sort_unstable();
        pool.dedup();
        PairSet {
            demands,
            objects,
            anchors,
            pool,
        }
    }

    /// Demands in the set.
    pub fn len(&self) -> usize {
        self.demands.len()
    }

    /// Whether the set has no demand.
    pub fn is_empty(&self) -> bool {
        self.demands.is_empty()
    }

    /// Demands with at least two satisfying objects (those that make positive pairs).
    pub fn num_anchor_demands(&self) -> usize {
        self.anchors.len()
    }

    /// Distinct objects.
    pub fn num_objects(&self) -> usize {
        self.pool.len()
    }

    /// Demand-object pairs.
    pub fn num_pairs(&self) -> usize {
        self.objects.iter().map(Vec::len).sum()
    }

    /// Draws a batch of up to `b` distinct anchor demands with `k1` kind-1 negatives per
    /// demand and `k2` kind-2 negatives per anchor and per positive object.
    pub fn sample(&self, b: usize, k1: usize, k2: usize, rng: &mut impl Rng) -> Result<Batch> {
        let b = b.min(self.anchors.len());
        if b < 2 {
            return Err(AttributeError::Mismatch(format!(
                "a contrastive batch needs at least 2 demands with two or more satisfying objects; this set has {}",
                self.anchors.len()
            )));
        }
        // Partial Fisher-Yates: b distinct anchor demands.
        let mut order = self.anchors.clone();
        for i in 0..b {
            let j = rng.random_range(i..order.len());
            order.swap(i, j);
        }
        let chosen = &order[..b];
        let mut demand_rows = Vec::with_capacity(b * pairs_per_anchor(k1, k2));
        let mut object_rows = Vec::with_capacity(demand_rows.capacity());
        let mut pos = Vec::with_capacity(b);
        let mut anc = Vec::with_capacity(b);
        for &i in chosen {
            let objs = &self.objects[i];
            let x = rng.random_range(0..objs.len());
            let mut y = rng.random_range(0..objs.len() - 1);
            if y >= x {
                y += 1;
            }
            anc.push(objs[x]);
            pos.push(objs[y]);
        }
        for (k, &i) in chosen.iter().enumerate() {
            demand_rows.push(self.demands[i]);
            object_rows.push(anc[k]);
        }
        for (k, &i) in chosen.iter().enumerate() {
            demand_rows.push(self.demands[i]);
            object_rows.push(pos[k]);
        }
        for &i in chosen {
            for _ in 0..k1 {
                let o = self.draw(
                    rng,
                    |o| self.objects[i].binary_search(&o).is_err(),
                    "an object that does not satisfy a demand",
                )?;
                demand_rows.push(self.demands[i]);
                object_rows.push(o);
            }
        }
        for &o in anc.iter().chain(&pos) {
            for _ in 0..k2 {
                let j = self.draw_demand(rng, o)?;
                demand_rows.push(self.demands[j]);
                object_rows.push(o);
            }
        }
        // In-batch column c holds anchor c (c < b) or positive c − b.
        let col_obj = |c: usize| if c < b { anc[c] } else { pos[c - b] };
        let mut mask_anchor = Vec::with_capacity(2 * b * b);
        let mut mask_positive = Vec::with_capacity(2 * b * b);
        for i in 0..b {
            for c in 0..2 * b {
                let partner = c == i || c == b + i;
                let m = |own: u32| {
                    if partner || col_obj(c) == own {
                        MASKED
                    } else {
                        0.0
                    }
                };
                mask_anchor.push(m(anc[i]));
                mask_positive.push(m(pos[i]));
            }
        }
        Ok(Batch {
            demand_rows,
            object_rows,
            mask_anchor,
            mask_positive,
            b,
            k1,
            k2,
        })
    }

    fn draw(&self, rng: &mut impl Rng, ok: impl Fn(u32) -> bool, what: &str) -> Result<u32> {
        for _ in 0..10_000 {
            let o = self.pool[rng.random_range(0..self.pool.len())];
            if ok(o) {
                return Ok(o);
            }
        }
        Err(AttributeError::Mismatch(format!(
            "could not draw {what} from a set of {} objects",
            self.pool.len()
        )))
    }

    fn draw_demand(&self, rng: &mut impl Rng, object: u32) -> Result<usize> {
        for _ in 0..10_000 {
            let j = rng.random_range(0..self.demands.len());
            if self.objects[j].binary_search(&object).is_err() {
                return Ok(j);
            }
        }
        Err(AttributeError::Mismatch(format!(
            "could not draw a demand that object row {object} does not satisfy from {} demands",
            self.demands.len()
        )))
    }
}

/// Pairs per anchor demand in a batch: anchor, positive, `k1` kind-1 negatives and `k2`
/// kind-2 negatives for each of the two objects.
pub fn pairs_per_anchor(k1: usize, k2: usize) -> usize {
    2 + k1 + 2 * k2
}

/// One contrastive batch, as rows into the feature tables. Rows are laid out as
/// `b` anchors, `b` positives, `b × k1` kind-1 negatives (anchor-major), `b × k2` kind-2
/// negatives of the anchors' objects, `b × k2` kind-2 negatives of the positives' objects.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// Demand-feature row of every pair.
    pub demand_rows: Vec<u32>,
    /// Object-feature row of every pair.
    pub object_rows: Vec<u32>,
    /// (b, 2b) additive mask of in-batch columns for the anchors.
    pub mask_anchor: Vec<f32>,
    /// (b, 2b) additive mask of in-batch columns for the positives as anchors.
    pub mask_positive: Vec<f32>,
    /// Anchors.
    pub b: usize,
    /// Kind-1 negatives per anchor.
    pub k1: usize,
    /// Kind-2 negatives per anchor (and as many per positive).
    pub k2: usize,
}

impl Batch {
    /// Pairs in the batch (rows through the attribute module).
    pub fn num_pairs(&self) -> usize {
        self.demand_rows.len()
    }

    /// The masks as tensors on `device`.
    pub fn mask_tensors(&self, device: &Device) -> Result<(Tensor, Tensor)> {
        let shape = (self.b, 2 * self.b);
        Ok((
            Tensor::from_slice(&self.mask_anchor, shape, device)?,
            Tensor::from_slice(&self.mask_positive, shape, device)?,
        ))
    }
}

/// The symmetric demand-conditioned InfoNCE loss of a batch, from the attribute features of
/// its rows (`features`: (rows, dim), not yet normalised) at temperature `tau`.
pub fn info_nce(features: &Tensor, batch: &Batch, tau: f64) -> Result<Tensor> {
    let (b, k1, k2) = (batch.b, batch.k1, batch.k2);
    let (rows, dim) = features.dims2()?;
    if rows != batch.num_pairs() {
        return Err(AttributeError::Mismatch(format!(
            "{rows} feature rows for a batch of {} pairs",
            batch.num_pairs()
        )));
    }
    let f = l2_normalize(features)?;
    let a = f.narrow(0, 0, b)?;
    let p = f.narrow(0, b, b)?;
    let inb = f.narrow(0, 0, 2 * b)?;
    let n1 = (k1 > 0)
        .then(|| f.narrow(0, 2 * b, b * k1)?.reshape((b, k1, dim)))
        .transpose()?;
    let n2 = |start: usize| {
        (k2 > 0)
            .then(|| f.narrow(0, start, b * k2)?.reshape((b, k2, dim)))
            .transpose()
    };
    let n2a = n2(2 * b + b * k1)?;
    let n2p = n2(2 * b + b * k1 + b * k2)?;
    let (mask_a, mask_p) = batch.mask_tensors(features.device())?;
    let side = |x: &Tensor, pos: &Tensor, n2: &Option<Tensor>, mask: &Tensor| -> Result<Tensor> {
        let mut parts = vec![(x * pos)?.sum_keepdim(1)?];
        for n in [&n1, n2].into_iter().flatten() {
            parts.push(n.broadcast_mul(&x.unsqueeze(1)?)?.sum(D::Minus1)?);
        }
        parts.push((x.matmul(&inb.t()?)? + mask)?);
        let logits = (Tensor::cat(&parts, 1)? / tau)?;
        // Cross-entropy with the positive at column 0: logsumexp − logit₀.
        let max = logits.max_keepdim(1)?.detach();
        let lse = (logits.broadcast_sub(&max)?.exp()?.sum_keepdim(1)?.log()? + max)?;
        Ok((lse - logits.narrow(1, 0, 1)?)?.mean_all()?)
    };
    let la = side(&a, &p, &n2a, &mask_a)?;
    let lp = side(&p, &a, &n2p, &mask_p)?;
    Ok(((la + lp)? * 0.5)?)
}

/// Maps free-text names to rows of one table by [`object_key`]; the first spelling seen is
/// the one encoded.
#[derive(Clone, Debug, Default)]
pub struct NameTable {
    index: HashMap<String, u32>,
    texts: Vec<String>,
}

impl NameTable {
    /// The row of `name`, added if new.
    pub fn row(&mut self, name: &str) -> u32 {
        let key = object_key(name);
        if let Some(&r) = self.index.get(&key) {
            return r;
        }
        let r = self.texts.len() as u32;
        self.index.insert(key.clone(), r);
        self.texts.push(key);
        r
    }

    /// The texts, by row (in their canonical form).
    pub fn texts(&self) -> &[String] {
        &self.texts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn object_keys_merge_spellings() {
        assert_eq!(object_key(" A recliner  chair."), "recliner chair");
        assert_eq!(object_key("Recliner chair"), "recliner chair");
        assert_eq!(object_key("An"), "an");
        assert_eq!(object_key("The Sims"), "sims");
    }

    fn set() -> PairSet {
        // Demand rows 0..4, objects 0..8.
        PairSet::new([
            (0, vec![0, 1, 2]),
            (1, vec![2, 3]),
            (2, vec![4, 5, 5]),
            (3, vec![6]),
            (4, vec![7, 0]),
        ])
    }

    #[test]
    fn batches_hold_the_three_negative_kinds() {
        let s = set();
        assert_eq!(s.num_anchor_demands(), 4);
        assert_eq!(s.num_pairs(), 10);
        let sets: Vec<Vec<u32>> = vec![vec![0, 1, 2], vec![2, 3], vec![4, 5], vec![6], vec![0, 7]];
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..50 {
            let bt = s.sample(3, 2, 2, &mut rng).unwrap();
            let (b, k1, k2) = (bt.b, bt.k1, bt.k2);
            assert_eq!(bt.num_pairs(), b * pairs_per_anchor(k1, k2));
            let objs_of = |d: u32| &sets[d as usize];
            for i in 0..b {
                let (d, a) = (bt.demand_rows[i], bt.object_rows[i]);
                let (dp, p) = (bt.demand_rows[b + i], bt.object_rows[b + i]);
                assert_eq!(d, dp);
                assert_ne!(a, p);
                assert!(objs_of(d).contains(&a) && objs_of(d).contains(&p));
                for j in 0..k1 {
                    let r = 2 * b + i * k1 + j;
                    assert_eq!(bt.demand_rows[r], d, "kind 1 keeps the demand");
                    assert!(
                        !objs_of(d).contains(&bt.object_rows[r]),
                        "kind 1 object satisfies"
                    );
                }
                for (block, o) in [(0, a), (1, p)] {
                    for j in 0..k2 {
                        let r = 2 * b + b * k1 + block * b * k2 + i * k2 + j;
                        assert_eq!(bt.object_rows[r], o, "kind 2 keeps the object");
                        assert!(
                            !objs_of(bt.demand_rows[r]).contains(&o),
                            "kind 2 demand satisfied"
                        );
                    }
                }
                // In-batch: self and own positive masked, others open unless same object.
                for c in 0..2 * b {
                    let m = bt.mask_anchor[i * 2 * b + c];
                    let col_obj = bt.object_rows[c];
                    let excluded = c == i || c == b + i || col_obj == a;
                    assert_eq!(m != 0.0, excluded, "anchor {i} column {c}");
                }
            }
            let mut ds: Vec<u32> = bt.demand_rows[..b].to_vec();
            ds.sort_unstable();
            ds.dedup();
            assert_eq!(ds.len(), b, "anchor demands are distinct");
        }
    }

    #[test]
    fn a_set_without_pairs_is_an_error() {
        let s = PairSet::new([(0, vec![1]), (1, vec![2])]);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let e = s.sample(4, 1, 1, &mut rng).unwrap_err().to_string();
        assert!(e.contains("at least 2 demands"), "{e}");
    }

    #[test]
    fn info_nce_matches_a_hand_computation() {
        // Reference, in plain Python (b = 2, k1 = k2 = 1, dim 2, tau = 0.5):
        //   import math
        //   F = [[1,0],[0.6,0.8],[0.8,0.6],[0,1],[-1,0],[0.6,-0.8],[0.28,0.96],[-0.6,0.8],
        //        [0.96,0.28],[-0.8,-0.6]]
        //   # rows: a0 a1 | p0 p1 | n1_0 n1_1 | n2a_0 n2a_1 | n2p_0 n2p_1 (all unit length)
        //   dot = lambda u, v: sum(x * y for x, y in zip(u, v))
        //   def side(x, pos, n1, n2, inb, masked, tau=0.5):
        //       tot = 0
        //       for i in range(2):
        //           l = [dot(x[i], pos[i]), dot(x[i], n1[i]), dot(x[i], n2[i])]
        //           l += [dot(x[i], c) for j, c in enumerate(inb) if j not in masked[i]]
        //           l = [v / tau for v in l]
        //           tot += math.log(sum(math.exp(v) for v in l)) - l[0]
        //       return tot / 2
        //   a, p, n1, n2a, n2p = F[0:2], F[2:4], F[4:6], F[6:8], F[8:10]
        //   la = side(a, p, n1, n2a, a + p, [{0, 2}, {1, 3}])
        //   lp = side(p, a, n1, n2p, a + p, [{2, 0}, {3, 1}])
        //   print((la + lp) / 2)   # 1.0578474417
        let rows = [
            [1.0f32, 0.0],
            [0.6, 0.8],
            [0.8, 0.6],
            [0.0, 1.0],
            [-1.0, 0.0],
            [0.6, -0.8],
            [0.28, 0.96],
            [-0.6, 0.8],
            [0.96, 0.28],
            [-0.8, -0.6],
        ];
        // Scale rows to check that the loss normalises them.
        let flat: Vec<f32> = rows
            .iter()
            .enumerate()
            .flat_map(|(i, r)| r.map(|x| x * (1.0 + i as f32)))
            .collect();
        let f = Tensor::from_vec(flat, (10, 2), &Device::Cpu).unwrap();
        // Both sides mask the row's own column and its partner's: {i, b + i}.
        let mut mask = vec![0.0; 2 * 4];
        for i in 0..2 {
            mask[i * 4 + i] = MASKED;
            mask[i * 4 + 2 + i] = MASKED;
        }
        let batch = Batch {
            demand_rows: vec![0; 10],
            object_rows: (0..10).collect(),
            mask_anchor: mask.clone(),
            mask_positive: mask,
            b: 2,
            k1: 1,
            k2: 1,
        };
        let loss = info_nce(&f, &batch, 0.5)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((loss - 1.057_847).abs() < 1e-5, "{loss}");
    }
}
