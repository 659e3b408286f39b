//! Checkpoint files: named f32 tensors and string metadata in one safetensors file, written
//! atomically (temporary name, then rename) and verified on load.
//!
//! Every file carries a `format` (the kind of checkpoint and its version, e.g.
//! `ddn-attribute/2`) and a `checksum`: FNV-64 (`ddn_dataset::hash::fnv64_words`) over each
//! tensor's name, shape and little-endian bytes in name order, then over each metadata entry
//! (key and value, in key order, the checksum itself left out). A file whose contents no
//! longer hash to its checksum (a flipped bit in the weights, a truncated copy) is refused
//! with [`AttributeError::Checksum`] rather than loaded as slightly wrong weights.
//!
//! Files of the same format family written before checksums existed (`ddn-attribute/1`) are
//! refused too, with a message saying so: their weights cannot be verified, and a run folder
//! resumed from an unverifiable checkpoint would no longer be bit-exact by construction.
//! Retraining the bundled attribute stage takes minutes.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use ddn_dataset::hash::{FNV_OFFSET, Fnv64Words, fnv64_words};
use safetensors::tensor::{Dtype, SafeTensors};

use super::params::FlatTensors;
use crate::error::{AttributeError, Result};

/// The metadata key of the format string.
pub const FORMAT_KEY: &str = "format";
/// The metadata key of the checksum.
pub const CHECKSUM_KEY: &str = "checksum";

/// f32 values as the little-endian bytes of a safetensors F32 tensor.
pub(crate) fn f32_to_le(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The values of a safetensors F32 tensor's little-endian bytes.
pub(crate) fn f32_from_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// A checkpoint read back: its tensors and its metadata (format and checksum included).
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The tensors, by name.
    pub tensors: FlatTensors,
    /// The metadata.
    pub metadata: HashMap<String, String>,
}

/// `h` mixed with a tensor's name and shape, the start of its share of the checksum; its
/// bytes follow.
fn mix_head(h: u64, name: &str, shape: &[usize]) -> u64 {
    let h = fnv64_words(h, name.as_bytes());
    let dims: Vec<u8> = shape
        .iter()
        .flat_map(|&d| (d as u64).to_le_bytes())
        .collect();
    fnv64_words(h, &dims)
}

/// `h` mixed with the metadata entries (key and value, in key order, the checksum left
/// out), as written in files: `fnv64:` and 16 hex digits.
fn finish_checksum(mut h: u64, metadata: &HashMap<String, String>) -> String {
    let sorted: BTreeMap<&String, &String> = metadata
        .iter()
        .filter(|(k, _)| k.as_str() != CHECKSUM_KEY)
        .collect();
    for (k, v) in sorted {
        h = fnv64_words(h, k.as_bytes());
        h = fnv64_words(h, v.as_bytes());
    }
    format!("fnv64:{h:016x}")
}

/// The checksum of tensors (name, shape and bytes each, in the order given) and metadata.
fn checksum<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a [usize], &'a [u8])>,
    metadata: &HashMap<String, String>,
) -> String {
    let mut h = FNV_OFFSET;
    for (name, shape, bytes) in tensors {
        h = fnv64_words(mix_head(h, name, shape), bytes);
    }
    finish_checksum(h, metadata)
}

/// A function that hands a tensor's values to a sink, in pieces ([`Pieces::values`]).
pub type ValuesFn<'a> = Box<dyn Fn(&mut dyn FnMut(&[f32])) + 'a>;

/// A tensor to write with [`save_pieces`]: its shape, and a function that hands its values
/// to a sink in row-major order, in as many pieces as it likes. It is called twice (once
/// for the checksum, once to write), so it must give the same values both times; a large
/// tensor spread over many owners (the frames of an example set) is then written without a
/// flat copy.
pub struct Pieces<'a> {
    /// The tensor's shape.
    pub shape: Vec<usize>,
    /// Hands the values out.
    pub values: ValuesFn<'a>,
}

impl Pieces<'_> {
    /// How many values its shape holds.
    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// How many values [`save_pieces`] turns into bytes at a time.
