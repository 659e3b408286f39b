//! The text encoder a `--model DIR` names: a sentence-transformers BERT folder (the default
//! all-MiniLM-L6-v2) or a Hugging Face CLIP folder (its `config.json` has a `text_config`),
//! whose text tower then gives every text feature: the attribute module's, perception's type
//! phrases, the policy's and the selector's demands.

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use candle_core::Device;
use ddn_attribute::{BertTextEncoder, TextEncoder};
use ddn_grounding::clip::ClipEncoder;

/// The folder where encoded sets of texts are kept between commands
/// ([`ddn_attribute::embed_set`]): `DDN_CACHE_DIR`, else `$XDG_CACHE_HOME/ddn`, else
/// `$HOME/.cache/ddn`; `DDN_CACHE_DIR` set to the empty string keeps nothing. A kept set
/// gives the bits its encoding gives, so the cache changes how long a command takes,
/// never what it computes.
pub fn cache_dir() -> Option<std::path::PathBuf> {
    let var = |k: &str| std::env::var_os(k);
    if let Some(d) = var("DDN_CACHE_DIR") {
        return (!d.is_empty()).then(|| d.into());
    }
    if let Some(d) = var("XDG_CACHE_HOME").filter(|d| !d.is_empty()) {
        return Some(std::path::PathBuf::from(d).join("ddn"));
    }
    var("HOME")
        .filter(|d| !d.is_empty())
        .map(|h| std::path::PathBuf::from(h).join(".cache").join("ddn"))
}

/// A text encoder of either kind.
pub enum TextModel {
    /// A BERT-family sentence encoder.
    Bert(Box<BertTextEncoder>),
    /// CLIP's text tower (its image tower embeds crops with `--crops clip`).
    Clip(Arc<ClipEncoder>),
}

impl TextModel {
    /// Loads the model in `dir`: CLIP when its config has a `text_config`, BERT otherwise.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<TextModel> {
        let dir = dir.as_ref();
        let is_clip = std::fs::read_to_string(dir.join("config.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .is_some_and(|v| v.get("text_config").is_some());
        Ok(if is_clip {
            TextModel::Clip(Arc::new(ClipEncoder::load(dir, device)?))
        } else {
            TextModel::Bert(Box::new(BertTextEncoder::load(dir, device)?))
        })
    }

    /// The model's id (folder name and a hash of its files), which runs record.
    pub fn id(&self) -> &str {
        match self {
            TextModel::Bert(b) => b.id(),
            TextModel::Clip(c) => c.id(),
        }
    }

    /// The CLIP model, when it is one.
    pub fn clip(&self) -> Option<&Arc<ClipEncoder>> {
        match self {
            TextModel::Clip(c) => Some(c),
            TextModel::Bert(_) => None,
        }
    }
}

impl TextEncoder for TextModel {
    fn dim(&self) -> usize {
        match self {
            TextModel::Bert(b) => b.dim(),
            TextModel::Clip(c) => TextEncoder::dim(&**c),
        }
    }

    fn encode(&self, texts: &[&str]) -> ddn_attribute::Result<Vec<Vec<f32>>> {
        match self {
            TextModel::Bert(b) => b.encode(texts),
            TextModel::Clip(c) => TextEncoder::encode(&**c, texts),
        }
    }
}
