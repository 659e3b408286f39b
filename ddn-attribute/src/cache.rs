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
        let mut cache = EmbeddingCache::open_empty(&path, model, dim);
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

    /// An empty cache that [`save`](Self::save) writes to `path`, whatever is there now.
    fn open_empty(path: &Path, model: &str, dim: usize) -> EmbeddingCache {
        EmbeddingCache {
            path: path.to_owned(),
            model: model.to_owned(),
            dim,
            index: HashMap::new(),
            texts: Vec::new(),
            rows: Vec::new(),
            dirty: false,
        }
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
        let mut out = safetensors::serialize([("embeddings", view)], Some(meta))
            .map_err(|e| bad(e.to_string()))?;
        crate::nn::checkpoint::canonical_metadata(&mut out);
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| bad(e.to_string()))?;
        }
        ddn_dataset::io::write_atomic(&self.path, &out).map_err(|e| bad(e.to_string()))?;
        self.dirty = false;
        Ok(())
    }
}

/// A set of texts and their vectors, from [`embed_set`].
#[derive(Clone, Debug)]
pub struct EmbeddedSet {
    /// Each distinct text of the set with its vector.
    pub vectors: HashMap<String, Vec<f32>>,
    /// Whether the vectors were read from the set's file (nothing encoded).
    pub from_cache: bool,
    /// Why the set's file was not used or not written, when it was not: a damaged file
    /// (encoded again) or a folder that cannot be written (encoded, not kept).
    pub warning: Option<String>,
}

/// What [`embed_set`]'s files are keyed by besides the model and the texts: this crate's
/// version and the way a set is encoded. Change the tag whenever an encoder's output
/// changes for the same model files (pooling, normalisation, batching), so no process reads
/// vectors an older encoding wrote.
pub const SET_ENCODING: &str = concat!(
    "ddn-attribute ",
    env!("CARGO_PKG_VERSION"),
    "; sorted, distinct, batches of 64; mean-pooled, unit length"
);

/// The file name [`embed_set`] keeps a set in: [`SET_ENCODING`], the model and the
/// sorted, distinct texts, hashed.
pub fn set_file_name(model: &str, texts: &[&str]) -> String {
    use ddn_dataset::hash::{FNV_OFFSET, fnv1a};
    let mut uniq: Vec<&str> = texts.to_vec();
    uniq.sort_unstable();
    uniq.dedup();
    let mut h = fnv1a(FNV_OFFSET, SET_ENCODING.as_bytes());
    h = fnv1a(fnv1a(h, &[0xfe]), model.as_bytes());
    for t in &uniq {
        h = fnv1a(fnv1a(h, &[0xff]), t.as_bytes());
    }
    format!("texts-{h:016x}.safetensors")
}