const LE_CHUNK: usize = 16 * 1024;

/// Calls `sink` with the little-endian bytes of `p`'s values, a bounded chunk at a time, and
/// returns how many values there were.
fn le_pieces(p: &Pieces<'_>, sink: &mut dyn FnMut(&[u8])) -> usize {
    let mut buf = Vec::with_capacity(LE_CHUNK * 4);
    let mut count = 0;
    (p.values)(&mut |values: &[f32]| {
        count += values.len();
        for chunk in values.chunks(LE_CHUNK) {
            buf.clear();
            buf.extend(chunk.iter().flat_map(|x| x.to_le_bytes()));
            sink(&buf);
        }
    });
    count
}

/// A tensor's entry in a safetensors header: its shape and length, no data.
struct HeaderOnly<'a> {
    shape: &'a [usize],
    len: usize,
}

impl safetensors::View for HeaderOnly<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&[])
    }
    fn data_len(&self) -> usize {
        self.len
    }
}

fn bad(path: &Path, message: String) -> AttributeError {
    AttributeError::Checkpoint {
        path: path.to_owned(),
        message,
    }
}

/// Writes `tensors` and `metadata` to `path` as a checkpoint of `format`, with its
/// checksum, atomically. `metadata` must not use the keys `format` or `checksum`.
pub fn save(
    path: &Path,
    format: &str,
    tensors: &FlatTensors,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let pieces = tensors
        .iter()
        .map(|(k, (shape, flat))| {
            let values: ValuesFn<'_> = Box::new(|sink| sink(flat));
            (
                k.clone(),
                Pieces {
                    shape: shape.clone(),
                    values,
                },
            )
        })
        .collect();
    save_pieces(path, format, &pieces, metadata)
}

/// [`save`] of tensors given in [`Pieces`]: the same file, byte for byte, written through a
/// buffer with the checksum taken as the values pass, so no tensor is ever held flat or as
/// bytes, and neither is the file. A tensor whose pieces do not fill its shape is an error,
/// and `path` is then left as it was.
pub fn save_pieces(
    path: &Path,
    format: &str,
    tensors: &BTreeMap<String, Pieces<'_>>,
    mut metadata: HashMap<String, String>,
) -> Result<()> {
    for key in [FORMAT_KEY, CHECKSUM_KEY] {
        if metadata.contains_key(key) {
            return Err(bad(path, format!("metadata key {key:?} is reserved")));
        }
    }
    metadata.insert(FORMAT_KEY.to_owned(), format.to_owned());
    // The checksum, in name order (the order safetensors writes tensors of one dtype in).
    let mut h = FNV_OFFSET;
    for (name, p) in tensors {
        let mut s = Fnv64Words::new(mix_head(h, name, &p.shape));
        let count = le_pieces(p, &mut |b| s.update(b));
        let want = p.len();
        if count != want {
            return Err(bad(
                path,
                format!(
                    "tensor {name:?} of shape {:?} wants {want} values, its pieces gave {count}",
                    p.shape
                ),
            ));
        }
        h = s.finish();
    }
    metadata.insert(CHECKSUM_KEY.to_owned(), finish_checksum(h, &metadata));
    // The header, as safetensors writes it (data lengths only), with its metadata sorted.
    let heads = tensors.iter().map(|(k, p)| {
        (
            k.as_str(),
            HeaderOnly {
                shape: &p.shape,
                len: p.len() * 4,
            },
        )
    });
    let mut header =
        safetensors::serialize(heads, Some(metadata)).map_err(|e| bad(path, e.to_string()))?;
    canonical_metadata(&mut header);
    ddn_dataset::io::write_atomic_with(path, |w| {
        w.write_all(&header)?;
        for (name, p) in tensors {
            let mut failed = None;
            let count = le_pieces(p, &mut |b| {
                if failed.is_none() {
                    failed = w.write_all(b).err();
                }
            });
            if let Some(e) = failed {
                return Err(e);
            }
            // Pieces that gave other values the second time would make a file whose length
            // or checksum is wrong: refused, and the temporary file removed.
            if count != p.len() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("tensor {name:?}: its pieces gave {count} values the second time"),
                ));
            }
        }
        Ok(())
    })
    .map_err(|e| bad(path, e.to_string()))
}

