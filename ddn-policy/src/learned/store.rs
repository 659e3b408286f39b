//! The feature store: every step of a set of trajectories through the perception front end
//! and the attribute module, computed once and kept in the run folder as safetensors shards
//! (slot features in f16), so training epochs, later runs and ablations that share the
//! same inputs never run the encoders again.
//!
//! A shard is written atomically and carries the store's identity (which trajectories,
//! which front end, which attribute module, which slot kind); a shard of another identity is
//! an error naming the file and both identities, and a missing shard is computed, so an
//! interrupted precompute resumes where it stopped.
//!
//! The slot features are nearly all of a store (16 KiB a step against under 1 KiB for the
//! rest at 16 proposals of 512), so a store can leave them in its files
//! ([`SlotStorage::Disk`]): each trajectory then holds where its slots lie in its shard file,
//! and a batch reads them ([`Slots::extend_f32`]), from the page cache after the first
//! epoch. Training reads the same bits either way, so the two give the same weights; only
//! the memory differs (the 8,000- and 16,000-trajectory stores hold 2.2 and 4.4 GB of slots).

use std::borrow::Cow;
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use half::f16;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};
use crate::learned::model::{BOX_FEATURES, BOX_FEATURES_WITHOUT_DEPTH};

/// Trajectories per shard.
pub const SHARD_TRAJECTORIES: usize = 64;
/// The shard format: since `/3`, a proposal's box features end with its predicted
/// log-depth ([`BOX_FEATURES`] of them). A shard may also hold an `in_view` tensor (u8, one
/// per step: [`StoredTrajectory::in_view`]); readers that do not know it ignore it, so it
/// did not change the format.
pub const STORE_FORMAT: &str = "ddn-features/3";
/// The format before the proposals' depth: six box features, read with a depth of 0 (what a
/// front end without a depth head gives; the stores of a depth-headed front end are named
/// apart, so none of theirs is read this way).
const STORE_FORMAT_WITHOUT_DEPTH: &str = "ddn-features/2";

/// The per-step inputs of one trajectory, as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredTrajectory {
    /// The trajectory's id.
    pub id: String,
    /// The demand feature.
    pub demand: Vec<f32>,
    /// The action to imitate at each step (the expert's).
    pub labels: Vec<u8>,
    /// The action taken before each step ([`START_ACTION`](super::model::START_ACTION) first).
    pub prev: Vec<u8>,
    /// steps × k × slot_dim, f16 bits, held or in a shard file.
    pub slots: Slots,
    /// steps × k × [`BOX_FEATURES`].
    pub boxes: Vec<f32>,
    /// steps × global_dim.
    pub global: Vec<f32>,
    /// Per step, whether an object satisfying the demand was in view (1) or not (0), the
    /// targets of [`PolicyConfig::aux_in_view`](super::PolicyConfig::aux_in_view), where
    /// they were recorded: DAgger rollouts record them from the frames they render
    /// ([`dagger_trajectories`](super::prepare::dagger_trajectories)); expert trajectories'
    /// come from [`in_view_labels`](super::prepare::in_view_labels) instead and are not
    /// stored (None). Privileged: training data only.
    pub in_view: Option<Vec<u8>>,
}

impl StoredTrajectory {
    /// Its steps.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether it has no step.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

/// Where a store keeps its slot features: held in memory, or left in its shard files and
/// read per batch (the trajectories' other inputs are held either way).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SlotStorage {
    /// Every trajectory's slots in memory.
    Memory,
    /// Each trajectory's slots read from its shard file when a batch needs them; a shard
    /// computed in the run is written, then opened like one found on disk.
    #[default]
    Disk,
}

impl std::str::FromStr for SlotStorage {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "memory" => Ok(Self::Memory),
            "disk" => Ok(Self::Disk),
            _ => Err(format!("slot storage {s:?}: expected memory or disk")),
        }
    }
}

