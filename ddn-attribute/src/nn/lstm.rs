//! A stacked LSTM written with plain tensor ops (the recurrent core of a navigation policy).
//!
//! PyTorch's `nn.LSTM` equations (gate order i, f, g, o; two biases; `batch_first=True`):
//! `i, f, o = σ(·)`, `g = tanh(·)` of `x W_ihᵀ + b_ih + h W_hhᵀ + b_hh`, then
//! `c' = f ⊙ c + i ⊙ g`, `h' = o ⊙ tanh(c')`. Each layer projects its whole input sequence
//! with one matrix product first and runs only `h W_hhᵀ` step by step (candle's own LSTM
//! does two small products per step; CANDLE-NOTES). σ is `candle_nn::ops::sigmoid`, whose
//! custom op has a backward pass (`(1 − σ) σ`, candle-nn 0.11.1 `ops.rs`); `tanh` is a core
//! unary op with one.

use candle_core::{DType, Device, Tensor};
use rand::Rng;

use super::params::{Init, Scope};
use crate::error::{AttributeError, Result};

#[derive(Clone, Debug)]
struct Layer {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

/// The state of every layer: `h` and `c`, each (batch, hidden), bottom layer first.
#[derive(Clone, Debug)]
pub struct LstmState {
    /// Hidden states.
    pub h: Vec<Tensor>,
    /// Cell states.
    pub c: Vec<Tensor>,
}

impl LstmState {
    /// The top layer's hidden state, (batch, hidden).
    pub fn top(&self) -> Option<&Tensor> {
        self.h.last()
    }

