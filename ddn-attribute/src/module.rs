//! The attribute module: (demand feature, object feature) → attribute feature.
//!
//! Paper, Section 4.1: the demand's text feature and the object's feature are concatenated and
//! mapped by a transformer encoder followed by a two-layer MLP to a 512-d attribute feature.
//! Here the two features enter as two tokens (each projected to `d_model`, plus a learned
//! type embedding), so the encoder's attention mixes demand and object; the two output tokens
//! are concatenated and passed through the MLP head. The `mlp` preset is the paper's ablation:
//! the transformer is replaced by an MLP over the concatenated projections.
//!
//! Activations are ReLU, as in PyTorch's `nn.TransformerEncoderLayer` default (the paper does
//! not name one); GELU's tanh and power kernels took 18% of a training step on this CPU.
//!
//! Every operation here carries a gradient: layer norm and softmax are written out
//! (`layer_norm_slow`, `ops::softmax`) because candle's fused kernels have no backward pass,
//! and weights and dropout masks come from the caller's seeded RNG because candle's CPU RNG
//! cannot be seeded.

use std::collections::BTreeMap;

use candle_core::{D, DType, Device, Tensor, Var};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::error::{AttributeError, Result};

/// What sits between the input projections and the MLP head.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Backbone {
    /// A pre-norm transformer encoder over the (demand, object) token pair.
    Transformer {
        /// Encoder layers.
        layers: usize,
        /// Attention heads; must divide `d_model`.
        heads: usize,
        /// Hidden width of each layer's feed-forward block.
        ffn_dim: usize,
    },
    /// The paper's ablation: an MLP (ReLU between layers) over the concatenated projections.
    Mlp {
        /// Hidden layers of width `2 * d_model`.
        layers: usize,
    },
}

/// Sizes of an [`AttributeModule`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AttributeConfig {
    /// Dimension of the demand's text feature (384 for all-MiniLM-L6-v2).
    pub demand_dim: usize,
    /// Dimension of an object's feature (from an [`ObjectEncoder`](crate::ObjectEncoder)).
    pub object_dim: usize,
    /// Width of the two tokens inside the backbone.
    pub d_model: usize,
    /// The backbone.
    pub backbone: Backbone,
    /// Hidden width of the two-layer MLP head.
    pub head_hidden: usize,
    /// Dimension of the attribute feature (512 in the paper).
    pub out_dim: usize,
    /// Dropout probability during training, in [0, 1).
    pub dropout: f32,
}

impl AttributeConfig {
    /// The paper's architecture (6-layer transformer encoder, then a 2-layer MLP to 512-d),
    /// narrowed for a 2-core CPU: tokens of width 128 with 4 heads and a 256-wide
    /// feed-forward block (1.29 M parameters with 384-d inputs). The paper's encoder is
    /// wider (CLIP-sized), but the input is only two tokens and the training set a few
    /// thousand demand-object pairs, so the narrow encoder trains in minutes here while
    /// keeping the depth, the attention between demand and object, and the 512-d output.
    pub fn paper(demand_dim: usize, object_dim: usize) -> AttributeConfig {
        AttributeConfig {
            demand_dim,
            object_dim,
            d_model: 128,
            backbone: Backbone::Transformer {
                layers: 6,
                heads: 4,
                ffn_dim: 256,
            },
            head_hidden: 512,
            out_dim: 512,
            dropout: 0.1,
        }
    }

    /// The paper's ablation: the transformer replaced by a 2-hidden-layer MLP, everything
    /// else as [`paper`](Self::paper).
    pub fn mlp(demand_dim: usize, object_dim: usize) -> AttributeConfig {
        AttributeConfig {
            backbone: Backbone::Mlp { layers: 2 },
            ..AttributeConfig::paper(demand_dim, object_dim)
        }
    }

    /// A preset by name: `paper` or `mlp`.
    pub fn preset(name: &str, demand_dim: usize, object_dim: usize) -> Result<AttributeConfig> {
        match name {
            "paper" => Ok(AttributeConfig::paper(demand_dim, object_dim)),
            "mlp" => Ok(AttributeConfig::mlp(demand_dim, object_dim)),
            _ => Err(AttributeError::InvalidConfig {
                field: "preset",
                value: name.to_owned(),
                expected: "paper or mlp",
            }),
        }
    }

