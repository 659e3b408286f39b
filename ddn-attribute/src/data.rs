//! From a `ddn_dataset::Dataset` to what training and evaluation take: feature tables, the
//! train and validation pair sets (LG mappings of the attribute splits) and the evaluation
//! demands (WG types of held-out demands).

use std::collections::HashSet;

use candle_core::{Device, Tensor};
use ddn_dataset::{Dataset, DemandId, ObjectType, Split};

use crate::contrastive::{NameTable, PairSet, object_key};
use crate::error::{AttributeError, Result};
use crate::eval::EvalDemand;
use crate::nn::rows_tensor;
use crate::object::ObjectEncoder;
use crate::text::{FNV64_START, TextEncoder, fnv64};
use crate::train::Features;

/// Everything the attribute stage needs from a dataset, encoded.
#[derive(Debug)]
pub struct AttributeData {
    /// Object names (canonical keys), by row of `features.objects`.
    pub object_names: NameTable,
    /// The frozen feature tables; row `i` of `features.demands` is the dataset's demand `i`.
    pub features: Features,
    /// LG pairs of the attribute-train split.
    pub train: PairSet,
    /// LG pairs of the attribute-val split.
    pub val: PairSet,
    /// Features of the 109 types' names, in `ObjectType::ALL` order.
    pub type_features: Tensor,
    /// Attribute-val demands with their WG types (for choices made downstream, e.g. in
    /// perception's transfer measurement on validation houses).
    pub validation: Vec<EvalDemand>,
    /// Attribute-test demands with their WG types.
    pub test: Vec<EvalDemand>,
    /// Unseen navigation instructions that are in neither attribute-train nor attribute-val.
    pub unseen: Vec<EvalDemand>,
    /// Unseen navigation instructions left out because the module trains or validates on them.
    pub unseen_overlap: usize,
    /// Names the data and encoder, for run folders (see [`Trainer::new`](crate::Trainer::new)).
    pub fingerprint: String,
}

/// The splits whose LG names train and validate the module.
const LG_SPLITS: [Split; 2] = [Split::AttributeTrain, Split::AttributeVal];

fn type_phrases() -> Vec<String> {
    ObjectType::ALL.iter().map(|t| t.phrase()).collect()
}

impl AttributeData {
    /// Every text [`build`](Self::build) encodes: the demands, the canonical LG names
    /// ([`object_key`]) of the attribute-train and attribute-val demands, and the 109 type
    /// phrases. A caller that warms a cache with them can show progress while they encode.
    pub fn texts(ds: &Dataset) -> Vec<String> {
        let mut texts: Vec<String> = ds.demands().iter().map(|d| d.text.clone()).collect();
        for split in LG_SPLITS {
            texts.extend(
                ds.split(split)
                    .flat_map(|d| d.lg.iter().map(|n| object_key(n))),
            );
        }
        texts.extend(type_phrases());
        texts
    }

    /// Encodes `ds`: every demand through `text`, the LG names of the attribute-train and
    /// attribute-val demands and the 109 type names (`ObjectType::phrase`) through
    /// `objects`, into feature tables on `device`. `model` names the encoder in the
    /// fingerprint.
    pub fn build(
        ds: &Dataset,
        text: &dyn TextEncoder,
        objects: &dyn ObjectEncoder<Object = str>,
        model: &str,
        device: &Device,
    ) -> Result<AttributeData> {
        let refs: Vec<&str> = ds.demands().iter().map(|d| d.text.as_str()).collect();
        let demand_feats = text.encode(&refs)?;
        let mut names = NameTable::default();
        let mut hash = FNV64_START;
        let mut pairs = |split: Split, names: &mut NameTable| {
            let entries: Vec<(u32, Vec<u32>)> = ds
                .splits()
                .get(split)
                .iter()
                .map(|&id| {
                    let d = ds.demand(id);
                    hash = fnv64(hash, d.text.as_bytes());
                    let rows =
                        d.lg.iter()
                            .map(|n| {
                                hash = fnv64(hash, n.as_bytes());
                                names.row(n)
                            })
                            .collect();
                    (id.index() as u32, rows)
                })
                .collect();
            PairSet::new(entries)
        };
        let [train, val] = LG_SPLITS.map(|split| pairs(split, &mut names));
        if train.num_anchor_demands() < 2 || val.num_anchor_demands() < 2 {
            return Err(AttributeError::Mismatch(format!(
                "dataset {:?}: attribute-train has {} and attribute-val {} demands with two or more LG objects; both need at least 2",
                ds.name(),
                train.num_anchor_demands(),
                val.num_anchor_demands()
            )));
        }
        let obj_refs: Vec<&str> = names.texts().iter().map(String::as_str).collect();
        let object_feats = objects.encode_objects(&obj_refs)?;
        let phrases = type_phrases();
        let phrase_refs: Vec<&str> = phrases.iter().map(String::as_str).collect();
        let type_feats = objects.encode_objects(&phrase_refs)?;
        let (dd, od) = (text.dim(), objects.dim());
        let features = Features {
            demands: rows_tensor(&demand_feats, dd, device)?,
            objects: rows_tensor(&object_feats, od, device)?,
        };
        let eval_demand = |id: DemandId| EvalDemand {
            feature: demand_feats[id.index()].clone(),
            types: ds.demand(id).objects.iter().map(|t| t.index()).collect(),
        };
        let of_split = |split: Split| -> Vec<EvalDemand> {
            ds.splits()
                .get(split)
                .iter()
                .map(|&id| eval_demand(id))
                .collect()
        };
        let validation = of_split(Split::AttributeVal);
        let test = of_split(Split::AttributeTest);
        let seen_by_module: HashSet<DemandId> = [Split::AttributeTrain, Split::AttributeVal]
            .iter()
            .flat_map(|s| ds.splits().get(*s).iter().copied())
            .collect();
        let unseen_ids = ds.splits().get(Split::Unseen);
        let unseen: Vec<EvalDemand> = unseen_ids
            .iter()
            .filter(|id| !seen_by_module.contains(id))
            .map(|&id| eval_demand(id))
            .collect();
        let fingerprint = format!(
            "{}: {} train / {} val demands, {} / {} LG pairs, {} object names; encoder {model} ({dd}-d); inputs {hash:016x}",
            ds.name(),
            train.len(),
            val.len(),
            train.num_pairs(),
            val.num_pairs(),
            names.texts().len()
        );
        Ok(AttributeData {
            unseen_overlap: unseen_ids.len() - unseen.len(),
            object_names: names,
            features,
            train,
            val,
            type_features: rows_tensor(&type_feats, od, device)?,
            validation,
            test,
            unseen,
            fingerprint,
        })
    }
}
