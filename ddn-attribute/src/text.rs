//! Text encoders: sentences to L2-normalised vectors.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::bert::{BertModel, Config};
use tokenizers::{PaddingParams, PaddingStrategy, Tokenizer, TruncationParams};

use crate::error::{AttributeError, Result};

/// Where `ddn models fetch` (and `scripts/fetch-models.sh`) put the default model, relative to the repository root.
pub const DEFAULT_MODEL_DIR: &str = "models/all-MiniLM-L6-v2";

/// A batch of strings to L2-normalised embeddings of one dimension.
pub trait TextEncoder {
    /// The embedding dimension.
    fn dim(&self) -> usize;

    /// Encodes `texts`, one unit-length vector each, in order.
    fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>>;
}

impl<T: TextEncoder + ?Sized> TextEncoder for &T {
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        (**self).encode(texts)
    }
}

/// A BERT-family sentence encoder on candle-transformers' BERT, loaded from a folder with
/// `config.json`, `tokenizer.json` and `model.safetensors` (sentence-transformers layout):
/// the tokenizer pads to the longest text of the batch (not to the 128 tokens the shipped
/// tokenizer.json asks for), the hidden states are mean-pooled over the attention mask, then
/// L2-normalised. The model runs frozen: candle's fused LayerNorm and softmax carry no
/// gradient, which is fine for an encoder nobody trains. A change to what `encode`
/// computes for the same files must change [`crate::SET_ENCODING`], which keys the sets of
/// texts kept between processes.
pub struct BertTextEncoder {
    model: BertModel,
    tokenizer: Tokenizer,
    dim: usize,
    device: Device,
    id: String,
}

impl std::fmt::Debug for BertTextEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BertTextEncoder")
            .field("dim", &self.dim)
            .field("id", &self.id)
            .finish_non_exhaustive()
    }
}

fn need(dir: &Path, name: &'static str) -> Result<PathBuf> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(AttributeError::MissingModel {
            dir: dir.to_owned(),
            what: name,
        })
    }
}

impl BertTextEncoder {
    /// Loads the model in `dir` onto `device`.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<BertTextEncoder> {
        let dir = dir.as_ref();
        let config_path = need(dir, "config.json")?;
        let tokenizer_path = need(dir, "tokenizer.json")?;
        let weights_path = need(dir, "model.safetensors")?;
        let text = std::fs::read_to_string(&config_path).map_err(|e| AttributeError::BadModel {
            path: config_path.clone(),
            message: e.to_string(),
        })?;
        let config: Config = serde_json::from_str(&text).map_err(|e| AttributeError::BadModel {
            path: config_path.clone(),
            message: format!("line {}, column {}: {e}", e.line(), e.column()),
        })?;
        let mut tokenizer =
            Tokenizer::from_file(&tokenizer_path).map_err(|e| AttributeError::BadModel {
                path: tokenizer_path.clone(),
                message: e.to_string(),
            })?;
        tokenizer.with_padding(Some(PaddingParams {
            strategy: PaddingStrategy::BatchLongest,
            ..PaddingParams::default()
        }));
        tokenizer
            .with_truncation(Some(TruncationParams {
                max_length: 256,
                ..TruncationParams::default()
            }))
            .map_err(|e| AttributeError::Tokenizer(e.to_string()))?;
        let device = device.clone();
        // SAFETY-free path: read the file into memory rather than mmap it (unsafe_code is
        // forbidden in this workspace); the model is 91 MB.
        let bytes = std::fs::read(&weights_path).map_err(|e| AttributeError::BadModel {
            path: weights_path.clone(),
            message: e.to_string(),
        })?;
        let id = model_id(dir, &[text.as_bytes(), &bytes]);
        let vb =
            VarBuilder::from_buffered_safetensors(bytes, DType::F32, &device).map_err(|e| {
                AttributeError::BadModel {
                    path: weights_path.clone(),
                    message: e.to_string(),
                }
            })?;
        let model = BertModel::load(vb, &config).map_err(|e| AttributeError::BadModel {
            path: weights_path,
            message: e.to_string(),
        })?;
        Ok(BertTextEncoder {
            model,
            tokenizer,
            dim: config.hidden_size,
            device,
            id,
        })
    }

    /// The device the model runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Names the model by its folder and a hash of its config and weights, e.g.
    /// `all-MiniLM-L6-v2@1f0c…`: caches and run folders are keyed by it.
    pub fn id(&self) -> &str {
        &self.id
    }
}

pub(crate) use ddn_dataset::hash::{FNV_OFFSET as FNV64_START, fnv64_words as fnv64};

/// `<folder name>@<64-bit hash of the files>`.
fn model_id(dir: &Path, files: &[&[u8]]) -> String {
    let h = files.iter().fold(FNV64_START, |h, f| fnv64(h, f));
    let name = dir
        .file_name()
        .map_or_else(|| "model".to_owned(), |n| n.to_string_lossy().into_owned());
    format!("{name}@{h:016x}")
}

impl TextEncoder for BertTextEncoder {
    fn dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        if texts.is_empty() {
            return Ok(Vec::new());
        }
        let enc = self
            .tokenizer
            .encode_batch(texts.to_vec(), true)
            .map_err(|e| AttributeError::Tokenizer(e.to_string()))?;
        let n = enc.len();
        let t = enc[0].get_ids().len();
        let flat = |f: &dyn Fn(&tokenizers::Encoding) -> &[u32]| -> Vec<u32> {
            enc.iter().flat_map(|e| f(e).iter().copied()).collect()
        };
        let ids = Tensor::from_vec(flat(&|e| e.get_ids()), (n, t), &self.device)?;
        let types = Tensor::from_vec(flat(&|e| e.get_type_ids()), (n, t), &self.device)?;
        let mask = Tensor::from_vec(flat(&|e| e.get_attention_mask()), (n, t), &self.device)?;
        let hidden = self.model.forward(&ids, &types, Some(&mask))?; // (n, t, d)
        let m = mask.to_dtype(DType::F32)?.unsqueeze(2)?; // (n, t, 1)
        let summed = hidden.broadcast_mul(&m)?.sum(1)?; // (n, d)
        let counts = m.sum(1)?.clamp(1e-9, f64::MAX)?; // (n, 1)
        let mean = summed.broadcast_div(&counts)?;
        let norm = mean.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-12, f64::MAX)?;
        let unit = mean.broadcast_div(&norm)?;
        Ok(unit.to_vec2::<f32>()?)
    }
}

/// Cosine similarity of two vectors (their dot product when both are unit length).
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb: f32 = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (na * nb).max(1e-12)
}
