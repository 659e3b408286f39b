//! AdamW with decoupled weight decay, linear warm-up then cosine decay, and global-norm
//! gradient clipping. Written here rather than taken from candle-nn so that its moments can
//! be saved in a checkpoint and a resumed run continues bit for bit.

use std::collections::BTreeMap;

use candle_core::Tensor;
use candle_core::backprop::GradStore;
use serde::{Deserialize, Serialize};

use super::params::{FlatTensors, Params, flatten, restore};
use crate::error::{AttributeError, Result};

/// Optimiser settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay, applied to matrices only (not biases, norms or embeddings).
    pub weight_decay: f64,
    /// Clip the global gradient norm to this; 0 turns clipping off.
    pub max_grad_norm: f64,
}

impl Default for AdamWConfig {
    fn default() -> AdamWConfig {
        AdamWConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: 1.0,
        }
    }
}

/// The learning rate of step `step` (0-based): linear warm-up to `peak` over the first
/// `warmup` steps, then cosine decay that would reach `peak * min_ratio` at step `total`
/// (the last step taken is `total − 1`, a hair above the floor).
pub fn warmup_cosine(step: usize, warmup: usize, total: usize, peak: f64, min_ratio: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1);
    let t = ((step - warmup) as f64 / span as f64).min(1.0);
    let floor = peak * min_ratio;
    floor + (peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// The items of optimiser step `step` (0-based) when `n` items are passed over once an
/// epoch in batches of `batch` (the last batch of an epoch may be short), each epoch in its
/// own order: a shuffle from ChaCha8 of `seed`, stream `epoch + 1`. Returns the 0-based
/// epoch and the item indices. Same seed, same batches, whatever ran before.
pub fn epoch_batch(seed: u64, n: usize, batch: usize, step: usize) -> (usize, Vec<usize>) {
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    let per = n.div_ceil(batch.max(1)).max(1);
    let epoch = step / per;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(epoch as u64 + 1);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let at = ((step % per) * batch).min(n);
    (epoch, order[at..(at + batch).min(n)].to_vec())
}

/// The dropout stream of optimiser step `step`: ChaCha8 of `seed ^ 0x5eed`, stream
/// `step + 1` (so a resumed run draws the masks an unbroken one would).
pub fn step_rng(seed: u64, step: usize) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    rng.set_stream(step as u64 + 1);
    rng
}

/// The optimiser and its state. Weight decay applies to the variables their layers created
/// as decayed ([`Params::decays`]: weight matrices, not biases, norms or embeddings).
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    t: usize,
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
}

impl AdamW {
    /// Zero moments for every variable of `params`.
    pub fn new(cfg: AdamWConfig, params: &Params) -> Result<AdamW> {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (name, var) in params.vars() {
            m.insert(name.clone(), var.as_tensor().zeros_like()?);
            v.insert(name.clone(), var.as_tensor().zeros_like()?);
        }
        Ok(AdamW { cfg, t: 0, m, v })
    }