/// Reads `buf.len()` bytes at `offset` of the file at `path`, opened for this read only: a
/// store keeps no file open, so the number of its shards is not bounded by the process's
/// limit on open files. A shard is only ever replaced whole (stores are named by their inputs
/// and written atomically) by one of the same layout, and of the same bytes where it is
/// computed on the same kind of CPU (README, Conventions), or deleted, which is an error
/// naming it.
fn read_at(path: &Path, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    let file = File::open(path)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileExt;
        file.read_exact_at(buf, offset)
    }
    #[cfg(windows)]
    {
        use std::os::windows::fs::FileExt;
        let mut done = 0;
        while done < buf.len() {
            match file.seek_read(&mut buf[done..], offset + done as u64)? {
                0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
                n => done += n,
            }
        }
        Ok(())
    }
    #[cfg(not(any(unix, windows)))]
    {
        use std::io::{Read, Seek, SeekFrom};
        let mut file = file;
        file.seek(SeekFrom::Start(offset))?;
        file.read_exact(buf)
    }
}

/// The little-endian u16s (stored f16 bits) of `bytes`.
fn le_u16s(bytes: &[u8]) -> impl Iterator<Item = u16> + '_ {
    bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
}

/// A trajectory's slot features (steps × k × slot_dim f16 bits).
#[derive(Clone, Debug)]
pub enum Slots {
    /// The bits, held.
    Memory(Vec<u16>),
    /// `len` values at byte `offset` of a shard file, read when asked for.
    File {
        /// The shard's path.
        shard: Arc<Path>,
        /// Where the trajectory's first value starts, in bytes from the file's start.
        offset: u64,
        /// How many f16 values.
        len: usize,
    },
}

impl Default for Slots {
    fn default() -> Self {
        Self::Memory(Vec::new())
    }
}

impl From<Vec<u16>> for Slots {
    fn from(bits: Vec<u16>) -> Self {
        Self::Memory(bits)
    }
}

impl Slots {
    /// How many f16 values.
    pub fn len(&self) -> usize {
        match self {
            Self::Memory(v) => v.len(),
            Self::File { len, .. } => *len,
        }
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether they are held in memory.
    pub fn is_held(&self) -> bool {
        matches!(self, Self::Memory(_))
    }

    /// The bytes of a file's slots, little-endian f16.
    fn file_bytes(shard: &Path, offset: u64, len: usize) -> Result<Vec<u8>> {
        let mut bytes = vec![0u8; len * 2];
        read_at(shard, &mut bytes, offset).map_err(|source| PolicyError::Io {
            path: shard.to_owned(),
            source,
        })?;
        Ok(bytes)
    }

    /// The f16 bits: borrowed when held, read from the shard otherwise.
    pub fn bits(&self) -> Result<Cow<'_, [u16]>> {
        match self {
            Self::Memory(v) => Ok(Cow::Borrowed(v)),
            Self::File { shard, offset, len } => Ok(Cow::Owned(
                le_u16s(&Self::file_bytes(shard, *offset, *len)?).collect(),
            )),
        }
    }

    /// The values as f32, appended to `out` (a batch's assembly).
    pub fn extend_f32(&self, out: &mut Vec<f32>) -> Result<()> {
        match self {
            Self::Memory(v) => extend_f32(out, v),
            Self::File { shard, offset, len } => out.extend(
                le_u16s(&Self::file_bytes(shard, *offset, *len)?)
                    .map(|b| f16::from_bits(b).to_f32()),
            ),
        }
        Ok(())
    }

    /// The same values, held in memory.
    pub fn held(&self) -> Result<Self> {
        Ok(Self::Memory(self.bits()?.into_owned()))
    }
}

/// Equal when their values are (a file that cannot be read equals nothing).
impl PartialEq for Slots {
    fn eq(&self, other: &Self) -> bool {
        match (self.bits(), other.bits()) {
            (Ok(a), Ok(b)) => a == b,
            _ => false,
        }
    }
}