    /// Checks every size once, up front.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("demand_dim", self.demand_dim),
            ("object_dim", self.object_dim),
            ("d_model", self.d_model),
            ("head_hidden", self.head_hidden),
            ("out_dim", self.out_dim),
        ];
        for (field, v) in positive {
            if v == 0 {
                return Err(AttributeError::InvalidConfig {
                    field,
                    value: v.to_string(),
                    expected: "a positive size",
                });
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(AttributeError::InvalidConfig {
                field: "dropout",
                value: self.dropout.to_string(),
                expected: "a probability in [0, 1)",
            });
        }
        match self.backbone {
            Backbone::Transformer {
                layers,
                heads,
                ffn_dim,
            } => {
                if layers == 0 || ffn_dim == 0 {
                    return Err(AttributeError::InvalidConfig {
                        field: "backbone.layers / backbone.ffn_dim",
                        value: format!("{layers} / {ffn_dim}"),
                        expected: "positive sizes",
                    });
                }
                if heads == 0 || !self.d_model.is_multiple_of(heads) {
                    return Err(AttributeError::InvalidConfig {
                        field: "backbone.heads",
                        value: heads.to_string(),
                        expected: "a positive divisor of d_model",
                    });
                }
            }
            Backbone::Mlp { .. } => {}
        }
        Ok(())
    }
}

/// Named tensors as shapes and flat f32 values (what checkpoints hold).
pub type FlatTensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// `t` as (shape, flat values), one entry of [`FlatTensors`].
pub(crate) fn flatten(t: &Tensor) -> Result<(Vec<usize>, Vec<f32>)> {
    Ok((t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?))
}

/// The tensor `key` of `values`, which must have shape `dims`; `what` names the kind of
/// tensor in the errors ("model", "optimiser").
pub(crate) fn restore(
    values: &FlatTensors,
    key: &str,
    dims: &[usize],
    what: &str,
) -> Result<Tensor> {
    let (shape, flat) = values.get(key).ok_or_else(|| {
        AttributeError::Mismatch(format!("checkpoint has no {what} tensor {key:?}"))
    })?;
    if shape.as_slice() != dims {
        return Err(AttributeError::Mismatch(format!(
            "{what} tensor {key:?} has shape {shape:?} in the checkpoint, want {dims:?}"
        )));
    }
    Ok(Tensor::from_vec(
        flat.clone(),
        shape.as_slice(),
        &Device::Cpu,
    )?)
}

/// The trainable variables of a module, by name (sorted, so saving and iterating are
/// deterministic).
#[derive(Debug, Default)]
pub struct Params {
    vars: BTreeMap<String, Var>,
}

impl Params {
    fn add(&mut self, name: String, shape: &[usize], values: Vec<f32>) -> Result<Tensor> {
        let t = Tensor::from_vec(values, shape, &Device::Cpu)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.vars.insert(name, var);
        Ok(out)
    }

    /// The variables, by name.
    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// Scalar parameters in all.
    pub fn num_params(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Every variable as flat f32 values with its shape.
    pub fn export(&self) -> Result<FlatTensors> {
        self.vars
            .iter()
            .map(|(k, v)| Ok((k.clone(), flatten(v.as_tensor())?)))
            .collect()
    }

    /// Overwrites every variable from `values` (names prefixed by `prefix`); a missing name
    /// or another shape is an error naming it.
    pub fn import(&self, prefix: &str, values: &FlatTensors) -> Result<()> {
        for (name, var) in &self.vars {
            var.set(&restore(
                values,
                &format!("{prefix}{name}"),
                var.dims(),
                "model",
            )?)?;
        }
        Ok(())
    }
}

/// Uniform in ±1/√fan_in, PyTorch's default for `nn.Linear` weights and biases.
fn uniform(rng: &mut impl Rng, n: usize, fan_in: usize) -> Vec<f32> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

#[derive(Clone, Debug)]
struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    fn new(
        params: &mut Params,
        name: &str,
        din: usize,
        dout: usize,
        rng: &mut impl Rng,
    ) -> Result<Linear> {
        let w = params.add(
            format!("{name}.weight"),
            &[dout, din],
            uniform(rng, dout * din, din),
        )?;
        let b = params.add(format!("{name}.bias"), &[dout], uniform(rng, dout, din))?;
        Ok(Linear { w, b })
    }

