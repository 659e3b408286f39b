//! What the policy reads each step, computed from a frame and the demand: the perception
//! front end's k proposals, each read through the frozen attribute module under the demand
//! (or, for the no-attribute-module ablation, its raw embedding), and the global feature.

use candle_core::{DType, Device, Tensor};
use ddn_attribute::AttributeModule;
use ddn_attribute::nn::l2_normalize;
use std::sync::Arc;

use ddn_grounding::clip::ClipEncoder;
use ddn_grounding::{DepthGrid, FrontEnd, Heads, Percept, Perception, RgbImage};
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};
use crate::learned::model::BOX_FEATURES;

/// What a proposal's slot feature is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SlotKind {
    /// The attribute feature of (demand, proposal embedding), L2-normalised (the method).
    Attribute,
    /// The proposal's embedding itself (the no-attribute-module ablation).
    Embedding,
}

/// One step's policy inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct StepFeatures {
    /// k × slot_dim, row-major; zeros for empty slots.
    pub slots: Vec<f32>,
    /// k × [`BOX_FEATURES`]: box (x0, y0, x1, y1 over the frame's width and height),
    /// objectness, score (below) and predicted log-depth (0 without a depth head); zeros for
    /// empty slots (a real proposal's objectness is positive).
    pub boxes: Vec<f32>,
    /// The global image feature.
    pub global: Vec<f32>,
    /// Each real proposal's score for the demand: the cosine between its attribute feature
    /// and that of the demand's own text in the object slot (or, for embeddings, between
    /// the demand feature and the embedding). What the agent names at Done.
    pub scores: Vec<f32>,
    /// The proposals themselves (boxes in pixels), best objectness first.
    pub percept: Percept,
}

/// Frames a forward pass of [`StepEncoder::encode`] and [`StepEncoder::encode_boxes`]
/// takes at most (a bound on the activations' memory).
const ENCODE_BATCH: usize = 32;

/// Frames and a demand to [`StepFeatures`]: the front end, and the frozen attribute module
/// when the slots are attribute features.
#[derive(Clone, Debug)]
pub struct StepEncoder {
    front_end: FrontEnd,
    module: Option<AttributeModule>,
    /// CLIP instead of the front end's crop head, for the proposals' embeddings.
    clip: Option<Arc<ClipEncoder>>,
    device: Device,
}

impl StepEncoder {
    /// Attribute slots when `module` is given, embedding slots when not. The module's
    /// object slot must take the front end's embeddings. The encoder keeps
    /// [frozen](AttributeModule::frozen) snapshots of the module and the
    /// [front end](FrontEnd::frozen).
    pub fn new(
        front_end: FrontEnd,
        module: Option<AttributeModule>,
        device: &Device,
    ) -> Result<Self> {
        if let Some(m) = &module
            && m.config().object_dim != front_end.dim()
        {
            return Err(PolicyError::Model(format!(
                "the attribute module takes {}-d objects but the front end embeds in {} dimensions",
                m.config().object_dim,
                front_end.dim()
            )));
        }
        if let Some(m) = &module
            && m.config().demand_dim != m.config().object_dim
        {
            return Err(PolicyError::Model(format!(
                "the attribute score puts the demand's text in the object slot, so the module's demand_dim ({}) must equal its object_dim ({})",
                m.config().demand_dim,
                m.config().object_dim
            )));
        }
        // A snapshot: the same bits as the module, without a gradient graph and with its
        // weights kept transposed (`AttributeModule::frozen`).
        let module = module.as_ref().map(AttributeModule::frozen).transpose()?;
        // The front end too (`FrontEnd::frozen`: the same bits, its convolutions' weights
        // laid out once).
        let front_end = front_end.frozen()?;
        Ok(StepEncoder {
            front_end,
            module,
            clip: None,
            device: device.clone(),
        })
    }

