//! # ddn-attribute
//!
//! The core idea of Demand-Driven Navigation (DDN): a demand-conditioned attribute space.
//! A pretrained text encoder embeds demands and object names; the attribute module maps
//! (demand feature, object feature) to an attribute feature and is trained by
//! demand-conditioned contrastive learning on the language-grounding mappings of
//! `ddn-dataset`'s attribute-train split. Because object features live in a space shared by
//! text and images, the same module later applies to object crops seen in the scene.
//!
//! It depends on `ddn-dataset`; `ddn-grounding` and `ddn-policy` consume its features.
//!
//! The pieces, in pipeline order:
//! - [`TextEncoder`] / [`BertTextEncoder`]: all-MiniLM-L6-v2 (or any BERT-family folder)
//!   through candle, frozen; [`EmbeddingCache`] keeps each text's vector once per model, and
//!   [`embed_set`] keeps a whole set of texts between processes, bit for bit.
//! - [`ObjectEncoder`]: an object to a feature in the same space; [`TextObjectEncoder`]
//!   encodes its name (a visual encoder of image crops is a later stage).
//! - [`AttributeModule`]: (demand feature, object feature) → attribute feature, presets
//!   [`AttributeConfig::paper`] (6-layer transformer + 2-layer MLP) and
//!   [`AttributeConfig::mlp`] (the paper's ablation).
//! - [`contrastive`]: pair sets, batches with the paper's three negative kinds, InfoNCE.
//! - [`Trainer`]: AdamW with warm-up and cosine decay, validation, atomic checkpoints
//!   with checksums, bit-exact resume.
//! - [`eval`]: mAP and recall@5 of the satisfying types under held-out demands, against the
//!   raw text space and chance.
//!
//! Underneath sits [`nn`], the workspace's neural-network toolkit, which the attribute
//! module is built from and the later trainable stages (perception, the policy's
//! transformer decoder and LSTM, the grounding classifier) build on: a seeded parameter
//! store with candle-style scoped names ([`nn::Params`], [`nn::Scope`]), layers with a
//! `forward(&self, x)` convention ([`nn::Linear`], [`nn::LayerNorm`], seeded
//! [`nn::Dropout`], [`nn::Mlp`], the N-token [`nn::TransformerBlock`] with padding masks, the
//! cross-attending [`nn::DecoderBlock`], [`nn::Lstm`]), [`AdamW`] with checkpointable
//! moments, and checksummed checkpoint files ([`nn::checkpoint`]). Every layer is built from
//! ops that carry gradients (never candle's fused layer norm or softmax) and draws its
//! randomness from the caller's RNG, and none assumes the CPU: tensors go where the
//! caller's [`Params`] or inputs live.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use ddn_attribute::nn::{Linear, Params};
//! use rand::SeedableRng;
//!
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
//! let mut params = Params::new(&Device::Cpu);
//! let proj = Linear::new(params.pp("policy").pp("proj"), 3, 2, &mut rng)?;
//! assert_eq!(params.num_params(), 3 * 2 + 2);
//! assert!(params.decays("policy.proj.weight") && !params.decays("policy.proj.bias"));
//! // (batch, tokens, 3) → (batch, tokens, 2), row by row: x Wᵀ + b.
//! let x = Tensor::new(&[[[1f32, 0.0, 0.0], [0.0, 0.0, 0.0]]], &Device::Cpu)?;
//! let y = proj.forward(&x)?.to_vec3::<f32>()?;
//! let (w, b) = (proj.weight().to_vec2::<f32>()?, proj.bias().unwrap().to_vec1::<f32>()?);
//! assert_eq!(y[0][1], b); // a zero row gives the bias
//! assert_eq!(y[0][0], [w[0][0] + b[0], w[1][0] + b[1]]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Encoding with the bundled text encoder:
//!
//! ```no_run
//! use candle_core::Device;
//! use ddn_attribute::{BertTextEncoder, TextEncoder};
//! // Fetch the weights first: scripts/fetch-models.sh
//! let enc = BertTextEncoder::load("models/all-MiniLM-L6-v2", &Device::Cpu)?;
//! let v = enc.encode(&["I am thirsty.", "a cup"])?;
//! assert_eq!(v.len(), 2);
//! assert_eq!(v[0].len(), enc.dim());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

mod cache;
pub mod contrastive;
mod data;
mod error;
pub mod eval;
mod module;
pub mod nn;
mod object;
mod text;
mod train;

pub use cache::{EmbeddedSet, EmbeddingCache, SET_ENCODING, embed_set, set_file_name};
pub use data::AttributeData;
pub use error::{AttributeError, Result};
pub use module::{AttributeConfig, AttributeModule, Backbone};
pub use nn::{AdamW, AdamWConfig, FlatTensors, Params, l2_normalize, rows_tensor, warmup_cosine};
pub use object::{CachedTextEncoder, ObjectEncoder, TextObjectEncoder};
pub use text::{BertTextEncoder, DEFAULT_MODEL_DIR, TextEncoder, cosine};
pub use train::{
    BEST_FILE, CHECKPOINT_FILE, Features, LOG_FILE, LogEntry, TrainConfig, TrainState, Trainer,
    initial_module,
};
