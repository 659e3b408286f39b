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
//! The module is assembled from the [`nn`](crate::nn) toolkit, so every operation carries a
//! gradient and weights and dropout masks come from the caller's seeded RNG.

use candle_core::{Device, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{AttributeError, Result};
use crate::nn::{Init, LayerNorm, Linear, Mlp, Params, Scope, TransformerBlock};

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

#[derive(Clone, Debug)]
enum BackboneImpl {
    Transformer {
        type_emb: Tensor,
        blocks: Vec<TransformerBlock>,
        ln_f: LayerNorm,
    },
    Mlp(Option<Mlp>),
}

/// The attribute module: two input projections, a backbone over the (demand, object) token
/// pair, a two-layer MLP head (paper, Section 4.1; the transformer is an [`nn::TransformerBlock`](crate::nn::TransformerBlock)
/// stack). Build it in a scope of a [`Params`] store with [`AttributeModule::new`], or in a
/// store of its own with [`AttributeModule::init`].
///
/// Its variables, as checkpoints name them: `demand_in.*`, `object_in.*`; for the
/// transformer `type_embedding`, `encoder.{layer}.{ln1,qkv,proj,ln2,ff1,ff2}.*` and
/// `encoder.ln_f.*`; for the MLP backbone `mlp.{layer}.*`; then `head.0.*`, `head.1.*`
/// (`weight` and `bias` each).
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use ddn_attribute::{AttributeConfig, AttributeModule, l2_normalize};
/// use rand::SeedableRng;
///
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
/// let cfg = AttributeConfig::paper(384, 384);
/// let (module, params) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng)?;
/// assert_eq!(params.num_params(), 1_288_192);
/// // Three (demand, object) pairs of 384-d text features.
/// let demand = Tensor::ones((3, 384), DType::F32, &Device::Cpu)?;
/// let object = (Tensor::arange(0f32, 1152.0, &Device::Cpu)?.reshape((3, 384))? * 1e-3)?;
/// let attributes = l2_normalize(&module.forward(&demand, &object)?)?;
/// assert_eq!(attributes.dims(), &[3, 512]);
/// // Same seed, same weights, same bits.
/// let mut again = rand_chacha::ChaCha8Rng::seed_from_u64(7);
/// let (twin, _) = AttributeModule::init(&cfg, &Device::Cpu, &mut again)?;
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
    head: Mlp,
}

impl AttributeModule {
    /// A module of `cfg` with its variables in `s` (named as in the [type's
    /// docs](AttributeModule), under the scope's prefix), drawn from `rng`: uniform ±1/√fan_in for linear layers, uniform
    /// ±0.035 (about N(0, 0.02²)) for the token-type embedding, unit layer norms. Variables
    /// are drawn in a fixed order, so a seed fixes every weight.
    pub fn new(
        cfg: &AttributeConfig,
        mut s: Scope<'_>,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<AttributeModule> {
        cfg.validate()?;
        let d = cfg.d_model;
        let p = cfg.dropout;
        let demand_in = Linear::new(s.pp("demand_in"), cfg.demand_dim, d, rng)?;
        let object_in = Linear::new(s.pp("object_in"), cfg.object_dim, d, rng)?;
        let backbone = match cfg.backbone {
            Backbone::Transformer {
                layers,
                heads,
                ffn_dim,
            } => {
                let type_emb = s.var("type_embedding", &[2, d], Init::Uniform(0.035), rng)?;
                let mut enc = s.pp("encoder");
                let blocks = (0..layers)
                    .map(|l| {
                        TransformerBlock::new(enc.pp(&l.to_string()), d, heads, ffn_dim, p, rng)
                    })
                    .collect::<Result<Vec<_>>>()?;
                let ln_f = LayerNorm::new(enc.pp("ln_f"), d)?;
                BackboneImpl::Transformer {
                    type_emb,
                    blocks,
                    ln_f,
                }
            }
            Backbone::Mlp { layers } => BackboneImpl::Mlp(
                (layers > 0)
                    .then(|| Mlp::new(s.pp("mlp"), &vec![2 * d; layers + 1], p, rng))
                    .transpose()?
                    .map(Mlp::activate_output),
            ),
        };
        let head = Mlp::new(s.pp("head"), &[2 * d, cfg.head_hidden, cfg.out_dim], p, rng)?;
        Ok(AttributeModule {
            cfg: cfg.clone(),
            demand_in,
            object_in,
            backbone,
            head,
        })
    }