    /// Updates taken so far.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// One update at learning rate `lr`; returns the gradient's global norm before clipping.
    pub fn step(&mut self, params: &Params, grads: &GradStore, lr: f64) -> Result<f64> {
        let gs = params
            .vars()
            .iter()
            .map(|(name, var)| {
                grads.get(var.as_tensor()).ok_or_else(|| {
                    AttributeError::Mismatch(format!("no gradient for variable {name:?}"))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let mut sq = 0.0f64;
        for g in &gs {
            sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
        let norm = sq.sqrt();
        let clip = if self.cfg.max_grad_norm > 0.0 && norm > self.cfg.max_grad_norm {
            self.cfg.max_grad_norm / norm
        } else {
            1.0
        };
        self.t += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        // Everything here is detached from the autograd graph: a moment that kept the op
        // that made it would chain every earlier step's gradients (and their graphs) into
        // memory, about 75 MB a step for the perception front end.
        for ((name, var), g) in params.vars().iter().zip(gs) {
            let g = (g.detach() * clip)?;
            let m = ((&self.m[name] * b1)? + (&g * (1.0 - b1))?)?.detach();
            let v = ((&self.v[name] * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.cfg.eps)?)?;
            let theta = &var.as_tensor().detach();
            let theta = if params.decays(name) {
                (theta * (1.0 - lr * self.cfg.weight_decay))?
            } else {
                theta.clone()
            };
            var.set(&(theta - (update * lr)?)?)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(norm)
    }

    /// The moments as flat tensors named `m.<var>` and `v.<var>`, for a checkpoint.
    pub fn export(&self) -> Result<FlatTensors> {
        let mut out = BTreeMap::new();
        for (kind, map) in [("m", &self.m), ("v", &self.v)] {
            for (name, t) in map {
                out.insert(format!("{kind}.{name}"), flatten(t)?);
            }
        }
        Ok(out)
    }

    /// Restores the moments (`prefix` + `m.<var>` / `v.<var>`) and the step count.
    pub fn import(&mut self, prefix: &str, values: &FlatTensors, steps: usize) -> Result<()> {
        for (kind, map) in [("m", &mut self.m), ("v", &mut self.v)] {
            for (name, t) in map.iter_mut() {
                *t = restore(
                    values,
                    &format!("{prefix}{kind}.{name}"),
                    t.dims(),
                    "optimiser",
                    t.device(),
                )?;
            }
        }
        self.t = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_then_decays() {
        let lr = |s| warmup_cosine(s, 10, 110, 1e-3, 0.1);
        assert!((lr(0) - 1e-4).abs() < 1e-12);
        assert!((lr(9) - 1e-3).abs() < 1e-12);
        assert!((lr(10) - 1e-3).abs() < 1e-12);
        assert!((lr(60) - 5.5e-4).abs() < 1e-9);
        assert!((lr(110) - 1e-4).abs() < 1e-12);
        assert!((lr(500) - 1e-4).abs() < 1e-12);
        for s in 10..110 {
            assert!(lr(s + 1) <= lr(s));
        }
    }

    #[test]
    fn first_adamw_step_matches_the_closed_form() {
        // After one step from zero moments, Adam moves each weight by lr·g/(|g|+eps') ≈ lr·sign(g)
        // (bias-corrected), and AdamW first shrinks matrices by (1 − lr·wd). Biases and norm
        // gains do not decay.
        use crate::nn::{LayerNorm, Mlp};
        use candle_core::Device;
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut params = Params::new(&Device::Cpu);
        let ln = LayerNorm::new(params.pp("ln"), 3).unwrap();
        let mlp = Mlp::new(params.pp("mlp"), &[3, 4, 2], 0.0, &mut rng).unwrap();
        let before = params.export().unwrap();
        let d = Tensor::new(&[[0.5f32, -1.0, 2.0], [1.0, 0.0, -0.5]], &Device::Cpu).unwrap();
        let target = Tensor::new(&[[1.0f32, -2.0], [0.5, 3.0]], &Device::Cpu).unwrap();
        let y = mlp.forward(&ln.forward(&d).unwrap()).unwrap();
        let loss = (y - target).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let mut opt = AdamW::new(
            AdamWConfig {
                max_grad_norm: 0.0,
                weight_decay: 0.5,
                ..AdamWConfig::default()
            },
            &params,
        )
        .unwrap();
        let gvals: BTreeMap<String, Vec<f32>> = params
            .vars()
            .iter()
            .map(|(k, v)| {
                let g = grads.get(v.as_tensor()).unwrap();
                (
                    k.clone(),
                    g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                )
            })
            .collect();
        opt.step(&params, &grads, 0.01).unwrap();
        let after = params.export().unwrap();
        let decayed: Vec<&str> = before
            .keys()
            .map(String::as_str)
            .filter(|n| params.decays(n))
            .collect();
        assert_eq!(decayed, ["mlp.0.weight", "mlp.1.weight"]);
        for (name, (_, b)) in &before {
            let a = &after[name].1;
            let decay = if params.decays(name) {
                1.0 - 0.01 * 0.5
            } else {
                1.0
            };
            for ((x0, x1), g) in b.iter().zip(a).zip(&gvals[name]) {
                let want = x0 * decay - 0.01 * g / (g.abs() + 1e-8);
                assert!((x1 - want).abs() < 1e-6, "{name}: {x1} vs {want}");
            }
        }
        assert_eq!(opt.steps(), 1);
    }

    #[test]
    fn moments_round_trip_through_export() {
        use candle_core::Device;
        let mut params = Params::new(&Device::Cpu);
        let w = params.pp("l").const_var("w", &[2, 2], 0.5).unwrap();
        let loss = (&w * &w).unwrap().sum_all().unwrap();
        let mut opt = AdamW::new(AdamWConfig::default(), &params).unwrap();
        opt.step(&params, &loss.backward().unwrap(), 0.1).unwrap();
        let saved: FlatTensors = opt
            .export()
            .unwrap()
            .into_iter()
            .map(|(k, v)| (format!("opt.{k}"), v))
            .collect();
        assert_eq!(saved.keys().collect::<Vec<_>>(), ["opt.m.l.w", "opt.v.l.w"]);
        // The moments keep no autograd graph: one that did would chain every step's
        // gradients into memory (this leaked about 75 MB a step in a CNN's training).
        assert!(opt.m.values().chain(opt.v.values()).all(|t| !t.track_op()));
        let mut back = AdamW::new(AdamWConfig::default(), &params).unwrap();
        back.import("opt.", &saved, 1).unwrap();
        assert_eq!(back.export().unwrap(), opt.export().unwrap());
        assert_eq!(back.steps(), 1);
        let e = back.import("x.", &saved, 1).unwrap_err().to_string();
        assert!(e.contains("optimiser tensor \"x.m.l.w\""), "{e}");
    }
}