/// Rewrites a safetensors header with its metadata keys sorted, in place (same length: the
/// same entries in another order). `safetensors` writes the metadata map in hash order, which
/// differs from one map to the next, so the same tensors and metadata would not be the same
/// bytes twice. Every safetensors file the workspace writes goes through it.
pub fn canonical_metadata(bytes: &mut [u8]) {
    let Some(n) = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(|b| u64::from_le_bytes(b) as usize)
    else {
        return;
    };
    let Some(header) = bytes.get(8..8 + n) else {
        return;
    };
    let Ok(mut value) = serde_json::from_slice::<serde_json::Value>(header) else {
        return;
    };
    if let Some(meta) = value
        .get_mut("__metadata__")
        .and_then(serde_json::Value::as_object_mut)
    {
        let mut entries: Vec<(String, serde_json::Value)> =
            std::mem::take(meta).into_iter().collect();
        entries.sort_by(|a, b| a.0.cmp(&b.0));
        meta.extend(entries);
    }
    let Ok(text) = serde_json::to_vec(&value) else {
        return;
    };
    if text.len() <= n {
        bytes[8..8 + text.len()].copy_from_slice(&text);
        bytes[8 + text.len()..8 + n].fill(b' ');
    }
}

/// Reads the checkpoint of `format` at `path` and verifies its checksum. Errors name the
/// file: another format, a file of this format family that predates checksums, a damaged
/// file ([`AttributeError::Checksum`]), a tensor that is not f32.
pub fn load(path: &Path, format: &str) -> Result<Checkpoint> {
    load_with(path, format, |views, metadata| {
        let tensors = views
            .iter()
            .map(|v| (v.name.clone(), (v.shape.clone(), f32_from_le(v.bytes))))
            .collect();
        Ok(Checkpoint {
            tensors,
            metadata: metadata.clone(),
        })
    })
}

/// A verified tensor of a checkpoint as [`load_with`] lends it: its F32 values as
/// little-endian bytes, in the file's buffer.
#[derive(Clone, Debug)]
pub struct TensorBytes<'a> {
    /// The tensor's name.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values' little-endian bytes.
    pub bytes: &'a [u8],
}

impl TensorBytes<'_> {
    /// Values `start..start + n` (counted in f32s), or None past the end.
    pub fn values(&self, start: usize, n: usize) -> Option<Vec<f32>> {
        self.bytes.get(start * 4..(start + n) * 4).map(f32_from_le)
    }
}

/// [`load`] that lends the verified tensors (in name order) and the metadata to `read`
/// instead of copying every tensor out: a reader that builds its own structures from them
/// holds the file once and its structures, not a flat copy of every tensor too.
pub fn load_with<T, E: From<AttributeError>>(
    path: &Path,
    format: &str,
    read: impl FnOnce(&[TensorBytes<'_>], &HashMap<String, String>) -> std::result::Result<T, E>,
) -> std::result::Result<T, E> {
    let bytes = std::fs::read(path).map_err(|e| bad(path, e.to_string()))?;
    let (tensors, metadata) = verified(path, format, &bytes)?;
    read(&tensors, &metadata)
}

/// The tensors and metadata of a checkpoint file's `bytes`, checked as [`load`] says.
fn verified<'a>(
    path: &Path,
    format: &str,
    bytes: &'a [u8],
) -> Result<(Vec<TensorBytes<'a>>, HashMap<String, String>)> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| bad(path, e.to_string()))?;
    let metadata = header.metadata().clone().unwrap_or_default();
    let found_format = metadata.get(FORMAT_KEY).map(String::as_str);
    let family = |f: &str| f.split('/').next().unwrap_or_default().to_owned();
    let Some(expected) = metadata.get(CHECKSUM_KEY).cloned() else {
        return Err(bad(
            path,
            match found_format {
                Some(f) if family(f) == family(format) => format!(
                    "written before checkpoints carried checksums (format {f:?}, now {format:?}), so its contents cannot be verified; retrain into a new --out folder (or delete this file to start the run over)"
                ),
                _ => format!("not a {format:?} checkpoint (format {found_format:?})"),
            },
        ));
    };
    if found_format != Some(format) {
        return Err(bad(
            path,
            format!("not a {format:?} checkpoint (format {found_format:?})"),
        ));
    }
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(path, e.to_string()))?;
    let mut views = st.tensors();
    views.sort_by(|a, b| a.0.cmp(&b.0));
    let found = checksum(
        views.iter().map(|(k, v)| (k.as_str(), v.shape(), v.data())),
        &metadata,
    );
    if found != expected {
        return Err(AttributeError::Checksum {
            path: path.to_owned(),
            expected,
            found,
        });
    }
    let mut lent = Vec::with_capacity(views.len());
    for (name, view) in views {
        if view.dtype() != Dtype::F32 {
            return Err(bad(
                path,
                format!("tensor {name:?} is {:?}, want F32", view.dtype()),
            ));
        }
        lent.push(TensorBytes {
            shape: view.shape().to_vec(),
            bytes: view.data(),
            name,
        });
    }
    Ok((lent, metadata))
}