    /// `x` of shape (n, din) to (n, dout).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(&self.w.t()?)?.broadcast_add(&self.b)?)
    }
}

#[derive(Clone, Debug)]
struct LayerNorm {
    g: Tensor,
    b: Tensor,
}

impl LayerNorm {
    fn new(params: &mut Params, name: &str, d: usize) -> Result<LayerNorm> {
        let g = params.add(format!("{name}.weight"), &[d], vec![1.0; d])?;
        let b = params.add(format!("{name}.bias"), &[d], vec![0.0; d])?;
        Ok(LayerNorm { g, b })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::ops::layer_norm_slow(x, &self.g, &self.b, 1e-5)?)
    }
}

/// Seeded inverted dropout: keeps each value with probability 1 − p and scales it by
/// 1 / (1 − p). `None` (evaluation) or p = 0 is the identity.
fn dropout<R: Rng>(x: &Tensor, p: f32, rng: Option<&mut R>) -> Result<Tensor> {
    let Some(rng) = rng else {
        return Ok(x.clone());
    };
    if p == 0.0 {
        return Ok(x.clone());
    }
    let scale = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..x.elem_count())
        .map(|_| if rng.random::<f32>() < p { 0.0 } else { scale })
        .collect();
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?;
    Ok(x.mul(&mask)?)
}

#[derive(Clone, Debug)]
struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ln2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    heads: usize,
}

impl Block {
    /// `x` of shape (n, t, d).
    fn forward<R: Rng>(&self, x: &Tensor, p: f32, mut rng: Option<&mut R>) -> Result<Tensor> {
        let (n, t, d) = x.dims3()?;
        let (h, dh) = (self.heads, d / self.heads);
        let flat = self.ln1.forward(x)?.reshape((n * t, d))?;
        let qkv = self.qkv.forward(&flat)?.reshape((n, t, 3, h, dh))?;
        let q = (qkv.narrow(2, 0, 1)?.squeeze(2)? * (1.0 / (dh as f64).sqrt()))?; // (n, t, h, dh)
        let k = qkv.narrow(2, 1, 1)?.squeeze(2)?;
        let v = qkv.narrow(2, 2, 1)?.squeeze(2)?;
        // Token by token: with two tokens, t² dot products over the contiguous last axis are
        // far cheaper (forward and backward) than batched t×t matmuls or 5-D broadcasts,
        // whose gradients are strided reductions.
        let token = |x: &Tensor, i: usize| -> Result<Tensor> {
            Ok(x.narrow(1, i, 1)?.squeeze(1)?.contiguous()?)
        };
        let ks = (0..t).map(|j| token(&k, j)).collect::<Result<Vec<_>>>()?; // (n, h, dh) each
        let vs = (0..t).map(|j| token(&v, j)).collect::<Result<Vec<_>>>()?;
        let mut outs = Vec::with_capacity(t);
        for i in 0..t {
            let qi = token(&q, i)?;
            let scores = ks
                .iter()
                .map(|kj| Ok((&qi * kj)?.sum_keepdim(D::Minus1)?))
                .collect::<Result<Vec<_>>>()?;
            let attn = candle_nn::ops::softmax(&Tensor::cat(&scores, D::Minus1)?, D::Minus1)?; // (n, h, t)
            let mut o = attn.narrow(D::Minus1, 0, 1)?.broadcast_mul(&vs[0])?;
            for (j, vj) in vs.iter().enumerate().skip(1) {
                o = (o + attn.narrow(D::Minus1, j, 1)?.broadcast_mul(vj)?)?;
            }
            outs.push(o);
        }
        let mixed = Tensor::stack(&outs, 1)?.reshape((n * t, d))?; // (n, t, h, dh) → rows
        let attn_out = dropout(&self.proj.forward(&mixed)?, p, rng.as_deref_mut())?;
        let x = (x + attn_out.reshape((n, t, d))?)?;
        let y = self.ln2.forward(&x)?.reshape((n * t, d))?;
        let y = self.ff2.forward(&self.ff1.forward(&y)?.relu()?)?;
        let y = dropout(&y, p, rng)?;
        Ok((x + y.reshape((n, t, d))?)?)
    }
}