/// The vectors of a set of texts, encoded exactly as [`EmbeddingCache::embed`] encodes
/// them into an empty cache (sorted, distinct, in batches of 64), so the same set gives the
/// same bits wherever it is asked for; with `dir`, the set is kept there in a file named by
/// the model and the set ([`set_file_name`]) and read back by the next process that asks
/// for the same set, encoding nothing.
///
/// A text's vector depends on the batch it was encoded in (padding changes the last
/// bits), which is why the file holds one whole set and nothing else: a cache of single
/// texts would give a vector that depends on which set asked for it first. A file that is
/// unreadable, of another model, or holds another set is encoded again and replaced; a
/// folder that cannot be written leaves the set encoded but not kept. Both say so in
/// [`EmbeddedSet::warning`].
pub fn embed_set(
    encoder: &dyn TextEncoder,
    model: &str,
    texts: &[&str],
    dir: Option<&Path>,
) -> Result<EmbeddedSet> {
    let mut uniq: Vec<&str> = texts.to_vec();
    uniq.sort_unstable();
    uniq.dedup();
    let collect = |vectors: Vec<Vec<f32>>| -> HashMap<String, Vec<f32>> {
        uniq.iter().map(|t| (*t).to_owned()).zip(vectors).collect()
    };
    let path = dir.map(|d| d.join(set_file_name(model, &uniq)));
    let mut warning = None;
    if let Some(path) = path.as_ref().filter(|p| p.exists()) {
        match EmbeddingCache::open(path, model, encoder.dim()) {
            Ok(c) if c.len() == uniq.len() => {
                if let Some(v) = c.lookup(&uniq) {
                    return Ok(EmbeddedSet {
                        vectors: collect(v),
                        from_cache: true,
                        warning: None,
                    });
                }
                warning = Some(format!("{} holds another set of texts", path.display()));
            }
            Ok(c) => {
                warning = Some(format!(
                    "{} holds {} texts, not the {} asked for",
                    path.display(),
                    c.len(),
                    uniq.len()
                ));
            }
            Err(e) => warning = Some(e.to_string()),
        }
    }
    let mut cache = EmbeddingCache::open_empty(
        path.as_deref().unwrap_or(Path::new("")),
        model,
        encoder.dim(),
    );
    let v = cache.embed(encoder, &uniq)?;
    if path.is_some() {
        match cache.save() {
            Err(e) => {
                let note = format!("the encoded texts were not kept: {e}");
                warning = Some(match warning {
                    Some(w) => format!("{w}; {note}"),
                    None => note,
                });
            }
            Ok(()) => {
                if let Some(w) = &mut warning {
                    w.push_str("; encoded again and replaced");
                }
            }
        }
    }
    Ok(EmbeddedSet {
        vectors: collect(v),
        from_cache: false,
        warning,
    })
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

    /// A set is encoded once, as an empty cache encodes it; the next ask reads the file,
    /// another set or model gets its own file, and a damaged file is encoded again.
    #[test]
    fn a_set_is_kept_whole_and_read_back_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let enc = Counting {
            calls: Cell::new(0),
        };
        let texts = ["mug", "cup", "mug", "kettle"];
        let fresh = embed_set(&enc, "fake", &texts, None).unwrap();
        assert_eq!((enc.calls.get(), fresh.from_cache), (3, false));
        let mut plain =
            EmbeddingCache::open(dir.path().join("plain.safetensors"), "fake", 4).unwrap();
        let v = plain.embed(&enc, &["cup", "kettle", "mug"]).unwrap();
        assert_eq!(fresh.vectors["cup"], v[0]);
        enc.calls.set(0);

        let first = embed_set(&enc, "fake", &texts, Some(dir.path())).unwrap();
        assert_eq!((enc.calls.get(), first.from_cache), (3, false));
        assert!(first.warning.is_none());
        let file = dir
            .path()
            .join(set_file_name("fake", &["kettle", "cup", "mug"]));
        assert!(file.is_file());
        let again = embed_set(&enc, "fake", &["kettle", "cup", "mug"], Some(dir.path())).unwrap();
        assert_eq!(
            (enc.calls.get(), again.from_cache),
            (3, true),
            "read, not encoded"
        );
        for t in ["mug", "cup", "kettle"] {
            let bits =
                |s: &EmbeddedSet| s.vectors[t].iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&again), bits(&fresh), "{t}");
        }
        // A subset and another model are other sets.
        assert_ne!(
            set_file_name("fake", &["cup", "mug"]),
            file.file_name().unwrap().to_str().unwrap()
        );
        assert_ne!(
            set_file_name("other", &texts),
            set_file_name("fake", &texts)
        );
        embed_set(&enc, "fake", &["cup", "mug"], Some(dir.path())).unwrap();
        assert_eq!(enc.calls.get(), 5);
        // A damaged file: encoded again, replaced, said.
        std::fs::write(&file, b"not a safetensors file").unwrap();
        let mended = embed_set(&enc, "fake", &texts, Some(dir.path())).unwrap();
        assert!(!mended.from_cache);
        let w = mended.warning.unwrap();
        assert!(
            w.contains(file.to_str().unwrap()) && w.contains("replaced"),
            "{w}"
        );
        assert_eq!(mended.vectors["cup"], fresh.vectors["cup"]);
        let back = embed_set(&enc, "fake", &texts, Some(dir.path())).unwrap();
        assert!(back.from_cache && back.warning.is_none());
        // A folder that cannot be written: encoded, not kept, said.
        let blocked = dir.path().join("a-file");
        std::fs::write(&blocked, b"").unwrap();
        let loose = embed_set(&enc, "fake", &texts, Some(&blocked)).unwrap();
        assert!(!loose.from_cache && loose.warning.unwrap().contains("not kept"));
    }
}
