//! Basic layers: linear, layer norm, seeded dropout and an MLP.

use candle_core::Tensor;
use rand::{Rng, RngExt};

use super::params::{Init, Scope};
use crate::error::{AttributeError, Result};

/// The fewest rows for which a [frozen](Linear::frozen) layer multiplies by its transposed
/// copy. gemm takes another path for one to four rows, whose sums run in another order
/// when the weight's layout differs (measured for the widths of this workspace: one row
/// differs always, up to four for narrow outputs); from eight rows on the bits are the
/// same, and fewer rows gain nothing from the copy anyway.
const FROZEN_MIN_ROWS: usize = 8;

/// `y = x Wᵀ + b` over the last axis of `x` (any rank ≥ 2), as PyTorch's `nn.Linear`;
/// variables `weight` (out, in) and `bias` (out), both uniform in ±1/√in.
#[derive(Clone, Debug)]
pub struct Linear {
    w: Tensor,
    b: Option<Tensor>,
    /// A [frozen](Linear::frozen) layer's weight, transposed and contiguous: the matrix
    /// product then reads it row by row instead of packing a transposed view every call.
    wt: Option<Tensor>,
}

impl Linear {
    /// A layer of `din` inputs and `dout` outputs with a bias. The weight is drawn before
    /// the bias, row-major, from `rng`.
    pub fn new(
        s: Scope<'_>,
        din: usize,
        dout: usize,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Linear> {
        Linear::build(s, din, dout, true, rng)
    }

    /// A layer without a bias.
    pub fn no_bias(
        s: Scope<'_>,
        din: usize,
        dout: usize,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Linear> {
        Linear::build(s, din, dout, false, rng)
    }

    fn build(
        mut s: Scope<'_>,
        din: usize,
        dout: usize,
        bias: bool,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Linear> {
        let w = s.decayed_var("weight", &[dout, din], Init::fan_in(din), rng)?;
        let b = bias
            .then(|| s.var("bias", &[dout], Init::fan_in(din), rng))
            .transpose()?;
        Ok(Linear { w, b, wt: None })
    }

    /// A snapshot of the layer for inference: copies of its weight and bias, outside any
    /// gradient graph, with the weight also kept transposed. It computes the bits of the
    /// layer it was taken from (the product sums in the same order; the unit tests check
    /// it), 5–50% faster for the few-row inputs of a policy step (measured at 17–34 rows);
    /// later updates of the original's variables do not reach it.
    pub fn frozen(&self) -> Result<Linear> {
        Ok(Linear {
            w: self.w.copy()?.detach(),
            b: self
                .b
                .as_ref()
                .map(|b| b.copy().map(|b| b.detach()))
                .transpose()?,
            wt: Some(self.w.t()?.contiguous()?.detach()),
        })
    }

    /// The weight, (out, in).
    pub fn weight(&self) -> &Tensor {
        &self.w
    }

    /// The bias, (out), if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.b.as_ref()
    }

    /// `x` of shape (…, in) to (…, out). Leading axes are flattened into one matrix
    /// product, so a (n, t, in) input computes the same bits as its (n·t, in) rows.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        if dims.len() < 2 {
            return Err(AttributeError::Mismatch(format!(
                "a linear layer wants an input of rank 2 or more, got shape {dims:?}"
            )));
        }
        if dims.len() == 2 {
            return self.forward_2d(x);
        }
        let din = dims[dims.len() - 1];
        let rows = x.elem_count() / din.max(1);
        let y = self.forward_2d(&x.reshape((rows, din))?)?;
        let mut out = dims.to_vec();
        let last = out.len() - 1;
        out[last] = self.w.dim(0)?;
        Ok(y.reshape(out)?)
    }

    fn forward_2d(&self, x: &Tensor) -> Result<Tensor> {
        let y = match &self.wt {
            Some(wt) if x.dim(0)? >= FROZEN_MIN_ROWS => x.matmul(wt)?,
            _ => x.matmul(&self.w.t()?)?,
        };
        Ok(match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

/// Layer normalisation over the last axis with a learned gain (`weight`, ones) and shift
/// (`bias`, zeros), eps 1e-5 as PyTorch. Written with `candle_nn::ops::layer_norm_slow`:
/// candle's fused layer norm carries no gradient (CANDLE-NOTES, trap 1).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    g: Tensor,
    b: Tensor,
    eps: f32,
}

impl LayerNorm {
    /// A norm over `d` features.
    pub fn new(mut s: Scope<'_>, d: usize) -> Result<LayerNorm> {
        let g = s.const_var("weight", &[d], 1.0)?;
        let b = s.const_var("bias", &[d], 0.0)?;
        Ok(LayerNorm { g, b, eps: 1e-5 })
    }

    /// A snapshot for inference: copies of the gain and shift outside any gradient graph
    /// (see [`Linear::frozen`]).
    pub fn frozen(&self) -> Result<LayerNorm> {
        Ok(LayerNorm {
            g: self.g.copy()?.detach(),
            b: self.b.copy()?.detach(),
            eps: self.eps,
        })
    }

    /// `x` of shape (…, d), normalised over d.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::ops::layer_norm_slow(
            x, &self.g, &self.b, self.eps,
        )?)
    }
}