/// The sizes every trajectory of a store shares.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StoreShape {
    /// Proposals a step.
    pub k: usize,
    /// Width of a slot feature.
    pub slot_dim: usize,
    /// Width of the global feature.
    pub global_dim: usize,
    /// Width of the demand feature.
    pub demand_dim: usize,
}

/// A loaded store.
#[derive(Clone, Debug)]
pub struct FeatureStore {
    /// The sizes.
    pub shape: StoreShape,
    /// The trajectories, in order.
    pub trajectories: Vec<StoredTrajectory>,
}

impl FeatureStore {
    /// Steps over all trajectories.
    pub fn steps(&self) -> usize {
        self.trajectories.iter().map(StoredTrajectory::len).sum()
    }
}

/// The path of shard `i` in `dir`.
pub fn shard_path(dir: &Path, i: usize) -> PathBuf {
    dir.join(format!("shard-{i:04}.safetensors"))
}

fn bad(path: &Path, message: impl Into<String>) -> PolicyError {
    PolicyError::Model(format!("{}: {}", path.display(), message.into()))
}

/// Writes one shard atomically.
pub fn write_shard(
    path: &Path,
    identity: &str,
    shape: StoreShape,
    trajectories: &[StoredTrajectory],
) -> Result<()> {
    let steps: usize = trajectories.iter().map(StoredTrajectory::len).sum();
    let n = trajectories.len();
    let mut slots = Vec::with_capacity(steps * shape.k * shape.slot_dim * 2);
    let mut boxes = Vec::with_capacity(steps * shape.k * BOX_FEATURES * 4);
    let mut global = Vec::with_capacity(steps * shape.global_dim * 4);
    let mut demand = Vec::with_capacity(n * shape.demand_dim * 4);
    let (mut labels, mut prev, mut lengths) = (Vec::new(), Vec::new(), Vec::new());
    // The in-view targets are stored when every trajectory has them, and a shard of some
    // with and some without is refused (it could not be read back as it was).
    let with_in_view = trajectories.iter().filter(|t| t.in_view.is_some()).count();
    if with_in_view != 0 && with_in_view != n {
        return Err(bad(
            path,
            format!(
                "{with_in_view} of its {n} trajectories have in-view targets: all or none expected"
            ),
        ));
    }
    let mut in_view = Vec::with_capacity(if with_in_view == n { steps } else { 0 });
    for t in trajectories {
        let s = t.len();
        let ok = t.prev.len() == s
            && t.in_view.as_ref().is_none_or(|v| v.len() == s)
            && t.slots.len() == s * shape.k * shape.slot_dim
            && t.boxes.len() == s * shape.k * BOX_FEATURES
            && t.global.len() == s * shape.global_dim
            && t.demand.len() == shape.demand_dim;
        if !ok {
            return Err(bad(
                path,
                format!(
                    "trajectory {} does not fit the store's sizes {shape:?}",
                    t.id
                ),
            ));
        }
        slots.extend(t.slots.bits()?.iter().flat_map(|v| v.to_le_bytes()));
        boxes.extend(t.boxes.iter().flat_map(|v| v.to_le_bytes()));
        global.extend(t.global.iter().flat_map(|v| v.to_le_bytes()));
        demand.extend(t.demand.iter().flat_map(|v| v.to_le_bytes()));
        labels.extend_from_slice(&t.labels);
        prev.extend_from_slice(&t.prev);
        if let Some(v) = &t.in_view {
            in_view.extend_from_slice(v);
        }
        lengths.extend((s as u32).to_le_bytes());
    }
    fn view<'a>(
        path: &Path,
        dtype: Dtype,
        shape: Vec<usize>,
        bytes: &'a [u8],
    ) -> Result<TensorView<'a>> {
        TensorView::new(dtype, shape, bytes).map_err(|e| bad(path, e.to_string()))
    }
    let k = shape.k;
    let mut tensors = vec![
        (
            "slots",
            view(path, Dtype::F16, vec![steps, k, shape.slot_dim], &slots)?,
        ),
        (
            "boxes",
            view(path, Dtype::F32, vec![steps, k, BOX_FEATURES], &boxes)?,
        ),
        (
            "global",
            view(path, Dtype::F32, vec![steps, shape.global_dim], &global)?,
        ),
        (
            "demand",
            view(path, Dtype::F32, vec![n, shape.demand_dim], &demand)?,
        ),
        ("labels", view(path, Dtype::U8, vec![steps], &labels)?),
        ("prev", view(path, Dtype::U8, vec![steps], &prev)?),
        ("lengths", view(path, Dtype::U32, vec![n], &lengths)?),
    ];
    if n > 0 && with_in_view == n {
        tensors.push(("in_view", view(path, Dtype::U8, vec![steps], &in_view)?));
    }
    let ids: Vec<&str> = trajectories.iter().map(|t| t.id.as_str()).collect();
    let meta = HashMap::from([
        ("format".to_owned(), STORE_FORMAT.to_owned()),
        ("identity".to_owned(), identity.to_owned()),
        (
            "shape".to_owned(),
            serde_json::to_string(&shape).map_err(|e| bad(path, e.to_string()))?,
        ),
        (
            "ids".to_owned(),
            serde_json::to_string(&ids).map_err(|e| bad(path, e.to_string()))?,
        ),
    ]);
    let mut bytes =
        safetensors::serialize(tensors, Some(meta)).map_err(|e| bad(path, e.to_string()))?;
    ddn_attribute::nn::checkpoint::canonical_metadata(&mut bytes);
    Ok(ddn_dataset::io::write_atomic(path, &bytes)?)
}

