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
//!   through candle, frozen; [`EmbeddingCache`] keeps each text's vector once per model.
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

pub use cache::EmbeddingCache;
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