#[derive(Clone, Debug)]
enum BackboneImpl {
    Transformer {
        type_emb: Tensor,
        blocks: Vec<Block>,
        ln_f: LayerNorm,
    },
    Mlp(Vec<Linear>),
}

/// The attribute module (see the module docs). Build it with [`AttributeModule::new`]; its
/// variables live in the returned [`Params`].
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use ddn_attribute::{AttributeConfig, AttributeModule, l2_normalize};
/// use rand::SeedableRng;
///
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
/// let cfg = AttributeConfig::paper(384, 384);
/// let (module, params) = AttributeModule::new(&cfg, &mut rng)?;
/// assert_eq!(params.num_params(), 1_288_192);
/// // Three (demand, object) pairs of 384-d text features.
/// let demand = Tensor::ones((3, 384), DType::F32, &Device::Cpu)?;
/// let object = (Tensor::arange(0f32, 1152.0, &Device::Cpu)?.reshape((3, 384))? * 1e-3)?;
/// let attributes = l2_normalize(&module.forward(&demand, &object)?)?;
/// assert_eq!(attributes.dims(), &[3, 512]);
/// // Same seed, same weights, same bits.
/// let mut again = rand_chacha::ChaCha8Rng::seed_from_u64(7);
/// let (twin, _) = AttributeModule::new(&cfg, &mut again)?;
/// let twin_out = l2_normalize(&twin.forward(&demand, &object)?)?;
/// assert_eq!(attributes.to_vec2::<f32>()?, twin_out.to_vec2::<f32>()?);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Clone, Debug)]
pub struct AttributeModule {
    cfg: AttributeConfig,
    demand_in: Linear,
    object_in: Linear,
    backbone: BackboneImpl,
    head1: Linear,
    head2: Linear,
}

impl AttributeModule {
    /// A module of `cfg` with weights drawn from `rng` (uniform ±1/√fan_in for linear layers,
    /// N(0, 0.02²)-like small uniform values for the token-type embedding, unit layer norms).
    pub fn new(cfg: &AttributeConfig, rng: &mut impl Rng) -> Result<(AttributeModule, Params)> {
        cfg.validate()?;
        let mut params = Params::default();
        let d = cfg.d_model;
        let demand_in = Linear::new(&mut params, "demand_in", cfg.demand_dim, d, rng)?;
        let object_in = Linear::new(&mut params, "object_in", cfg.object_dim, d, rng)?;
        let backbone = match cfg.backbone {
            Backbone::Transformer {
                layers,
                heads,
                ffn_dim,
            } => {
                let type_emb = params.add(
                    "type_embedding".into(),
                    &[2, d],
                    (0..2 * d)
                        .map(|_| rng.random_range(-0.035f32..0.035))
                        .collect(),
                )?;
                let mut blocks = Vec::with_capacity(layers);
                for l in 0..layers {
                    let n = format!("encoder.{l}");
                    blocks.push(Block {
                        ln1: LayerNorm::new(&mut params, &format!("{n}.ln1"), d)?,
                        qkv: Linear::new(&mut params, &format!("{n}.qkv"), d, 3 * d, rng)?,
                        proj: Linear::new(&mut params, &format!("{n}.proj"), d, d, rng)?,
                        ln2: LayerNorm::new(&mut params, &format!("{n}.ln2"), d)?,
                        ff1: Linear::new(&mut params, &format!("{n}.ff1"), d, ffn_dim, rng)?,
                        ff2: Linear::new(&mut params, &format!("{n}.ff2"), ffn_dim, d, rng)?,
                        heads,
                    });
                }
                let ln_f = LayerNorm::new(&mut params, "encoder.ln_f", d)?;
                BackboneImpl::Transformer {
                    type_emb,
                    blocks,
                    ln_f,
                }
            }
            Backbone::Mlp { layers } => {
                let mut lins = Vec::with_capacity(layers);
                for l in 0..layers {
                    lins.push(Linear::new(
                        &mut params,
                        &format!("mlp.{l}"),
                        2 * d,
                        2 * d,
                        rng,
                    )?);
                }
                BackboneImpl::Mlp(lins)
            }
        };
        let head1 = Linear::new(&mut params, "head.0", 2 * d, cfg.head_hidden, rng)?;
        let head2 = Linear::new(&mut params, "head.1", cfg.head_hidden, cfg.out_dim, rng)?;
        Ok((
            AttributeModule {
                cfg: cfg.clone(),
                demand_in,
                object_in,
                backbone,
                head1,
                head2,
            },
            params,
        ))
    }