/// Seeded inverted dropout: in training keeps each value with probability 1 − p and scales
/// it by 1 / (1 − p), the mask drawn from the caller's RNG (one `random::<f32>()` per value,
/// row-major), because candle's CPU RNG cannot be seeded (CANDLE-NOTES, trap 2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dropout {
    p: f32,
}

impl Dropout {
    /// Dropout with probability `p` in [0, 1).
    pub fn new(p: f32) -> Result<Dropout> {
        if !(0.0..1.0).contains(&p) {
            return Err(AttributeError::InvalidConfig {
                field: "dropout",
                value: p.to_string(),
                expected: "a probability in [0, 1)",
            });
        }
        Ok(Dropout { p })
    }

    /// The probability.
    pub fn p(&self) -> f32 {
        self.p
    }

    /// The identity (evaluation).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.clone())
    }

    /// With masks from `rng` in training (`Some`), the identity in evaluation (`None`) or
    /// when p = 0 (no values are drawn then).
    pub fn forward_t<R: Rng + ?Sized>(&self, x: &Tensor, rng: Option<&mut R>) -> Result<Tensor> {
        let Some(rng) = rng else {
            return Ok(x.clone());
        };
        if self.p == 0.0 {
            return Ok(x.clone());
        }
        let scale = 1.0 / (1.0 - self.p);
        let mask: Vec<f32> = (0..x.elem_count())
            .map(|_| {
                if rng.random::<f32>() < self.p {
                    0.0
                } else {
                    scale
                }
            })
            .collect();
        let mask = Tensor::from_vec(mask, x.shape(), x.device())?;
        Ok(x.mul(&mask)?)
    }
}

/// Linear layers with ReLU between them (and dropout after each ReLU), named `0`, `1`, …
/// in their scope. By default the last layer is linear; [`activate_output`](Self::activate_output)
/// puts ReLU and dropout after it too.
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    dropout: Dropout,
    activate_output: bool,
}

impl Mlp {
    /// Layers of widths `dims[0] → dims[1] → … → dims[k]` (at least two entries), dropout
    /// probability `dropout` after each hidden ReLU. Weights are drawn layer by layer.
    pub fn new(
        mut s: Scope<'_>,
        dims: &[usize],
        dropout: f32,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Mlp> {
        if dims.len() < 2 {
            return Err(AttributeError::InvalidConfig {
                field: "mlp dims",
                value: format!("{dims:?}"),
                expected: "at least an input and an output width",
            });
        }
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::new(s.pp(&i.to_string()), w[0], w[1], rng))
            .collect::<Result<Vec<_>>>()?;
        Ok(Mlp {
            layers,
            dropout: Dropout::new(dropout)?,
            activate_output: false,
        })
    }

    /// A snapshot for inference, layer by layer (see [`Linear::frozen`]).
    pub fn frozen(&self) -> Result<Mlp> {
        Ok(Mlp {
            layers: self
                .layers
                .iter()
                .map(Linear::frozen)
                .collect::<Result<_>>()?,
            dropout: self.dropout,
            activate_output: self.activate_output,
        })
    }

    /// ReLU and dropout after the last layer too (a stack of hidden layers).
    pub fn activate_output(mut self) -> Mlp {
        self.activate_output = true;
        self
    }