/// Reads one shard, refusing one of another identity; every trajectory's slots are held.
pub fn read_shard(path: &Path, identity: &str) -> Result<(StoreShape, Vec<StoredTrajectory>)> {
    open_shard(path, identity, SlotStorage::Memory)
}

/// Reads one shard, refusing one of another identity, with its slots held or (`Disk`) left
/// in the file, read from there when asked for: its bytes are checked here, once.
pub fn open_shard(
    path: &Path,
    identity: &str,
    storage: SlotStorage,
) -> Result<(StoreShape, Vec<StoredTrajectory>)> {
    let io = |source| PolicyError::Io {
        path: path.to_owned(),
        source,
    };
    let bytes = std::fs::read(path).map_err(io)?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(path, format!("not a feature shard: {e}")))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(path, format!("not a feature shard: {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let get = |k: &str| {
        meta.get(k)
            .cloned()
            .ok_or_else(|| bad(path, format!("no {k:?} in its metadata")))
    };
    let format = get("format")?;
    let stored_box_features = match format.as_str() {
        STORE_FORMAT => BOX_FEATURES,
        STORE_FORMAT_WITHOUT_DEPTH => BOX_FEATURES_WITHOUT_DEPTH,
        _ => {
            return Err(bad(
                path,
                format!(
                    "format {format:?}, expected {STORE_FORMAT:?} (or the older {STORE_FORMAT_WITHOUT_DEPTH:?})"
                ),
            ));
        }
    };
    let theirs = get("identity")?;
    if theirs != identity {
        return Err(bad(
            path,
            format!(
                "made from other inputs: {theirs}\n  this run: {identity}\nuse another --out, or delete the features folder to recompute it"
            ),
        ));
    }
    let shape: StoreShape =
        serde_json::from_str(&get("shape")?).map_err(|e| bad(path, format!("bad shape: {e}")))?;
    let ids: Vec<String> =
        serde_json::from_str(&get("ids")?).map_err(|e| bad(path, format!("bad ids: {e}")))?;
    let tensor = |name: &str, dtype: Dtype| -> Result<Vec<u8>> {
        let t = st
            .tensor(name)
            .map_err(|e| bad(path, format!("{name}: {e}")))?;
        if t.dtype() != dtype {
            return Err(bad(
                path,
                format!("{name} is {:?}, expected {dtype:?}", t.dtype()),
            ));
        }
        Ok(t.data().to_vec())
    };
    let f32s = |b: Vec<u8>| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    // The slots: held, or where they start in the file (the view borrows `bytes`, which
    // hold the whole file, so its distance from their start is the offset).
    let slot_view = st
        .tensor("slots")
        .map_err(|e| bad(path, format!("slots: {e}")))?;
    if slot_view.dtype() != Dtype::F16 {
        return Err(bad(
            path,
            format!(
                "slots is {:?}, expected {:?}",
                slot_view.dtype(),
                Dtype::F16
            ),
        ));
    }
    let slot_count = slot_view.data().len() / 2;
    let slot_offset = (slot_view.data().as_ptr() as usize)
        .checked_sub(bytes.as_ptr() as usize)
        .filter(|&at| at + 2 * slot_count <= bytes.len())
        .ok_or_else(|| bad(path, "its slots do not lie inside the file"))?
        as u64;
    let held: Option<Vec<u16>> = match storage {
        SlotStorage::Memory => Some(le_u16s(slot_view.data()).collect()),
        SlotStorage::Disk => None,
    };
    let shard: Arc<Path> = Arc::from(path);
    let boxes = f32s(tensor("boxes", Dtype::F32)?);
    // An older shard's boxes gain a depth of 0.
    let boxes = if stored_box_features == BOX_FEATURES {
        boxes
    } else {
        boxes
            .chunks(stored_box_features)
            .flat_map(|b| b.iter().copied().chain(std::iter::once(0.0)))
            .collect()
    };
    let global = f32s(tensor("global", Dtype::F32)?);
    let demand = f32s(tensor("demand", Dtype::F32)?);
    let labels = tensor("labels", Dtype::U8)?;
    let prev = tensor("prev", Dtype::U8)?;
    // Optional: the in-view targets of DAgger rollouts (shards written without them, and
    // every expert store, have none).
    let in_view = if st.names().contains(&"in_view") {
        Some(tensor("in_view", Dtype::U8)?)
    } else {
        None
    };
    let lengths: Vec<usize> = tensor("lengths", Dtype::U32)?
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize)
        .collect();
    let steps: usize = lengths.iter().sum();
    let (k, f, g, dd) = (shape.k, shape.slot_dim, shape.global_dim, shape.demand_dim);
    if ids.len() != lengths.len()
        || labels.len() != steps
        || prev.len() != steps
        || in_view.as_ref().is_some_and(|v| v.len() != steps)
        || slot_count != steps * k * f
        || boxes.len() != steps * k * BOX_FEATURES
        || global.len() != steps * g
        || demand.len() != ids.len() * dd
    {
        return Err(bad(path, "its tensors do not agree with its lengths"));
    }
    let mut out = Vec::with_capacity(ids.len());
    let mut at = 0;
    for (i, (id, len)) in ids.into_iter().zip(lengths).enumerate() {
        let r = at..at + len;
        out.push(StoredTrajectory {
            id,
            demand: demand[i * dd..(i + 1) * dd].to_vec(),
            labels: labels[r.clone()].to_vec(),
            prev: prev[r.clone()].to_vec(),
            slots: match &held {
                Some(v) => Slots::Memory(v[r.start * k * f..r.end * k * f].to_vec()),
                None => Slots::File {
                    shard: Arc::clone(&shard),
                    offset: slot_offset + (r.start * k * f * 2) as u64,
                    len: len * k * f,
                },
            },
            boxes: boxes[r.start * k * BOX_FEATURES..r.end * k * BOX_FEATURES].to_vec(),
            global: global[r.start * g..r.end * g].to_vec(),
            in_view: in_view.as_ref().map(|v| v[r.clone()].to_vec()),
        });
        at += len;
    }
    Ok((shape, out))
}

