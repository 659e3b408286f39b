//! An embedding cache: each text is encoded once per model, and the vectors persist as a
//! safetensors file (tensor `embeddings`, texts and model in the header metadata), written
//! to a temporary name and renamed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{AttributeError, Result};
use crate::nn::checkpoint::{f32_from_le, f32_to_le};
use crate::text::TextEncoder;

/// Texts encoded so far, by model.
#[derive(Clone, Debug)]
pub struct EmbeddingCache {
    path: PathBuf,
    model: String,
    dim: usize,
    index: HashMap<String, usize>,
    texts: Vec<String>,
    rows: Vec<f32>,
    dirty: bool,
}

impl EmbeddingCache {
    /// Opens the cache at `path` for `model` (a name, e.g. "all-MiniLM-L6-v2") of dimension
    /// `dim`; a missing file is an empty cache. A file written for another model or
    /// dimension is an error naming both.
    pub fn open(path: impl AsRef<Path>, model: &str, dim: usize) -> Result<EmbeddingCache> {
        let path = path.as_ref().to_owned();
        let mut cache = EmbeddingCache {
            path: path.clone(),
            model: model.to_owned(),
            dim,
            index: HashMap::new(),
            texts: Vec::new(),
            rows: Vec::new(),
            dirty: false,
        };
        if !path.exists() {
            return Ok(cache);
        }
        let bad = |message: String| AttributeError::BadModel {
            path: path.clone(),
            message,
        };
        let bytes = std::fs::read(&path).map_err(|e| bad(e.to_string()))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let info = meta.metadata().clone().unwrap_or_default();
        let (file_model, file_dim) = (
            info.get("model").cloned().unwrap_or_default(),
            info.get("dim")
                .and_then(|d| d.parse::<usize>().ok())
                .unwrap_or(0),
        );
        if file_model != model || file_dim != dim {
            return Err(bad(format!(
                "an embedding cache of model {file_model:?} (dim {file_dim}), not {model:?} (dim {dim}); use another cache path"
            )));
        }
        let texts: Vec<String> =
            serde_json::from_str(info.get("texts").map_or("[]", String::as_str))
                .map_err(|e| bad(format!("texts metadata: {e}")))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let t = st.tensor("embeddings").map_err(|e| bad(e.to_string()))?;
        if t.dtype() != Dtype::F32 || t.shape() != [texts.len(), dim] {
            return Err(bad(format!(
                "embeddings of shape {:?}, want [{}, {dim}] f32",
                t.shape(),
                texts.len()
            )));
        }
        cache.rows = f32_from_le(t.data());
        cache.index = texts
            .iter()
            .enumerate()
            .map(|(i, s)| (s.clone(), i))
            .collect();
        cache.texts = texts;
        Ok(cache)
    }

    /// The vectors of `texts` if every one is cached (encoding nothing), else `None`.
    pub fn lookup(&self, texts: &[&str]) -> Option<Vec<Vec<f32>>> {
        texts
            .iter()
            .map(|t| {
                let i = *self.index.get(*t)?;
                Some(self.rows[i * self.dim..(i + 1) * self.dim].to_vec())
            })
            .collect()
    }

    /// The vectors of `texts`, encoding (in batches of 64) only those not cached yet.
    pub fn embed(&mut self, encoder: &dyn TextEncoder, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        self.embed_with_progress(encoder, texts, &mut |_, _| {})
    }

    /// [`embed`](Self::embed), calling `progress(done, to_encode)` after each batch the
    /// encoder runs (not at all when everything is cached).
    pub fn embed_with_progress(
        &mut self,
        encoder: &dyn TextEncoder,
        texts: &[&str],
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Vec<Vec<f32>>> {
        if encoder.dim() != self.dim {
            return Err(AttributeError::Mismatch(format!(
                "encoder dimension {} does not match the cache's {}",
                encoder.dim(),
                self.dim
            )));
        }
        let mut missing: Vec<&str> = texts
            .iter()
            .copied()
            .filter(|t| !self.index.contains_key(*t))
            .collect();
        missing.sort_unstable();
        missing.dedup();
        let mut done = 0;
        for chunk in missing.chunks(64) {
            for (text, v) in chunk.iter().zip(encoder.encode(chunk)?) {
                self.index.insert((*text).to_owned(), self.texts.len());
                self.texts.push((*text).to_owned());
                self.rows.extend(v);
                self.dirty = true;
            }
            done += chunk.len();
            progress(done, missing.len());
        }
        Ok(texts
            .iter()
            .map(|t| {
                let i = self.index[*t];
                self.rows[i * self.dim..(i + 1) * self.dim].to_vec()
            })
            .collect())
    }

    /// The vector dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Texts cached.
    pub fn len(&self) -> usize {
        self.texts.len()
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.texts.is_empty()
    }

    /// Writes the cache if it changed (temporary file, then rename).
    pub fn save(&mut self) -> Result<()> {
        if !self.dirty {
            return Ok(());
        }
        let bad = |message: String| AttributeError::BadModel {
            path: self.path.clone(),
            message,
        };
        let bytes = f32_to_le(&self.rows);
        let view = TensorView::new(Dtype::F32, vec![self.texts.len(), self.dim], &bytes)
            .map_err(|e| bad(e.to_string()))?;
        let meta = HashMap::from([
            ("model".to_owned(), self.model.clone()),
            ("dim".to_owned(), self.dim.to_string()),
            (
                "texts".to_owned(),
                serde_json::to_string(&self.texts).map_err(|e| bad(e.to_string()))?,
            ),
        ]);
        let out = safetensors::serialize([("embeddings", view)], Some(meta))
            .map_err(|e| bad(e.to_string()))?;
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| bad(e.to_string()))?;
        }
        ddn_dataset::io::write_atomic(&self.path, &out).map_err(|e| bad(e.to_string()))?;
        self.dirty = false;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    /// A test double: a deterministic 4-d vector per text, counting what it encodes.
    struct Counting {
        calls: Cell<usize>,
    }

    impl TextEncoder for Counting {
        fn dim(&self) -> usize {
            4
        }
        fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
            self.calls.set(self.calls.get() + texts.len());
            Ok(texts
                .iter()
                .map(|t| vec![t.len() as f32, 1.0, 2.0, t.bytes().map(f32::from).sum()])
                .collect())
        }
    }

    #[test]
    fn encodes_once_and_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("emb.safetensors");
        let enc = Counting {
            calls: Cell::new(0),
        };
        let mut c = EmbeddingCache::open(&path, "fake", 4).unwrap();
        let a = c.embed(&enc, &["cup", "mug", "cup"]).unwrap();
        assert_eq!(enc.calls.get(), 2);
        assert_eq!(a[0], a[2]);
        c.embed(&enc, &["mug", "kettle"]).unwrap();
        assert_eq!(enc.calls.get(), 3);
        assert_eq!(c.lookup(&["cup", "kettle"]).unwrap()[0], a[0]);
        assert!(c.lookup(&["cup", "teapot"]).is_none());
        assert_eq!(enc.calls.get(), 3, "lookups encode nothing");
        c.save().unwrap();
        let mut back = EmbeddingCache::open(&path, "fake", 4).unwrap();
        assert_eq!(back.len(), 3);
        let b = back.embed(&enc, &["kettle", "cup"]).unwrap();
        assert_eq!(enc.calls.get(), 3, "nothing re-encoded after reopening");
        assert_eq!(b[1], a[0]);
        let e = EmbeddingCache::open(&path, "other-model", 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"fake\"") && e.contains("other-model"), "{e}");
    }
}