    /// The same encoder with CLIP's embeddings of the proposals' crops instead of the
    /// front end's crop head (the paper's detector boxes with CLIP features); the attribute
    /// module must take CLIP's dimension.
    pub fn with_clip_crops(mut self, clip: Arc<ClipEncoder>) -> Result<Self> {
        let dim = clip.shape().projection_dim;
        if let Some(m) = &self.module
            && m.config().object_dim != dim
        {
            return Err(PolicyError::Model(format!(
                "the attribute module takes {}-d objects but CLIP ({}) embeds crops in {dim} dimensions: train the attribute module with --model naming the same CLIP folder",
                m.config().object_dim,
                clip.id()
            )));
        }
        self.clip = Some(clip);
        Ok(self)
    }

    /// The CLIP model of the crops, when it replaces the crop head.
    pub fn clip(&self) -> Option<&Arc<ClipEncoder>> {
        self.clip.as_ref()
    }

    /// The dimension of the proposals' embeddings.
    pub fn embedding_dim(&self) -> usize {
        self.clip
            .as_ref()
            .map_or(self.front_end.dim(), |c| c.shape().projection_dim)
    }

    /// The front end's percepts of `images` (at least one) and its heads, with CLIP crop
    /// embeddings when set.
    fn perceive(&self, images: &[RgbImage]) -> Result<(Vec<Percept>, Heads)> {
        let fe = &self.front_end;
        let heads = fe.infer(&fe.input_tensor(images)?)?;
        let mut percepts = fe.percepts(&heads, images)?;
        if let Some(c) = &self.clip {
            ddn_grounding::clip::embed_crops(c, images, &mut percepts)?;
        }
        Ok((percepts, heads))
    }

    /// The front end.
    pub fn front_end(&self) -> &FrontEnd {
        &self.front_end
    }

    /// Which slot features it makes.
    pub fn kind(&self) -> SlotKind {
        if self.module.is_some() {
            SlotKind::Attribute
        } else {
            SlotKind::Embedding
        }
    }

    /// Width of a slot feature.
    pub fn slot_dim(&self) -> usize {
        self.module
            .as_ref()
            .map_or(self.embedding_dim(), |m| m.config().out_dim)
    }

    /// Proposals a step.
    pub fn k(&self) -> usize {
        self.front_end.k()
    }

    /// Width of the global feature.
    pub fn global_dim(&self) -> usize {
        self.front_end.global_dim()
    }

    /// The features of `images` (one episode's or several, all under the same `demand`).
    pub fn encode(&self, images: &[RgbImage], demand: &[f32]) -> Result<Vec<StepFeatures>> {
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(ENCODE_BATCH) {
            let (percepts, _) = self.perceive(chunk)?;
            out.extend(self.read(chunk, percepts, demand)?);
        }
        Ok(out)
    }

    /// The features of one image with the front end's own proposals, and the log-depth
    /// grid its depth head predicts (None without one), from one forward pass.
    pub fn encode_seen(
        &self,
        image: &RgbImage,
        demand: &[f32],
    ) -> Result<(StepFeatures, Option<DepthGrid>)> {
        let images = std::slice::from_ref(image);
        let (percepts, heads) = self.perceive(images)?;
        let depth = self
            .front_end
            .depth_grids(&heads)?
            .and_then(|mut g| g.pop());
        let mut f = self.read(images, percepts, demand)?;
        Ok((f.remove(0), depth))
    }

    /// The features of `images` with segmentation proposals (privileged, * in tables): the
    /// given boxes of each image (its largest `k`, by the order given) embedded by the
    /// front end's head, objectness 1. In batches, as [`StepEncoder::encode`].
    pub fn encode_boxes(
        &self,
        images: &[RgbImage],
        boxes: &[Vec<ddn_metrics::BBox>],
        demand: &[f32],
    ) -> Result<Vec<StepFeatures>> {
        ddn_grounding::front_end::check_box_lists(images, boxes)?;
        let k = self.k();
        let mut out = Vec::with_capacity(images.len());
        for (images, boxes) in images.chunks(ENCODE_BATCH).zip(boxes.chunks(ENCODE_BATCH)) {
            let boxes: Vec<Vec<ddn_metrics::BBox>> = boxes
                .iter()
                .map(|b| b.iter().take(k).copied().collect())
                .collect();
            let mut percepts = self.front_end.perceive_boxes(images, &boxes)?;
            if let Some(c) = &self.clip {
                ddn_grounding::clip::embed_crops(c, images, &mut percepts)?;
            }
            out.extend(self.read(images, percepts, demand)?);
        }
        Ok(out)
    }