/// The metadata key of a training checkpoint's optimiser step.
pub const STEP_KEY: &str = "step";

/// Writes a resumable trainer's checkpoint atomically: the model's variables under
/// `model.`, the optimiser's moments under `opt.`, `step` and `metadata` (the run's identity
/// entries, its logs). What [`resume_training`] reads back.
pub fn save_training(
    path: &Path,
    format: &str,
    params: &super::Params,
    opt: &super::AdamW,
    step: usize,
    mut metadata: HashMap<String, String>,
) -> Result<()> {
    let mut tensors = BTreeMap::new();
    for (k, v) in params.export()? {
        tensors.insert(format!("model.{k}"), v);
    }
    for (k, v) in opt.export()? {
        tensors.insert(format!("opt.{k}"), v);
    }
    metadata.insert(STEP_KEY.to_owned(), step.to_string());
    save(path, format, &tensors, metadata)
}

/// Reads a checkpoint written by [`save_training`] into `params` and `opt` and returns its
/// step and metadata. Each entry of `identity` (a run's fingerprint, model and training
/// configs) must be in the file with the same value; a file of another run is refused
/// naming the key and both values, before anything is imported.
pub fn resume_training(
    path: &Path,
    format: &str,
    identity: &HashMap<String, String>,
    params: &super::Params,
    opt: &mut super::AdamW,
) -> Result<(usize, HashMap<String, String>)> {
    let ck = load(path, format)?;
    check_identity(path, &ck.metadata, identity)?;
    let step: usize = metadata_value(path, &ck.metadata, STEP_KEY)?;
    params.import("model.", &ck.tensors)?;
    opt.import("opt.", &ck.tensors, step)?;
    Ok((step, ck.metadata))
}

/// Checks that the metadata of the checkpoint at `path` holds every entry of `identity`
/// with the same value; the first that differs (in key order) is an error naming the file,
/// the key and both values.
pub fn check_identity(
    path: &Path,
    metadata: &HashMap<String, String>,
    identity: &HashMap<String, String>,
) -> Result<()> {
    let mut keys: Vec<&String> = identity.keys().collect();
    keys.sort();
    for key in keys {
        let theirs = metadata.get(key).map_or("(missing)", String::as_str);
        if theirs != identity[key] {
            return Err(bad(
                path,
                format!(
                    "made with another {key}: {theirs} (now {}); resume with the same settings or use a new --out folder",
                    identity[key]
                ),
            ));
        }
    }
    Ok(())
}