/// f32 slot features to the stored f16 bits.
pub fn to_f16_bits(values: &[f32]) -> Vec<u16> {
    values.iter().map(|&v| f16::from_f32(v).to_bits()).collect()
}

/// Stored f16 bits back to f32, appended to `out`.
pub fn extend_f32(out: &mut Vec<f32>, bits: &[u16]) {
    out.extend(bits.iter().map(|&b| f16::from_bits(b).to_f32()));
}

/// Store file `i` (trajectories `range`) of `dir`: read back when it is there (and of this
/// identity and shape), else computed by `compute` and written.
fn store_file(
    dir: &Path,
    i: usize,
    range: std::ops::Range<usize>,
    identity: &str,
    shape: StoreShape,
    storage: SlotStorage,
    compute: &(dyn Fn(std::ops::Range<usize>) -> Result<Vec<StoredTrajectory>> + Sync),
) -> Result<Vec<StoredTrajectory>> {
    let path = shard_path(dir, i);
    if !path.exists() {
        let ts = compute(range.clone())?;
        write_shard(&path, identity, shape, &ts)?;
        if storage == SlotStorage::Memory {
            return Ok(ts);
        }
        // Let go of the computed slots: the trajectories read them from the file just
        // written, as a later run would.
        drop(ts);
    }
    let (theirs, ts) = open_shard(&path, identity, storage)?;
    if theirs != shape || ts.len() != range.len() {
        return Err(bad(
            &path,
            format!(
                "holds {} trajectories of {theirs:?}, expected {} of {shape:?}; delete the folder to recompute it",
                ts.len(),
                range.len()
            ),
        ));
    }
    Ok(ts)
}