    /// The state cut from the graph (for truncated back-propagation through time).
    pub fn detach(&self) -> LstmState {
        LstmState {
            h: self.h.iter().map(Tensor::detach).collect(),
            c: self.c.iter().map(Tensor::detach).collect(),
        }
    }
}

/// A stack of LSTM layers; variables `{layer}.weight_ih` (4h, in), `{layer}.weight_hh`
/// (4h, h), `{layer}.bias_ih`, `{layer}.bias_hh` (4h), all uniform in ±1/√hidden (PyTorch's
/// initialisation and order).
#[derive(Clone, Debug)]
pub struct Lstm {
    layers: Vec<Layer>,
    input: usize,
    hidden: usize,
}

impl Lstm {
    /// `layers` layers of width `hidden` over inputs of width `input`.
    pub fn new(
        mut s: Scope<'_>,
        input: usize,
        hidden: usize,
        layers: usize,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Lstm> {
        if input == 0 || hidden == 0 || layers == 0 {
            return Err(AttributeError::InvalidConfig {
                field: "lstm input / hidden / layers",
                value: format!("{input} / {hidden} / {layers}"),
                expected: "positive sizes",
            });
        }
        let init = Init::fan_in(hidden);
        let layers = (0..layers)
            .map(|l| {
                let mut s = s.pp(&l.to_string());
                let din = if l == 0 { input } else { hidden };
                let w_ih = s.decayed_var("weight_ih", &[4 * hidden, din], init, rng)?;
                let w_hh = s.decayed_var("weight_hh", &[4 * hidden, hidden], init, rng)?;
                let b_ih = s.var("bias_ih", &[4 * hidden], init, rng)?;
                let b_hh = s.var("bias_hh", &[4 * hidden], init, rng)?;
                Ok(Layer {
                    w_ih,
                    w_hh,
                    b_ih,
                    b_hh,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Lstm {
            layers,
            input,
            hidden,
        })
    }

    /// The hidden width.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Zero states for `batch` sequences.
    pub fn zero_state(&self, batch: usize, device: &Device) -> Result<LstmState> {
        let z = Tensor::zeros((batch, self.hidden), DType::F32, device)?;
        Ok(LstmState {
            h: vec![z.clone(); self.layers.len()],
            c: vec![z; self.layers.len()],
        })
    }

    /// Runs `x` (batch, steps, input) from `state` (zeros when `None`); returns the top
    /// layer's hidden states (batch, steps, hidden) and the final state.
    pub fn forward(&self, x: &Tensor, state: Option<&LstmState>) -> Result<(Tensor, LstmState)> {
        let (b, t, din) = x.dims3()?;
        if din != self.input || t == 0 {
            return Err(AttributeError::Mismatch(format!(
                "an LSTM over inputs of width {} got a sequence of shape {:?}",
                self.input,
                x.dims()
            )));
        }
        let state = match state {
            Some(s) => self.check(s, b)?.clone(),
            None => self.zero_state(b, x.device())?,
        };
        let mut seq = x.clone();
        let mut out = LstmState {
            h: Vec::with_capacity(self.layers.len()),
            c: Vec::with_capacity(self.layers.len()),
        };
        for (l, layer) in self.layers.iter().enumerate() {
            let width = seq.dim(2)?;
            // Summed here, not once at construction: the variables change under the optimiser.
            let bias = (&layer.b_ih + &layer.b_hh)?;
            let projected = seq
                .reshape((b * t, width))?
                .matmul(&layer.w_ih.t()?)?
                .broadcast_add(&bias)?
                .reshape((b, t, 4 * self.hidden))?;
            let (mut h, mut c) = (state.h[l].clone(), state.c[l].clone());
            let mut hs = Vec::with_capacity(t);
            for step in 0..t {
                let xp = projected.narrow(1, step, 1)?.squeeze(1)?;
                (h, c) = self.cell(layer, &xp, &h, &c)?;
                hs.push(h.clone());
            }
            seq = Tensor::stack(&hs, 1)?;
            out.h.push(h);
            out.c.push(c);
        }
        Ok((seq, out))
    }

    /// One time step: `x` (batch, input) from `state`; returns the top hidden state
    /// (batch, hidden) and the new state. The same bits as [`forward`](Self::forward) on a
    /// one-step sequence.
    pub fn step(&self, x: &Tensor, state: &LstmState) -> Result<(Tensor, LstmState)> {
        let (y, s) = self.forward(&x.unsqueeze(1)?, Some(state))?;
        Ok((y.squeeze(1)?, s))
    }

    fn check<'s>(&self, s: &'s LstmState, batch: usize) -> Result<&'s LstmState> {
        let want = [batch, self.hidden];
        let ok = s.h.len() == self.layers.len()
            && s.c.len() == self.layers.len()
            && s.h.iter().chain(&s.c).all(|t| t.dims() == want);
        if !ok {
            return Err(AttributeError::Mismatch(format!(
                "an LSTM state for {} layers of {want:?} got {} h and {} c tensors of shapes {:?}",
                self.layers.len(),
                s.h.len(),
                s.c.len(),
                s.h.iter()
                    .chain(&s.c)
                    .map(|t| t.dims().to_vec())
                    .collect::<Vec<_>>()
            )));
        }
        Ok(s)
    }

    /// `xp` = x W_ihᵀ + b_ih + b_hh of one step, (batch, 4h).
    fn cell(&self, layer: &Layer, xp: &Tensor, h: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
        let hd = self.hidden;
        let gates = (xp + h.matmul(&layer.w_hh.t()?)?)?;
        let sig = candle_nn::ops::sigmoid(&gates)?;
        let i = sig.narrow(1, 0, hd)?;
        let f = sig.narrow(1, hd, hd)?;
        let o = sig.narrow(1, 3 * hd, hd)?;
        let g = gates.narrow(1, 2 * hd, hd)?.tanh()?;
        let c = ((f * c)? + (i * g)?)?;
        let h = (o * c.tanh()?)?;
        Ok((h, c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Params;
    use crate::nn::test_util::{assert_all_grads, random};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn lstm(layers: usize, rng: &mut ChaCha8Rng) -> (Lstm, Params) {
        let mut p = Params::new(&Device::Cpu);
        let l = Lstm::new(p.pp("lstm"), 3, 4, layers, rng).unwrap();
        (l, p)
    }

    /// PyTorch's LSTM equations in f64 loops, from the variables of `p`.
    fn reference(p: &Params, layers: usize, x: &[Vec<Vec<f32>>]) -> Vec<Vec<Vec<f64>>> {
        let get = |name: &str| -> Vec<Vec<f64>> {
            let t = p.get(name).unwrap().as_tensor().clone();
            let t = if t.rank() == 1 {
                t.unsqueeze(1).unwrap()
            } else {
                t
            };
            t.to_vec2::<f32>()
                .unwrap()
                .into_iter()
                .map(|r| r.into_iter().map(f64::from).collect())
                .collect()
        };
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let mut seq: Vec<Vec<Vec<f64>>> = x
            .iter()
            .map(|s| {
                s.iter()
                    .map(|r| r.iter().map(|&v| f64::from(v)).collect())
                    .collect()
            })
            .collect();
        for l in 0..layers {
            let (wi, wh) = (
                get(&format!("lstm.{l}.weight_ih")),
                get(&format!("lstm.{l}.weight_hh")),
            );
            let (bi, bh) = (
                get(&format!("lstm.{l}.bias_ih")),
                get(&format!("lstm.{l}.bias_hh")),
            );
            let hd = wh[0].len();
            for s in &mut seq {
                let (mut h, mut c) = (vec![0.0; hd], vec![0.0; hd]);
                for x in s.iter_mut() {
                    let z: Vec<f64> = (0..4 * hd)
                        .map(|r| {
                            bi[r][0]
                                + bh[r][0]
                                + wi[r].iter().zip(x.iter()).map(|(w, v)| w * v).sum::<f64>()
                                + wh[r].iter().zip(&h).map(|(w, v)| w * v).sum::<f64>()
                        })
                        .collect();
                    for k in 0..hd {
                        let (i, f, g, o) = (
                            sig(z[k]),
                            sig(z[hd + k]),
                            z[2 * hd + k].tanh(),
                            sig(z[3 * hd + k]),
                        );
                        c[k] = f * c[k] + i * g;
                        h[k] = o * c[k].tanh();
                    }
                    *x = h.clone();
                }
            }
        }
        seq
    }

    #[test]
    fn matches_the_pytorch_equations() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for layers in [1, 2] {
            let (l, p) = lstm(layers, &mut rng);
            let x = random(&[2, 5, 3], &mut rng);
            let (y, state) = l.forward(&x, None).unwrap();
            assert_eq!(y.dims(), &[2, 5, 4]);
            assert_eq!(state.h.len(), layers);
            let want = reference(&p, layers, &x.to_vec3::<f32>().unwrap());
            for (a, b) in y
                .to_vec3::<f32>()
                .unwrap()
                .iter()
                .flatten()
                .flatten()
                .zip(want.iter().flatten().flatten())
            {
                assert!((f64::from(*a) - b).abs() < 1e-5, "{a} vs {b}");
            }
            // The final state's top h is the last output.
            let last = y.narrow(1, 4, 1).unwrap().squeeze(1).unwrap();
            assert_eq!(
                last.to_vec2::<f32>().unwrap(),
                state.top().unwrap().to_vec2::<f32>().unwrap()
            );
        }
    }

    #[test]
    fn stepping_equals_the_sequence() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (l, _) = lstm(2, &mut rng);
        let x = random(&[3, 4, 3], &mut rng);
        let (y, end) = l.forward(&x, None).unwrap();
        let mut s = l.zero_state(3, &Device::Cpu).unwrap();
        for t in 0..4 {
            let (h, next) = l
                .step(&x.narrow(1, t, 1).unwrap().squeeze(1).unwrap(), &s)
                .unwrap();
            let want = y.narrow(1, t, 1).unwrap().squeeze(1).unwrap();
            assert_eq!(h.to_vec2::<f32>().unwrap(), want.to_vec2::<f32>().unwrap());
            s = next;
        }
        assert_eq!(
            s.c[1].to_vec2::<f32>().unwrap(),
            end.c[1].to_vec2::<f32>().unwrap()
        );
        // Two halves with the state carried over equal the whole.
        let (a, mid) = l.forward(&x.narrow(1, 0, 2).unwrap(), None).unwrap();
        let (b, _) = l
            .forward(&x.narrow(1, 2, 2).unwrap(), Some(&mid.detach()))
            .unwrap();
        let whole = Tensor::cat(&[a, b], 1).unwrap();
        assert_eq!(whole.to_vec3::<f32>().unwrap(), y.to_vec3::<f32>().unwrap());
        let e = l
            .step(&random(&[2, 3], &mut rng), &s)
            .unwrap_err()
            .to_string();
        assert!(e.contains("LSTM state"), "{e}");
        assert!(l.forward(&random(&[3, 4, 5], &mut rng), None).is_err());
    }

    #[test]
    fn every_variable_gets_a_gradient_that_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (l, p) = lstm(2, &mut rng);
        assert_eq!(p.vars().len(), 8);
        assert!(p.decays("lstm.1.weight_hh") && !p.decays("lstm.1.bias_hh"));
        let x = random(&[2, 6, 3], &mut rng);
        let r = random(&[2, 6, 4], &mut rng);
        let loss = |l: &Lstm| {
            (l.forward(&x, None).unwrap().0 * &r)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        assert_all_grads(&p, &loss(&l));
        // d loss / d weight_hh[0][1] of the bottom layer, against a central difference in f64
        // terms of two f32 forwards.
        let grads = loss(&l).backward().unwrap();
        let var = p.get("lstm.0.weight_hh").unwrap();
        let g = grads
            .get(var.as_tensor())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()[0][1];
        let w0 = var.as_tensor().to_vec2::<f32>().unwrap();
        let eps = 1e-2f32;
        let at = |delta: f32| {
            let mut w = w0.clone();
            w[0][1] += delta;
            var.set(&Tensor::new(w, &Device::Cpu).unwrap()).unwrap();
            // The layer keeps its own handle on the variable's storage.
            f64::from(loss(&l).to_scalar::<f32>().unwrap())
        };
        let numeric = (at(eps) - at(-eps)) / (2.0 * f64::from(eps));
        assert!(
            (numeric - f64::from(g)).abs() < 2e-3 * (1.0 + numeric.abs()),
            "{numeric} vs {g}"
        );
    }
}