    /// The layers.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// Without dropout.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_t::<rand_chacha::ChaCha8Rng>(x, None)
    }

    /// With dropout masks from `rng` when it is `Some`.
    pub fn forward_t<R: Rng + ?Sized>(
        &self,
        x: &Tensor,
        mut rng: Option<&mut R>,
    ) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i < last || self.activate_output {
                h = self.dropout.forward_t(&h.relu()?, rng.as_deref_mut())?;
            }
        }
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Params;
    use crate::nn::test_util::{assert_all_grads, bits, random};
    use candle_core::Device;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_frozen_linear_gives_the_bits_of_the_layer() {
        // The widths of the attribute module, the policy and the selector, from one row to
        // more than gemm's small-matrix size.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut p = Params::new(&Device::Cpu);
        let shapes = [
            (384, 128),
            (128, 384),
            (128, 128),
            (128, 256),
            (256, 128),
            (256, 512),
            (512, 64),
            (64, 192),
            (1536, 256),
        ];
        for (i, (din, dout)) in shapes.into_iter().enumerate() {
            let l = Linear::new(p.pp(&i.to_string()), din, dout, &mut rng).unwrap();
            let f = l.frozen().unwrap();
            for rows in [1, 2, 3, 4, 7, 8, 9, 17, 34, 64, 65, 70, 130] {
                let x = random(&[rows, din], &mut rng);
                let (a, b) = (l.forward(&x).unwrap(), f.forward(&x).unwrap());
                assert!(bits(&a) == bits(&b), "{din} → {dout}, {rows} rows");
            }
        }
    }

    #[test]
    fn linear_shapes_and_rank_3_equals_its_rows() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut p = Params::new(&Device::Cpu);
        let l = Linear::new(p.pp("l"), 5, 3, &mut rng).unwrap();
        let x = random(&[2, 4, 5], &mut rng);
        let y = l.forward(&x).unwrap();
        assert_eq!(y.dims(), &[2, 4, 3]);
        let rows = l.forward(&x.reshape((8, 5)).unwrap()).unwrap();
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            rows.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert!(
            l.forward(&Tensor::zeros(5, candle_core::DType::F32, &Device::Cpu).unwrap())
                .is_err()
        );
        // y = x Wᵀ + b by hand for one row.
        let w = l.weight().to_vec2::<f32>().unwrap();
        let b = l.bias().unwrap().to_vec1::<f32>().unwrap();
        let x0 = x.get(1).unwrap().get(2).unwrap().to_vec1::<f32>().unwrap();
        let y0 = y.get(1).unwrap().get(2).unwrap().to_vec1::<f32>().unwrap();
        for o in 0..3 {
            let want: f32 = b[o] + (0..5).map(|i| w[o][i] * x0[i]).sum::<f32>();
            assert!((y0[o] - want).abs() < 1e-5);
        }
        let nb = Linear::no_bias(p.pp("nb"), 5, 3, &mut rng).unwrap();
        assert!(nb.bias().is_none() && p.get("nb.bias").is_none());
    }

    #[test]
    fn layer_norm_normalises_and_dropout_is_seeded() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut p = Params::new(&Device::Cpu);
        let ln = LayerNorm::new(p.pp("ln"), 6).unwrap();
        let y = ln
            .forward(&(random(&[3, 6], &mut rng) * 10.0).unwrap())
            .unwrap();
        for row in y.to_vec2::<f32>().unwrap() {
            let mean = row.iter().sum::<f32>() / 6.0;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 6.0;
            assert!(
                mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-3,
                "{mean} {var}"
            );
        }
        let d = Dropout::new(0.25).unwrap();
        let x = Tensor::ones((40, 50), candle_core::DType::F32, &Device::Cpu).unwrap();
        let mask = |seed| {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            d.forward_t(&x, Some(&mut r))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let a = mask(5);
        assert_eq!(a, mask(5));
        assert_ne!(a, mask(6));
        let dropped = a.iter().filter(|&&v| v == 0.0).count();
        assert!((400..600).contains(&dropped), "{dropped} of 2000");
        assert!(a.iter().all(|&v| v == 0.0 || (v - 4.0 / 3.0).abs() < 1e-6));
        let eval = d.forward_t::<ChaCha8Rng>(&x, None).unwrap();
        assert_eq!(eval.sum_all().unwrap().to_scalar::<f32>().unwrap(), 2000.0);
        assert!(Dropout::new(1.0).is_err());
    }

    #[test]
    fn every_variable_gets_a_gradient() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut p = Params::new(&Device::Cpu);
        let ln = LayerNorm::new(p.pp("ln"), 7).unwrap();
        let mlp = Mlp::new(p.pp("mlp"), &[7, 9, 4], 0.1, &mut rng).unwrap();
        let x = random(&[5, 7], &mut rng);
        let y = mlp
            .forward_t(&ln.forward(&x).unwrap(), Some(&mut rng))
            .unwrap();
        assert_eq!(y.dims(), &[5, 4]);
        assert_all_grads(&p, &y);
        let names: Vec<&str> = p.vars().keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "ln.bias",
                "ln.weight",
                "mlp.0.bias",
                "mlp.0.weight",
                "mlp.1.bias",
                "mlp.1.weight"
            ]
        );
    }

    #[test]
    fn mlp_activates_its_output_only_when_asked() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut p = Params::new(&Device::Cpu);
        let plain = Mlp::new(p.pp("a"), &[4, 8, 6], 0.0, &mut rng).unwrap();
        let hidden = Mlp::new(p.pp("b"), &[4, 8, 6], 0.0, &mut rng)
            .unwrap()
            .activate_output();
        let x = random(&[20, 4], &mut rng);
        let neg = |t: Tensor| {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .any(|&v| v < 0.0)
        };
        assert!(neg(plain.forward(&x).unwrap()));
        assert!(!neg(hidden.forward(&x).unwrap()));
    }
}
