//! A small neural-network toolkit on candle, shared by the trainable parts of DDN: the
//! attribute module here, and later the perception heads, the policy (transformer decoder +
//! LSTM) and the visual-grounding classifier.
//!
//! It exists because two of candle's defaults silently break reproducible training on the
//! CPU (`shared/CANDLE-NOTES.md`): its fused layer norm and softmax carry no gradient, and its
//! CPU RNG cannot be seeded. So every layer here is written from ops that have a backward
//! pass, and every random number — initial weights, dropout masks — comes from the caller's
//! `&mut impl Rng` (ChaCha8 in this workspace): the same seed gives the same bits.
//!
//! - [`Params`]: the variables of a model on one device, created through a [`Scope`]
//!   (`params.pp("encoder").pp("0")`, candle's `vb.pp` naming), with [`Init`] drawn from the
//!   caller's RNG; [`Params::export`] / [`Params::import`] move them as [`FlatTensors`].
//! - Layers, each with `new(scope, sizes…, rng)` and `forward(&self, x) -> Result<Tensor>`
//!   (plus `forward_t(…, rng: Option<&mut R>)` where dropout applies; `None` is
//!   evaluation): [`Linear`], [`LayerNorm`], [`Dropout`], [`Mlp`], [`SelfAttention`],
//!   [`CrossAttention`], the pre-norm [`TransformerBlock`] (self-attention over
//!   (batch, tokens, dim) with an optional key padding mask, [`padding_mask`]) and
//!   [`DecoderBlock`] (plus cross-attention over memory tokens), the stacked [`Lstm`], and
//!   [`Conv2d`] for image backbones.
//! - [`AdamW`] with [`warmup_cosine`]: moments that export and import, so a resumed run
//!   continues bit for bit.
//! - [`checkpoint`]: safetensors files with string metadata, written atomically, with a
//!   checksum verified on load.
//!
//! Devices: nothing here assumes the CPU. Variables live on [`Params::device`]; layers make
//! new tensors (masks, states) on the device of their input.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use ddn_attribute::nn::{Params, TransformerBlock, padding_mask};
//! use rand::SeedableRng;
//!
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let mut params = Params::new(&Device::Cpu);
//! let block = TransformerBlock::new(params.pp("block"), 16, 4, 32, 0.1, &mut rng)?;
//! assert!(params.get("block.qkv.weight").is_some());
//! // Two sequences of up to 5 tokens; the second has 3 real ones.
//! let x = (Tensor::arange(0f32, 160.0, &Device::Cpu)?.reshape((2, 5, 16))? * 0.01)?.sin()?;
//! let mask = padding_mask(&[5, 3], 5, &Device::Cpu)?;
//! let train = block.forward_t(&x, Some(&mask), Some(&mut rng))?; // with dropout
//! assert_eq!(train.dims(), &[2, 5, 16]);
//! // Without an RNG there is no dropout, and the padded tokens 3 and 4 of the second
//! // sequence do not reach its real ones.
//! let eval = block.forward_t::<rand_chacha::ChaCha8Rng>(&x, Some(&mask), None)?;
//! let other = x.slice_assign(&[1..2, 3..5, 0..16], &Tensor::ones((1, 2, 16), candle_core::DType::F32, &Device::Cpu)?)?;
//! let again = block.forward_t::<rand_chacha::ChaCha8Rng>(&other, Some(&mask), None)?;
//! let real = |t: &Tensor| t.get(1)?.narrow(0, 0, 3)?.to_vec2::<f32>();
//! assert_eq!(real(&eval)?, real(&again)?);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod attention;
pub mod checkpoint;
mod conv;
mod layers;
mod lstm;
mod ops;
mod optim;
mod params;
#[cfg(test)]
pub(crate) mod test_util;

pub use attention::{CrossAttention, DecoderBlock, SelfAttention, TransformerBlock, padding_mask};
pub use conv::{Conv2d, upsample2, with_cpu_f32};
pub use layers::{Dropout, LayerNorm, Linear, Mlp};
pub use lstm::{Lstm, LstmState};
pub use ops::{l2_normalize, rows_tensor};
pub use optim::{AdamW, AdamWConfig, epoch_batch, step_rng, warmup_cosine};
pub use params::{FlatTensors, Init, Params, Scope, flatten, missing_gradients, restore};