/// The JSON value of metadata entry `key` of the checkpoint at `path`, or an error naming
/// the file and the key.
pub fn metadata_value<T: serde::de::DeserializeOwned>(
    path: &Path,
    metadata: &HashMap<String, String>,
    key: &str,
) -> Result<T> {
    let text = metadata
        .get(key)
        .ok_or_else(|| bad(path, format!("no {key:?} metadata")))?;
    serde_json::from_str(text).map_err(|e| bad(path, format!("bad {key:?} metadata: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    fn sample() -> (FlatTensors, HashMap<String, String>) {
        let tensors = FlatTensors::from([
            ("model.b".to_owned(), (vec![3], vec![0.5, -1.0, 2.0])),
            (
                "model.w".to_owned(),
                (vec![2, 4], (0..8).map(|i| i as f32 * 0.25).collect()),
            ),
        ]);
        let meta = HashMap::from([("step".to_owned(), "7".to_owned())]);
        (tensors, meta)
    }

    #[test]
    fn round_trips_tensors_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let (tensors, meta) = sample();
        save(&path, "test/1", &tensors, meta).unwrap();
        let back = load(&path, "test/1").unwrap();
        assert_eq!(back.tensors, tensors);
        assert_eq!(back.metadata["step"], "7");
        assert_eq!(back.metadata[FORMAT_KEY], "test/1");
        assert!(back.metadata[CHECKSUM_KEY].starts_with("fnv64:"));
        let e = load(&path, "other/1").unwrap_err().to_string();
        assert!(
            e.contains("c.safetensors") && e.contains("not a \"other/1\""),
            "{e}"
        );
        let e = save(
            &path,
            "test/1",
            &tensors,
            HashMap::from([("checksum".into(), "x".into())]),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("reserved"), "{e}");
    }

    #[test]
    fn pieces_write_the_bytes_of_one_flat_serialization() {
        // The file as it was written before pieces: every tensor's bytes, one safetensors
        // buffer, its metadata sorted.
        let dir = tempfile::tempdir().unwrap();
        let (tensors, meta) = sample();
        let mut full = meta.clone();
        full.insert(FORMAT_KEY.to_owned(), "test/1".to_owned());
        let bytes: Vec<(&str, &[usize], Vec<u8>)> = tensors
            .iter()
            .map(|(k, (shape, flat))| (k.as_str(), shape.as_slice(), f32_to_le(flat)))
            .collect();
        let sum = checksum(bytes.iter().map(|(k, s, b)| (*k, *s, b.as_slice())), &full);
        full.insert(CHECKSUM_KEY.to_owned(), sum);
        let views = bytes
            .iter()
            .map(|(k, shape, b)| (*k, TensorView::new(Dtype::F32, shape.to_vec(), b).unwrap()));
        let mut reference = safetensors::serialize(views, Some(full)).unwrap();
        canonical_metadata(&mut reference);
        let path = dir.path().join("flat.safetensors");
        save(&path, "test/1", &tensors, meta.clone()).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), reference);
        // The same values cut into other pieces: the same file.
        let (b, w) = (&tensors["model.b"].1, &tensors["model.w"].1);
        let cut = |v: &[usize], values: &[f32]| -> Vec<Vec<f32>> {
            let mut out = Vec::new();
            let mut at = 0;
            for &n in v {
                out.push(values[at..at + n].to_vec());
                at += n;
            }
            out
        };
        let (bp, wp) = (cut(&[1, 0, 2], b), cut(&[5, 3], w));
        fn piece(parts: &[Vec<f32>]) -> ValuesFn<'_> {
            Box::new(move |sink| parts.iter().for_each(|p| sink(p)))
        }
        let pieces = BTreeMap::from([
            (
                "model.b".to_owned(),
                Pieces {
                    shape: vec![3],
                    values: piece(&bp),
                },
            ),
            (
                "model.w".to_owned(),
                Pieces {
                    shape: vec![2, 4],
                    values: piece(&wp),
                },
            ),
        ]);
        let path = dir.path().join("pieces.safetensors");
        save_pieces(&path, "test/1", &pieces, meta.clone()).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), reference);
        // Pieces short of the shape: refused, and the file is left as it was.
        let short = BTreeMap::from([(
            "model.w".to_owned(),
            Pieces {
                shape: vec![2, 5],
                values: piece(&wp),
            },
        )]);
        let e = save_pieces(&path, "test/1", &short, meta)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("pieces.safetensors")
                && e.contains("\"model.w\" of shape [2, 5] wants 10 values, its pieces gave 8"),
            "{e}"
        );
        assert_eq!(std::fs::read(&path).unwrap(), reference);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            2,
            "no temporary file left"
        );
    }

    #[test]
    fn the_same_checkpoint_is_the_same_bytes() {
        // The metadata map's hash order differs from one map to the next; the file must not.
        let dir = tempfile::tempdir().unwrap();
        let (tensors, _) = sample();
        let meta = || -> HashMap<String, String> {
            (0..12)
                .map(|i| (format!("key{i}"), format!("v{i}")))
                .collect()
        };
        let files: Vec<Vec<u8>> = (0..4)
            .map(|i| {
                let path = dir.path().join(format!("c{i}.safetensors"));
                save(&path, "test/1", &tensors, meta()).unwrap();
                std::fs::read(&path).unwrap()
            })
            .collect();
        assert!(files.iter().all(|f| f == &files[0]));
        assert_eq!(
            load(&dir.path().join("c3.safetensors"), "test/1")
                .unwrap()
                .metadata["key11"],
            "v11"
        );
    }

    #[test]
    fn flipped_bytes_in_the_weights_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let (tensors, meta) = sample();
        save(&path, "test/1", &tensors, meta).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        // The data follow the 8-byte header length and the JSON header; flip 6 bytes of it.
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let data = 8 + header;
        assert_eq!(bytes.len() - data, 4 * (3 + 8));
        for i in [0, 5, 13, 22, 30, 43] {
            bytes[data + i] ^= 0x5a;
        }
        std::fs::write(&path, &bytes).unwrap();
        let e = load(&path, "test/1").unwrap_err();
        let AttributeError::Checksum {
            expected, found, ..
        } = &e
        else {
            panic!("want a checksum error, got {e}");
        };
        assert_ne!(expected, found);
        let msg = e.to_string();
        assert!(
            msg.contains("c.safetensors")
                && msg.contains(expected.as_str())
                && msg.contains(found.as_str()),
            "{msg}"
        );
    }

    #[test]
    fn a_changed_metadata_value_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let (tensors, meta) = sample();
        save(&path, "test/1", &tensors, meta).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        // Same length, so the header still parses: "step":"7" becomes "step":"8".
        let needle = b"\"step\":\"7\"";
        let at = bytes
            .windows(needle.len())
            .position(|w| w == needle)
            .unwrap();
        bytes[at + needle.len() - 2] = b'8';
        std::fs::write(&path, &bytes).unwrap();
        assert!(matches!(
            load(&path, "test/1"),
            Err(AttributeError::Checksum { .. })
        ));
    }

    #[test]
    fn files_without_a_checksum_say_why_they_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.safetensors");
        // As the attribute trainer wrote them before checksums: format /1, no checksum.
        let data = f32_to_le(&[1.0, 2.0]);
        let view = TensorView::new(Dtype::F32, vec![2], &data).unwrap();
        let meta = HashMap::from([("format".to_owned(), "test/1".to_owned())]);
        let out = safetensors::serialize([("model.w", view)], Some(meta)).unwrap();
        std::fs::write(&path, out).unwrap();
        let e = load(&path, "test/2").unwrap_err().to_string();
        assert!(
            e.contains("old.safetensors")
                && e.contains("before checkpoints carried checksums")
                && e.contains("new --out"),
            "{e}"
        );
        // A safetensors file of another kind (no format) is simply not a checkpoint.
        let view = TensorView::new(Dtype::F32, vec![2], &data).unwrap();
        let out = safetensors::serialize([("w", view)], None).unwrap();
        std::fs::write(&path, out).unwrap();
        let e = load(&path, "test/2").unwrap_err().to_string();
        assert!(
            e.contains("not a \"test/2\" checkpoint (format None)"),
            "{e}"
        );
    }
}