    /// The features of percepts already computed for `images`.
    pub fn read(
        &self,
        images: &[RgbImage],
        percepts: Vec<Percept>,
        demand: &[f32],
    ) -> Result<Vec<StepFeatures>> {
        let dd = demand.len();
        let k = self.k();
        let f = self.slot_dim();
        let dim = self.embedding_dim();
        let rows: Vec<f32> = percepts
            .iter()
            .flat_map(|p| p.proposals.iter().flat_map(|q| q.embedding.iter().copied()))
            .collect();
        let m = rows.len() / dim.max(1);
        // (slot features of every proposal, each proposal's score)
        let (slots, scores): (Vec<f32>, Vec<f32>) = match &self.module {
            _ if m == 0 => (Vec::new(), Vec::new()),
            Some(module) => {
                if dd != module.config().demand_dim {
                    return Err(PolicyError::Model(format!(
                        "a {dd}-d demand feature for an attribute module of demand_dim {}",
                        module.config().demand_dim
                    )));
                }
                // The demand's own text in the object slot is the last row: the prototype
                // the proposals are scored against.
                let objects = Tensor::cat(
                    &[
                        Tensor::from_vec(rows, (m, dim), &self.device)?,
                        Tensor::from_slice(demand, (1, dd), &self.device)?,
                    ],
                    0,
                )?;
                let demands = Tensor::from_slice(demand, (1, dd), &self.device)?
                    .broadcast_as((m + 1, dd))?
                    .contiguous()?;
                let a = l2_normalize(&module.forward(&demands, &objects)?)?;
                let proto = a.narrow(0, m, 1)?;
                let a = a.narrow(0, 0, m)?;
                let s = a.broadcast_mul(&proto)?.sum(1)?;
                (
                    a.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
                    s.to_vec1()?,
                )
            }
            None => {
                if dd != dim {
                    return Err(PolicyError::Model(format!(
                        "a {dd}-d demand feature for {dim}-d proposal embeddings"
                    )));
                }
                let norm = demand.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
                let scores = rows
                    .chunks(dim)
                    .map(|e| e.iter().zip(demand).map(|(a, b)| a * b).sum::<f32>() / norm)
                    .collect();
                (rows, scores)
            }
        };
        let mut at = 0;
        let mut out = Vec::with_capacity(percepts.len());
        for (img, p) in images.iter().zip(percepts) {
            let n = p.proposals.len().min(k);
            let mut step_slots = vec![0f32; k * f];
            step_slots[..n * f].copy_from_slice(&slots[at * f..(at + n) * f]);
            let mut boxes = vec![0f32; k * BOX_FEATURES];
            let (w, h) = (img.width().max(1) as f32, img.height().max(1) as f32);
            for (j, q) in p.proposals.iter().take(n).enumerate() {
                let b = q.bbox;
                boxes[j * BOX_FEATURES..(j + 1) * BOX_FEATURES].copy_from_slice(&[
                    b.x0 / w,
                    b.y0 / h,
                    b.x1 / w,
                    b.y1 / h,
                    q.objectness.max(1e-6),
                    scores[at + j],
                    q.log_depth.unwrap_or(0.0),
                ]);
            }
            let step_scores = scores[at..at + n].to_vec();
            at += p.proposals.len();
            out.push(StepFeatures {
                slots: step_slots,
                boxes,
                global: p.global.clone(),
                scores: step_scores,
                percept: p,
            });
        }
        Ok(out)
    }
}