    /// Its configuration.
    pub fn config(&self) -> &AttributeConfig {
        &self.cfg
    }

    /// Attribute features, without dropout: `demand` (n, demand_dim) and `object`
    /// (n, object_dim) row by row to (n, out_dim). Not normalised.
    pub fn forward(&self, demand: &Tensor, object: &Tensor) -> Result<Tensor> {
        self.forward_impl::<rand_chacha::ChaCha8Rng>(demand, object, None)
    }

    /// [`forward`](Self::forward) with dropout masks drawn from `rng`, for training.
    pub fn forward_train(
        &self,
        demand: &Tensor,
        object: &Tensor,
        rng: &mut impl Rng,
    ) -> Result<Tensor> {
        self.forward_impl(demand, object, Some(rng))
    }

    fn forward_impl<R: Rng>(
        &self,
        demand: &Tensor,
        object: &Tensor,
        mut rng: Option<&mut R>,
    ) -> Result<Tensor> {
        let (n, dd) = demand.dims2()?;
        let (no, od) = object.dims2()?;
        if n != no || dd != self.cfg.demand_dim || od != self.cfg.object_dim {
            return Err(AttributeError::Mismatch(format!(
                "attribute module of demand_dim {} and object_dim {} got inputs ({n}, {dd}) and ({no}, {od})",
                self.cfg.demand_dim, self.cfg.object_dim
            )));
        }
        let p = self.cfg.dropout;
        let d = self.demand_in.forward(demand)?;
        let o = self.object_in.forward(object)?;
        let h = match &self.backbone {
            BackboneImpl::Transformer {
                type_emb,
                blocks,
                ln_f,
            } => {
                let mut x = Tensor::stack(&[d, o], 1)?.broadcast_add(&type_emb.unsqueeze(0)?)?;
                for b in blocks {
                    x = b.forward(&x, p, rng.as_deref_mut())?;
                }
                ln_f.forward(&x)?.reshape((n, 2 * self.cfg.d_model))?
            }
            BackboneImpl::Mlp(lins) => {
                let mut h = Tensor::cat(&[d, o], 1)?;
                for l in lins {
                    h = dropout(&l.forward(&h)?.relu()?, p, rng.as_deref_mut())?;
                }
                h
            }
        };
        let h = dropout(&self.head1.forward(&h)?.relu()?, p, rng)?;
        self.head2.forward(&h)
    }
}

/// Rows scaled to unit L2 norm.
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let norm = x
        .sqr()?
        .sum_keepdim(D::Minus1)?
        .sqrt()?
        .clamp(1e-12, f64::MAX)?;
    Ok(x.broadcast_div(&norm)?)
}