/// The store files of `count` trajectories in `dir`: file `i` holds trajectories `64 i ..`.
fn store_files(
    dir: &Path,
    count: usize,
) -> Result<impl Iterator<Item = (usize, std::ops::Range<usize>)>> {
    if count == 0 {
        return Err(bad(dir, "a feature store of no trajectories"));
    }
    std::fs::create_dir_all(dir).map_err(|source| PolicyError::Io {
        path: dir.to_owned(),
        source,
    })?;
    Ok((0..count)
        .step_by(SHARD_TRAJECTORIES)
        .enumerate()
        .map(move |(i, start)| (i, start..(start + SHARD_TRAJECTORIES).min(count))))
}

/// Computes only the store files of `shard` (file `i` is its when `shard.contains(i)`) of
/// the store [`build_store`] would build in `dir`, skipping those already there; returns how
/// many trajectories this shard holds. Shards run on other machines write the other files
/// into the same folder, and [`build_store`] then reads them all: the files, and so the
/// store, are those of one unsharded build.
pub fn build_store_shard(
    dir: &Path,
    identity: &str,
    shape: StoreShape,
    count: usize,
    shard: crate::shard::Shard,
    compute: &(dyn Fn(std::ops::Range<usize>) -> Result<Vec<StoredTrajectory>> + Sync),
    progress: &(dyn Fn(usize) + Sync),
) -> Result<usize> {
    let mut mine = 0;
    for (i, range) in store_files(dir, count)?.filter(|(i, _)| shard.contains(*i)) {
        mine += store_file(dir, i, range, identity, shape, SlotStorage::Disk, compute)?.len();
        progress(mine);
    }
    Ok(mine)
}

/// Builds (or resumes) the store of `count` trajectories in `dir`: shard `i` holds
/// trajectories `64 i ..`; shards already there (of this identity) are read, the others
/// computed by `compute(range)` and written. `storage` says whether the slots are held or
/// read from the shards per batch (the same values either way). `progress` gets the
/// trajectories done.
pub fn build_store(
    dir: &Path,
    identity: &str,
    shape: StoreShape,
    count: usize,
    storage: SlotStorage,
    compute: &(dyn Fn(std::ops::Range<usize>) -> Result<Vec<StoredTrajectory>> + Sync),
    progress: &(dyn Fn(usize) + Sync),
) -> Result<FeatureStore> {
    let mut all = Vec::with_capacity(count);
    for (i, range) in store_files(dir, count)? {
        let end = range.end;
        all.extend(store_file(
            dir, i, range, identity, shape, storage, compute,
        )?);
        progress(end);
    }
    Ok(FeatureStore {
        shape,
        trajectories: all,
    })
}