    /// A module of `cfg` in a new [`Params`] store on `device` (see [`new`](Self::new)).
    pub fn init(
        cfg: &AttributeConfig,
        device: &Device,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<(AttributeModule, Params)> {
        let mut params = Params::new(device);
        let module = AttributeModule::new(cfg, params.root(), rng)?;
        Ok((module, params))
    }

    /// Its configuration.
    pub fn config(&self) -> &AttributeConfig {
        &self.cfg
    }

    /// A snapshot of the module for inference: every layer [frozen](crate::nn::Linear::frozen),
    /// so it computes the same bits without a gradient graph and with its weights kept
    /// transposed (a fifth fewer instructions on the 17 pairs of a policy step). What a
    /// step encoder holds; training keeps the original.
    pub fn frozen(&self) -> Result<AttributeModule> {
        let backbone = match &self.backbone {
            BackboneImpl::Transformer {
                type_emb,
                blocks,
                ln_f,
            } => BackboneImpl::Transformer {
                type_emb: type_emb.copy()?.detach(),
                blocks: blocks
                    .iter()
                    .map(TransformerBlock::frozen)
                    .collect::<Result<_>>()?,
                ln_f: ln_f.frozen()?,
            },
            BackboneImpl::Mlp(mlp) => BackboneImpl::Mlp(mlp.as_ref().map(Mlp::frozen).transpose()?),
        };
        Ok(AttributeModule {
            cfg: self.cfg.clone(),
            demand_in: self.demand_in.frozen()?,
            object_in: self.object_in.frozen()?,
            backbone,
            head: self.head.frozen()?,
        })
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
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Tensor> {
        self.forward_impl(demand, object, Some(rng))
    }

    fn forward_impl<R: Rng + ?Sized>(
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
                    x = b.forward_t(&x, None, rng.as_deref_mut())?;
                }
                ln_f.forward(&x)?.reshape((n, 2 * self.cfg.d_model))?
            }
            BackboneImpl::Mlp(mlp) => {
                let h = Tensor::cat(&[d, o], 1)?;
                match mlp {
                    Some(m) => m.forward_t(&h, rng.as_deref_mut())?,
                    None => h,
                }
            }
        };
        self.head.forward_t(&h, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_util::bits;
    use rand::{RngExt, SeedableRng};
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

    #[test]
    fn a_frozen_module_gives_the_same_bits_and_keeps_its_weights() {
        // Both presets at their real sizes, on the 17 pairs of a policy step (16 proposals
        // and the demand's own text) and on one pair.
        for name in ["paper", "mlp"] {
            let cfg = AttributeConfig::preset(name, 384, 384).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let (module, params) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng).unwrap();
            let frozen = module.frozen().unwrap();
            for n in [17, 1] {
                let (d, o) = inputs(n, 384, 384, &mut rng);
                let (a, b) = (
                    module.forward(&d, &o).unwrap(),
                    frozen.forward(&d, &o).unwrap(),
                );
                assert!(bits(&a) == bits(&b), "{name}, {n} pairs");
            }
            // A snapshot: changing the original's variables leaves it as it was.
            let (d, o) = inputs(3, 384, 384, &mut rng);
            let before = frozen.forward(&d, &o).unwrap().to_vec2::<f32>().unwrap();
            let w = params.get("head.1.weight").unwrap();
            w.set(&w.as_tensor().zeros_like().unwrap()).unwrap();
            assert_eq!(
                frozen.forward(&d, &o).unwrap().to_vec2::<f32>().unwrap(),
                before
            );
            assert_ne!(
                module.forward(&d, &o).unwrap().to_vec2::<f32>().unwrap(),
                before
            );
        }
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
            let (m, params) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng).unwrap();
            let (d, o) = inputs(5, 12, 10, &mut rng);
            let y = m.forward_train(&d, &o, &mut rng).unwrap();
            assert_eq!(y.dims(), &[5, 6]);
            crate::nn::test_util::assert_all_grads(&params, &y);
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
            let (m, _) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng).unwrap();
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
        let (m, _) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng).unwrap();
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
        let (_, p) =
            AttributeModule::init(&AttributeConfig::paper(384, 384), &Device::Cpu, &mut rng)
                .unwrap();
        let (_, q) =
            AttributeModule::init(&AttributeConfig::mlp(384, 384), &Device::Cpu, &mut rng).unwrap();
        // 2×(384·128+128) in + 6×(LN + 128·384+384 + 128·128+128 + LN + 128·256+256 +
        // 256·128+128) + type emb + LN + 256·512+512 + 512·512+512.
        assert_eq!(p.num_params(), 1_288_192);
        assert!(q.num_params() < p.num_params());
    }

    fn bits_hash(t: &Tensor) -> String {
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        format!(
            "{:016x}",
            ddn_dataset::hash::fnv64_words(ddn_dataset::hash::FNV_OFFSET, &bytes)
        )
    }

    #[test]
    fn presets_compute_the_bits_of_the_module_before_the_toolkit() {
        // FNV-64 of the output bits, pinned from module.rs before the nn toolkit (3909526):
        // seed 7, weights then five random (demand, object) rows, evaluation then training
        // (dropout masks drawn after the inputs).
        for (preset, eval, train) in [
            ("paper", "3dd9ceb9b8fe1e6f", "65d1585b1cd4151c"),
            ("mlp", "dce87fd371acfb7e", "41ec88bacaf09e74"),
        ] {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let cfg = AttributeConfig::preset(preset, 384, 384).unwrap();
            let (m, _) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng).unwrap();
            let (d, o) = inputs(5, 384, 384, &mut rng);
            assert_eq!(bits_hash(&m.forward(&d, &o).unwrap()), eval, "{preset}");
            let t = m.forward_train(&d, &o, &mut rng).unwrap();
            assert_eq!(bits_hash(&t), train, "{preset}");
        }
    }

    #[test]
    fn names_and_decay_are_those_of_the_checkpoints() {
        // Checkpoints name tensors as before the toolkit, and AdamW decays the same set the
        // old rule picked: names ending in `.weight` without `ln`.
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for cfg in [
            AttributeConfig::paper(384, 384),
            AttributeConfig::mlp(384, 384),
        ] {
            let (_, p) = AttributeModule::init(&cfg, &Device::Cpu, &mut rng).unwrap();
            for name in p.vars().keys() {
                let old_rule = name.ends_with(".weight") && !name.contains("ln");
                assert_eq!(p.decays(name), old_rule, "{name}");
            }
            assert!(p.get("demand_in.weight").is_some() && p.get("head.1.bias").is_some());
            if matches!(cfg.backbone, Backbone::Transformer { .. }) {
                for n in [
                    "type_embedding",
                    "encoder.5.qkv.weight",
                    "encoder.0.ln2.bias",
                    "encoder.ln_f.weight",
                    "encoder.3.ff2.bias",
                ] {
                    assert!(p.get(n).is_some(), "{n}");
                }
                assert_eq!(p.vars().len(), 4 + 1 + 6 * 12 + 2 + 4);
            } else {
                assert!(p.get("mlp.1.weight").is_some());
                assert_eq!(p.vars().len(), 4 + 4 + 4);
            }
        }
    }
}