/// A (rows, dim) f32 tensor from row vectors of one length.
pub fn rows_tensor(rows: &[Vec<f32>], dim: usize) -> Result<Tensor> {
    let mut flat = Vec::with_capacity(rows.len() * dim);
    for (i, r) in rows.iter().enumerate() {
        if r.len() != dim {
            return Err(AttributeError::Mismatch(format!(
                "row {i} has {} values, want {dim}",
                r.len()
            )));
        }
        flat.extend_from_slice(r);
    }
    Ok(Tensor::from_vec(flat, (rows.len(), dim), &Device::Cpu)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn inputs(n: usize, dd: usize, od: usize, rng: &mut ChaCha8Rng) -> (Tensor, Tensor) {
        let a: Vec<f32> = (0..n * dd)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        let b: Vec<f32> = (0..n * od)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        (
            Tensor::from_vec(a, (n, dd), &Device::Cpu).unwrap(),
            Tensor::from_vec(b, (n, od), &Device::Cpu).unwrap(),
        )
    }

    fn small(backbone: Backbone) -> AttributeConfig {
        AttributeConfig {
            demand_dim: 12,
            object_dim: 10,
            d_model: 8,
            backbone,
            head_hidden: 16,
            out_dim: 6,
            dropout: 0.1,
        }
    }

    #[test]
    fn every_variable_gets_a_gradient() {
        // CANDLE-NOTES trap 1: fused layer norm / softmax silently stop gradients.
        for backbone in [
            Backbone::Transformer {
                layers: 3,
                heads: 2,
                ffn_dim: 12,
            },
            Backbone::Mlp { layers: 2 },
        ] {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let cfg = small(backbone.clone());
            let (m, params) = AttributeModule::new(&cfg, &mut rng).unwrap();
            let (d, o) = inputs(5, 12, 10, &mut rng);
            let y = m.forward_train(&d, &o, &mut rng).unwrap();
            assert_eq!(y.dims(), &[5, 6]);
            // A loss that depends on every output non-trivially.
            let target = Tensor::arange(0f32, 30., &Device::Cpu)
                .unwrap()
                .reshape((5, 6))
                .unwrap();
            let loss = (y - target).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            for (name, var) in params.vars() {
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("{backbone:?}: no gradient for {name}"));
                let norm = g
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(norm > 0.0, "{backbone:?}: zero gradient for {name}");
            }
        }
    }

    #[test]
    fn same_seed_same_bits_and_eval_is_deterministic() {
        let cfg = small(Backbone::Transformer {
            layers: 2,
            heads: 2,
            ffn_dim: 12,
        });
        let run = || {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let (m, _) = AttributeModule::new(&cfg, &mut rng).unwrap();
            let (d, o) = inputs(4, 12, 10, &mut rng);
            let train = m
                .forward_train(&d, &o, &mut rng)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            let eval = m.forward(&d, &o).unwrap().to_vec2::<f32>().unwrap();
            (train, eval)
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b);
        // Dropout is on in training and off in evaluation.
        assert_ne!(a.0, a.1);
    }

    #[test]
    fn rows_are_independent() {
        // The attribute of a (demand, object) pair does not depend on its batch neighbours.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cfg = small(Backbone::Transformer {
            layers: 2,
            heads: 4,
            ffn_dim: 12,
        });
        let (m, _) = AttributeModule::new(&cfg, &mut rng).unwrap();
        let (d, o) = inputs(6, 12, 10, &mut rng);
        let all = m.forward(&d, &o).unwrap().to_vec2::<f32>().unwrap();
        let one = m
            .forward(&d.narrow(0, 2, 1).unwrap(), &o.narrow(0, 2, 1).unwrap())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (x, y) in all[2].iter().zip(&one[0]) {
            assert!((x - y).abs() < 1e-5);
        }
    }

    #[test]
    fn bad_configs_name_the_field() {
        let mut cfg = AttributeConfig::paper(384, 384);
        cfg.backbone = Backbone::Transformer {
            layers: 6,
            heads: 5,
            ffn_dim: 256,
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("backbone.heads") && e.contains('5'), "{e}");
        let e = AttributeConfig::preset("big", 384, 384)
            .unwrap_err()
            .to_string();
        assert!(e.contains("paper or mlp"), "{e}");
        let mut cfg = AttributeConfig::mlp(384, 384);
        cfg.dropout = 1.0;
        assert!(cfg.validate().unwrap_err().to_string().contains("dropout"));
    }

    #[test]
    fn preset_sizes() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (_, p) = AttributeModule::new(&AttributeConfig::paper(384, 384), &mut rng).unwrap();
        let (_, q) = AttributeModule::new(&AttributeConfig::mlp(384, 384), &mut rng).unwrap();
        // 2×(384·128+128) in + 6×(LN + 128·384+384 + 128·128+128 + LN + 128·256+256 +
        // 256·128+128) + type emb + LN + 256·512+512 + 512·512+512.
        assert_eq!(p.num_params(), 1_288_192);
        assert!(q.num_params() < p.num_params());
    }
}
