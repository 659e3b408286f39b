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
//! **Status:** the [`TextEncoder`] trait, its BERT-family implementation ([`BertTextEncoder`],
//! all-MiniLM-L6-v2 by default, through candle) and the [`EmbeddingCache`] are here. The
//! attribute module, its contrastive training and the evaluation of the space are not built
//! yet.
//!
//! ```no_run
//! use ddn_attribute::{BertTextEncoder, TextEncoder};
//! // Fetch the weights first: scripts/fetch-models.sh
//! let enc = BertTextEncoder::load("models/all-MiniLM-L6-v2")?;
//! let v = enc.encode(&["I am thirsty.", "a cup"])?;
//! assert_eq!(v.len(), 2);
//! assert_eq!(v[0].len(), enc.dim());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

mod cache;
mod error;
mod text;

pub use cache::EmbeddingCache;
pub use error::{AttributeError, Result};
pub use text::{BertTextEncoder, DEFAULT_MODEL_DIR, TextEncoder, cosine};
