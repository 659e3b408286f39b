//! The learned perception front end: one small CNN pass over a downscaled frame gives
//! class-agnostic boxes and, for each box, an embedding trained against the frozen text
//! encoder's embeddings of the 109 type phrases, so a proposal's embedding lives where the
//! attribute module expects an object name's feature. Its pooled features are the global
//! image feature (the paper's MAE/ResNet feature).
//!
//! The net is a small encoder–decoder of 3 × 3 convolutions. A stem (stride 2), a fine
//! stage (stride 4) and a coarse stage (stride 8) keep the early layers thin; a context
//! stage (two convolutions at stride 16) widens the receptive field to most of the input,
//! which a box head must see to size a bed that fills the frame. The context is upsampled,
//! added to the coarse features and refined by one more convolution (stride 8: the
//! embeddings and the global feature); that is upsampled again and fused with the fine
//! features by a 1 × 1 convolution, to which a 2 × 2 convolution of stride 2 adds the
//! stem's features (the stem skip: each stride-4 cell reads its four stride-2 cells), and
//! one hidden 1 × 1 layer (stride 4: the box heads, 1 × 1 convolutions). The embedding
//! head is a linear map applied only where an embedding is wanted (a proposal's cell; an
//! object's, in training), not at every cell. The box heads follow TTFNet (Liu et al.
//! 2020, "Training-Time-Friendly Network for Real-Time Object Detection"): an objectness
//! heatmap as in CenterNet, and at every cell the distances from the cell's centre to the
//! box's four sides, trained with a GIoU loss at every cell of an object's central Gaussian
//! region rather than at its centre cell alone — many more box samples an object, which is
//! what makes it train in minutes.
//!
//! Sizes, from CANDLE-NOTES' measurements on this 2-core CPU (convolution backward ≈ 6×
//! the forward) and choices made on validation houses: at 128 × 128 with widths 16-32-64
//! and a 32-channel neck the net is about 60 MFLOP a frame, a third of it the refining
//! convolution; with the hidden layer it raised validation box recall@16 from 0.41 to 0.49
//! at the same steps, while a second refining convolution added 0.01 for 13% more training
//! time and was left out. The stem skip (2026-12-23) raised the recall of objects under
//! 400 px by 0.021 and 0.027 over two seeds (0.608 to 0.618 and 0.598 to 0.601 over all;
//! large objects within seed noise) at 8–11% more training time and up to 5% more
//! inference. See the crate's criterion bench for its speed.

use candle_core::{DType, Device, Tensor};
use ddn_attribute::nn::{Conv2d, Linear, Params, Scope};
use ddn_metrics::BBox;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::decode::{HeadMaps, decode_peaks, nms};
use crate::depth::{DEPTH_POOL, DepthGrid, box_log_depth, grid_cell};
use crate::error::{GroundingError, Result};
use crate::image::RgbImage;
use crate::perception::{DEFAULT_K, Percept, Perception, Proposal};
use crate::refine::BoxRefiner;

/// Input pixels per cell of the box heads' grid.
pub const FINE_STRIDE: usize = 4;
/// Input pixels per cell of the embedding grid.
pub const COARSE_STRIDE: usize = 8;
/// The input must be a multiple of this (the context stage's stride).
pub const INPUT_MULTIPLE: usize = 16;

/// The front end's sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrontEndConfig {
    /// The side of the square network input, pixels (frames are resized to it); a multiple
    /// of 16.
    pub input: usize,
    /// Widths of the stem (stride 2), the fine stage (stride 4) and the coarse and context
    /// stages (stride 8, one convolution, and stride 16, two).
    pub widths: [usize; 3],
    /// Channels of the stride-4 fusion the box heads read.
    pub neck: usize,
    /// Embedding dimension: the text encoder's (384 for MiniLM).
    pub dim: usize,
    /// Proposals a frame.
    pub k: usize,
    /// The lowest objectness a proposal may have.
    pub min_score: f32,
    /// Proposals overlapping a better one by more than this IoU are dropped (1 keeps all).
    pub nms_iou: f32,
    /// A depth head: log-depth predicted on the stride-8 grid, trained against the
    /// renderer's depth, pooled to 4 × 4 into the global feature ([`crate::depth`]).
    /// Checkpoints written before it existed have none.
    #[serde(default)]
    pub depth: bool,
    /// A skip from the stem to the box heads: a 2 × 2 convolution of stride 2 (each
    /// stride-4 cell reads its four stem cells unmixed, a 1 × 1 convolution over the stem
    /// folded into channels) adds the stem's stride-2 features to the neck beside the
    /// fused ones, so the box heads see where edges are at twice their grid's resolution.
    /// Checkpoints written before it existed have none (and a front end without it writes
    /// none, so the records of those runs still match).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub stem_skip: bool,
}

impl FrontEndConfig {
    /// A tiny front end for the crate's tests: 32 × 32 input, widths 4-8-8, a 4-channel
    /// neck, 6-d embeddings, k = 5.
    #[cfg(test)]
    pub(crate) fn tiny() -> FrontEndConfig {
        FrontEndConfig {
            input: 32,
            widths: [4, 8, 8],
            neck: 4,
            dim: 6,
            k: 5,
            min_score: 0.0,
            nms_iou: 1.0,
            depth: true,
            stem_skip: false,
        }
    }

    /// The default: 128 × 128 input, widths 16-32-64, a 32-channel neck, k = 16,
    /// embeddings of `dim`, the depth head and the stem skip.
    pub fn new(dim: usize) -> FrontEndConfig {
        FrontEndConfig {
            input: 128,
            widths: [16, 32, 64],
            neck: 32,
            dim,
            k: DEFAULT_K,
            min_score: 0.05,
            nms_iou: 0.7,
            depth: true,
            stem_skip: true,
        }
    }

    /// Cells a side of the box heads' grid.
    pub fn fine_grid(&self) -> usize {
        self.input / FINE_STRIDE
    }

    /// Cells a side of the embedding grid.
    pub fn coarse_grid(&self) -> usize {
        self.input / COARSE_STRIDE
    }

    /// Checks every setting, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = GroundingError::invalid;
        if self.widths.contains(&0) || self.neck == 0 {
            return bad(
                "widths",
                format!("{:?} (neck {})", self.widths, self.neck),
                "positive widths and neck",
            );
        }
        if !(16..=1024).contains(&self.input) || !self.input.is_multiple_of(INPUT_MULTIPLE) {
            return bad(
                "input",
                self.input.to_string(),
                "16..=1024 pixels, a multiple of 16",
            );
        }
        if self.depth && !self.coarse_grid().is_multiple_of(DEPTH_POOL) {
            return bad(
                "input",
                self.input.to_string(),
                "a multiple of 32 pixels with the depth head (its stride-8 grid is pooled to 4 × 4)",
            );
        }
        if self.dim == 0 {
            return bad("dim", "0".into(), "a positive embedding dimension");
        }
        if !(1..=256).contains(&self.k) {
            return bad("k", self.k.to_string(), "1..=256 proposals");
        }
        if !(0.0..1.0).contains(&self.min_score) {
            return bad(
                "min_score",
                self.min_score.to_string(),
                "a probability in [0, 1)",
            );
        }
        if !(self.nms_iou > 0.0 && self.nms_iou <= 1.0) {
            return bad("nms_iou", self.nms_iou.to_string(), "an IoU in (0, 1]");
        }
        Ok(())
    }
}

/// The heads' outputs for a batch.
#[derive(Clone, Debug)]
pub struct Heads {
    /// Objectness logits on the fine grid, (n, 1, h, w).
    pub heat_logits: Tensor,
    /// Distances from each fine cell's centre to the left, top, right and bottom sides of
    /// its box, in fine cells (positive), (n, 4, h, w).
    pub ltrb: Tensor,
    /// Coarse features, (n, coarse width, h / 2, w / 2): the embedding head's input.
    pub coarse: Tensor,
    /// The global feature: coarse features averaged over the grid, (n, coarse width), and
    /// with the depth head the predicted log-depth pooled to 4 × 4 after them,
    /// (n, coarse width + 16).
    pub global: Tensor,
    /// With the depth head: predicted log-depth on the coarse grid, (n, 1, h / 2, w / 2).
    pub depth: Option<Tensor>,
}

/// The learned front end (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct FrontEnd {
    cfg: FrontEndConfig,
    backbone: [Conv2d; 5],
    refine: Conv2d,
    neck: Conv2d,
    hidden: Conv2d,
    heat: Conv2d,
    boxes: Conv2d,
    embed: Linear,
    depth: Option<Conv2d>,
    /// With [`FrontEndConfig::stem_skip`]: the 2 × 2 convolution from the stem into the
    /// neck.
    skip: Option<Conv2d>,
    /// The second look at each decoded box ([`crate::refine`]), when one is attached.
    refiner: Option<BoxRefiner>,
    device: Device,
}

/// A pixel byte as the network reads it: (v / 255 − 0.5) / 0.25, about [-2, 2]. The box
/// refiner scales its crops alike.
pub(crate) fn input_value(b: u8) -> f32 {
    (f32::from(b) / 255.0 - 0.5) * 4.0
}

/// A peak's box is the heat-weighted mean of the boxes read at the cells of its 3 × 3
/// window that are at least this hot relative to it ([`decode_peaks`]'s vote). Chosen on
/// validation houses over 0.3–0.95 and no vote: it raised box recall@16 from 0.509 to 0.556
/// (0.635 to 0.690 for objects of ≥ 400 px) with the same network.
pub const BOX_VOTE: f32 = 0.7;

/// CenterNet's prior for the heatmap bias, so training starts from p ≈ 0.1 everywhere
/// instead of 0.5 (Zhou et al. 2019, §4; Lin et al. 2017, focal loss §4.1).
const HEAT_PRIOR_BIAS: f32 = -2.19;

/// The depth head's starting bias: log-depth 1 (2.7 m), about a room's mean.
const DEPTH_PRIOR_BIAS: f32 = 1.0;

impl FrontEnd {
    /// A front end with weights drawn from `rng` into `s`'s store; the heatmap bias starts
    /// at CenterNet's prior.
    pub fn new(
        cfg: &FrontEndConfig,
        mut s: Scope<'_>,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<FrontEnd> {
        cfg.validate()?;
        let device = s.device().clone();
        let [ws, wf, wc] = cfg.widths;
        let layers = [
            (3, ws, 2),
            (ws, wf, 2),
            (wf, wc, 2),
            (wc, wc, 2),
            (wc, wc, 1),
        ];
        let mut convs = Vec::with_capacity(layers.len());
        for (i, (cin, cout, stride)) in layers.into_iter().enumerate() {
            convs.push(Conv2d::new(
                s.pp(&format!("backbone.{i}")),
                cin,
                cout,
                3,
                stride,
                rng,
            )?);
        }
        let backbone: [Conv2d; 5] = convs
            .try_into()
            .map_err(|_| GroundingError::Image("five backbone layers".into()))?;
        let refine = Conv2d::new(s.pp("refine"), wc, wc, 3, 1, rng)?;
        let neck = Conv2d::new(s.pp("neck"), wc + wf, cfg.neck, 1, 1, rng)?;
        let hidden = Conv2d::new(s.pp("hidden"), cfg.neck, cfg.neck, 1, 1, rng)?;
        let heat = Conv2d::with_bias(s.pp("heat"), cfg.neck, 1, 1, 1, Some(HEAT_PRIOR_BIAS), rng)?;
        let boxes = Conv2d::new(s.pp("boxes"), cfg.neck, 4, 1, 1, rng)?;
        let embed = Linear::new(s.pp("embed"), wc, cfg.dim, rng)?;
        // Drawn last, so the other weights of a seed are those of a front end without it.
        let depth = if cfg.depth {
            Some(Conv2d::with_bias(
                s.pp("depth"),
                wc,
                1,
                1,
                1,
                Some(DEPTH_PRIOR_BIAS),
                rng,
            )?)
        } else {
            None
        };
        // After the depth head, so every other weight of a seed is the same without it.
        let skip = if cfg.stem_skip {
            Some(Conv2d::new(s.pp("skip"), ws, cfg.neck, 2, 2, rng)?)
        } else {
            None
        };
        Ok(FrontEnd {
            cfg: cfg.clone(),
            backbone,
            refine,
            neck,
            hidden,
            heat,
            boxes,
            embed,
            depth,
            skip,
            refiner: None,
            device,
        })
    }

    /// A new front end with its own parameter store.
    pub fn init(
        cfg: &FrontEndConfig,
        device: &Device,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<(FrontEnd, Params)> {
        let mut params = Params::new(device);
        let fe = FrontEnd::new(cfg, params.root(), rng)?;
        Ok((fe, params))
    }

    /// The same network with another decoding: `k`, `min_score` and `nms_iou` from `cfg`
    /// (the other sizes must be this one's; they are kept).
    pub fn with_decoding(mut self, cfg: FrontEndConfig) -> FrontEnd {
        self.cfg.k = cfg.k;
        self.cfg.min_score = cfg.min_score;
        self.cfg.nms_iou = cfg.nms_iou;
        self
    }

    /// A snapshot for inference: every layer [frozen](Conv2d::frozen) (copies outside any
    /// gradient graph, the convolutions' weights laid out once in their patch order), so
    /// [`FrontEnd::infer`] and perceiving give the same bits at less cost. Later updates of
    /// this network's variables do not reach it.
    pub fn frozen(&self) -> Result<FrontEnd> {
        let conv = |c: &Conv2d| c.frozen();
        let b = &self.backbone;
        Ok(FrontEnd {
            cfg: self.cfg.clone(),
            backbone: [
                conv(&b[0])?,
                conv(&b[1])?,
                conv(&b[2])?,
                conv(&b[3])?,
                conv(&b[4])?,
            ],
            refine: conv(&self.refine)?,
            neck: conv(&self.neck)?,
            hidden: conv(&self.hidden)?,
            heat: conv(&self.heat)?,
            boxes: conv(&self.boxes)?,
            embed: self.embed.frozen()?,
            depth: self.depth.as_ref().map(conv).transpose()?,
            skip: self.skip.as_ref().map(conv).transpose()?,
            refiner: self.refiner.as_ref().map(BoxRefiner::frozen).transpose()?,
            device: self.device.clone(),
        })
    }

    /// The sizes.
    pub fn config(&self) -> &FrontEndConfig {
        &self.cfg
    }

    /// The same network with `refiner` refining every decoded box before it is embedded
    /// (`None` detaches one).
    pub fn with_refiner(mut self, refiner: Option<BoxRefiner>) -> FrontEnd {
        self.refiner = refiner;
        self
    }

    /// The attached box refiner, if any.
    pub fn refiner(&self) -> Option<&BoxRefiner> {
        self.refiner.as_ref()
    }

    /// Images to the network's input: resized to `input`², channels first, scaled to about
    /// [-2, 2] ((v / 255 - 0.5) / 0.25), (n, 3, input, input). An empty image is an error.
    pub fn input_tensor(&self, images: &[RgbImage]) -> Result<Tensor> {
        let s = self.cfg.input;
        // Each image resized and laid out on its own core (a resize is a sixth of a frame),
        // straight into its part of the batch's buffer.
        let mut v = vec![0f32; images.len() * 3 * s * s];
        v.par_chunks_mut(3 * s * s)
            .zip(images)
            .try_for_each(|(planes, img)| -> Result<()> {
                let resized;
                let r = if img.width() as usize == s && img.height() as usize == s {
                    img
                } else {
                    resized = img.resize(s as u32, s as u32)?;
                    &resized
                };
                let px = r.as_bytes();
                for (c, plane) in planes.chunks_exact_mut(s * s).enumerate() {
                    for (out, &b) in plane.iter_mut().zip(px.iter().skip(c).step_by(3)) {
                        *out = input_value(b);
                    }
                }
                Ok(())
            })?;
        Ok(Tensor::from_vec(v, (images.len(), 3, s, s), &self.device)?)
    }

    /// The heads on a batch of input tensors (see [`FrontEnd::input_tensor`]), with the
    /// gradient graph training needs.
    pub fn forward(&self, x: &Tensor) -> Result<Heads> {
        self.forward_with(x, false)
    }

    /// The heads of [`FrontEnd::forward`], bit for bit, for inference: no gradient graph,
    /// the convolutions through [`Conv2d::forward_inference`] (about half of `forward`'s
    /// time for a frame on this CPU). Everything that perceives uses it; training uses
    /// `forward`.
    pub fn infer(&self, x: &Tensor) -> Result<Heads> {
        self.forward_with(&x.detach(), true)
    }

    /// The network, for training or (`inference`) through the inference paths.
    fn forward_with(&self, x: &Tensor, inference: bool) -> Result<Heads> {
        let conv = |layer: &Conv2d, x: &Tensor, relu: bool| -> Result<Tensor> {
            if inference {
                return Ok(layer.forward_inference(x, relu)?);
            }
            let y = layer.forward(x)?;
            Ok(if relu { y.relu()? } else { y })
        };
        let up2 = ddn_attribute::nn::upsample2;
        let b = &self.backbone;
        let stem = conv(&b[0], x, true)?;
        let fine = conv(&b[1], &stem, true)?;
        let coarse = conv(&b[2], &fine, true)?;
        let context = conv(&b[4], &conv(&b[3], &coarse, true)?, true)?;
        let coarse = conv(&self.refine, &(coarse + up2(&context)?)?, true)?;
        let fused = Tensor::cat(&[&up2(&coarse)?, &fine], 1)?;
        let neck = match &self.skip {
            None => conv(&self.neck, &fused, true)?,
            Some(skip) => (conv(&self.neck, &fused, false)? + conv(skip, &stem, false)?)?.relu()?,
        };
        let neck = conv(&self.hidden, &neck, true)?;
        let raw = conv(&self.boxes, &neck, false)?;
        let pooled = coarse.mean((2, 3))?;
        let (depth, global) = match &self.depth {
            Some(head) => {
                let d = conv(head, &coarse, false)?;
                let (n, _, h, w) = d.dims4()?;
                let p = DEPTH_POOL;
                let grid = d
                    .reshape((n, p, h / p, p, w / p))?
                    .mean(4)?
                    .mean(2)?
                    .reshape((n, p * p))?;
                let global = Tensor::cat(&[&pooled, &grid], 1)?;
                (Some(d), global)
            }
            None => (None, pooled),
        };
        Ok(Heads {
            heat_logits: conv(&self.heat, &neck, false)?,
            ltrb: raw.clamp(-6f32, 6f32)?.exp()?,
            global,
            coarse,
            depth,
        })
    }

    /// Decodes the heads of image `i` of a batch into proposals in `image`: the heatmap's
    /// peaks (their boxes voted by hot neighbours, [`BOX_VOTE`]), best first, non-maximum
    /// suppressed at `nms_iou`, at most k; with a [refiner](FrontEnd::with_refiner) each box
    /// refined on `image` and the refined boxes suppressed again; each with the
    /// L2-normalised embedding of the coarse cell under its box's centre.
    pub fn proposals(&self, heads: &Heads, i: usize, image: &RgbImage) -> Result<Vec<Proposal>> {
        let boxes = self.decoded(heads, i, image.width(), image.height())?;
        let boxes = match &self.refiner {
            None => boxes,
            Some(r) => self.refined(r, &[(image, boxes)])?.remove(0),
        };
        self.embed_boxes(heads, i, &boxes, image.width(), image.height())
    }

    /// Each image's decoded boxes refined by `r` in one batch, then suppressed again at
    /// `nms_iou` (their scores kept).
    fn refined(
        &self,
        r: &BoxRefiner,
        decoded: &[(&RgbImage, Vec<(BBox, f32)>)],
    ) -> Result<Vec<Vec<(BBox, f32)>>> {
        let items: Vec<(&RgbImage, Vec<BBox>)> = decoded
            .iter()
            .map(|(img, b)| (*img, b.iter().map(|p| p.0).collect()))
            .collect();
        let refined = r.refine(&items)?;
        Ok(decoded
            .iter()
            .zip(refined)
            .map(|((_, before), boxes)| {
                let scores: Vec<f32> = before.iter().map(|p| p.1).collect();
                self.suppressed(&boxes, &scores)
                    .into_iter()
                    .map(|j| (boxes[j], scores[j]))
                    .collect()
            })
            .collect())
    }

    /// The indices of `boxes` (best first, scored by `scores`) that non-maximum suppression
    /// at `nms_iou` keeps; all of them at `nms_iou` 1.
    fn suppressed(&self, boxes: &[BBox], scores: &[f32]) -> Vec<usize> {
        if self.cfg.nms_iou < 1.0 {
            nms(boxes, scores, self.cfg.nms_iou)
        } else {
            (0..boxes.len()).collect()
        }
    }

    /// The boxes and scores of image `i`'s peaks in an image of `width` × `height`
    /// pixels, before refinement (see [`FrontEnd::proposals`]).
    fn decoded(
        &self,
        heads: &Heads,
        i: usize,
        width: u32,
        height: u32,
    ) -> Result<Vec<(BBox, f32)>> {
        let (_, _, h, w) = heads.heat_logits.dims4()?;
        let heat: Vec<f32> = sigmoid(&heads.heat_logits.get(i)?)?
            .flatten_all()?
            .to_vec1()?;
        let ltrb: Vec<f32> = (heads.ltrb.get(i)? * FINE_STRIDE as f64)?
            .flatten_all()?
            .to_vec1()?;
        let maps = HeadMaps {
            w,
            h,
            stride: FINE_STRIDE as f32,
            heat: &heat,
            ltrb: &ltrb,
        };
        let s = self.cfg.input as f32;
        let k = self.cfg.k;
        let mut peaks = decode_peaks(&maps, 4 * k, self.cfg.min_score, Some(BOX_VOTE), s, s);
        if self.cfg.nms_iou < 1.0 {
            let boxes: Vec<BBox> = peaks.iter().map(|p| p.bbox).collect();
            let scores: Vec<f32> = peaks.iter().map(|p| p.score).collect();
            peaks = self
                .suppressed(&boxes, &scores)
                .into_iter()
                .map(|j| peaks[j])
                .collect();
        }
        peaks.truncate(k);
        let (sx, sy) = (width as f32 / s, height as f32 / s);
        Ok(peaks
            .iter()
            .map(|p| {
                let b = p.bbox;
                (
                    BBox::new(b.x0 * sx, b.y0 * sy, b.x1 * sx, b.y1 * sy),
                    p.score,
                )
            })
            .collect())
    }

    /// Proposals for given boxes of image `i` (in its `width` × `height` pixels), each with
    /// its objectness and the L2-normalised embedding of the coarse cell under its centre.
    /// With the boxes of the simulator's instance ids this is the segmentation-proposal
    /// upper bound (privileged).
    pub fn embed_boxes(
        &self,
        heads: &Heads,
        i: usize,
        boxes: &[(BBox, f32)],
        width: u32,
        height: u32,
    ) -> Result<Vec<Proposal>> {
        if width == 0 || height == 0 {
            return Err(GroundingError::Image(format!(
                "boxes of a {width} × {height} image"
            )));
        }
        let g = self.cfg.coarse_grid();
        let cell = |v: f32, extent: u32| grid_cell(v, extent as f32, g);
        let rows: Vec<u32> = boxes
            .iter()
            .map(|(b, _)| {
                let (cx, cy) = ((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0);
                (cell(cy, height) * g + cell(cx, width)) as u32
            })
            .collect();
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let n = rows.len();
        // The cells of image i alone (the whole batch's layout, for one image of a batch
        // of 32, copied all 32).
        let emb = self.embed_cells(
            &heads.coarse.narrow(0, i, 1)?,
            &Tensor::from_vec(rows, n, &self.device)?,
        )?;
        let emb: Vec<Vec<f32>> = emb.to_dtype(DType::F32)?.to_vec2()?;
        let depth = self.depth_grid(heads, i)?;
        Ok(boxes
            .iter()
            .zip(emb)
            .map(|(&(bbox, objectness), e)| {
                let norm = e.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
                Proposal {
                    bbox,
                    objectness,
                    embedding: e.iter().map(|x| x / norm).collect(),
                    log_depth: depth
                        .as_ref()
                        .map(|g| box_log_depth(g, bbox, width, height)),
                }
            })
            .collect())
    }

    /// The predicted log-depth grids of a batch's heads (none without the depth head).
    pub fn depth_grids(&self, heads: &Heads) -> Result<Option<Vec<DepthGrid>>> {
        let Some(d) = &heads.depth else {
            return Ok(None);
        };
        (0..d.dim(0)?).map(|i| self.depth_grid(heads, i)).collect()
    }

    /// The predicted log-depth grid of image `i` of a batch's heads (none without the
    /// depth head).
    fn depth_grid(&self, heads: &Heads, i: usize) -> Result<Option<DepthGrid>> {
        let Some(d) = &heads.depth else {
            return Ok(None);
        };
        let d = d.get(i)?;
        Ok(Some(DepthGrid {
            side: d.dim(1)?,
            log_depth: d.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
        }))
    }

    /// The embeddings (not normalised), (m, dim), of the coarse cells `rows` of a batch:
    /// indices into its (image, row, column) cells, row-major.
    pub fn embed_rows(&self, heads: &Heads, rows: &Tensor) -> Result<Tensor> {
        self.embed_cells(&heads.coarse, rows)
    }

    /// The embeddings of the cells `rows` of `coarse` (n, c, h, w): indices into its
    /// (image, row, column) cells, row-major.
    fn embed_cells(&self, coarse: &Tensor, rows: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = coarse.dims4()?;
        let f = coarse
            .permute((0, 2, 3, 1))?
            .reshape((n * h * w, c))?
            .index_select(rows, 0)?;
        Ok(self.embed.forward(&f)?)
    }

    /// The segmentation-proposal upper bound (privileged, * in tables): for each image,
    /// proposals at the given boxes (from the simulator's instance ids) with objectness 1
    /// and the embeddings of the same learned head.
    pub fn perceive_boxes(&self, images: &[RgbImage], boxes: &[Vec<BBox>]) -> Result<Vec<Percept>> {
        check_box_lists(images, boxes)?;
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let heads = self.infer(&self.input_tensor(images)?)?;
        self.box_percepts(&heads, images, boxes)
    }

    /// The percepts of a batch whose heads are computed: the decoded proposals of each
    /// image (what [`Perception::perceive_batch`] gives).
    pub fn percepts(&self, heads: &Heads, images: &[RgbImage]) -> Result<Vec<Percept>> {
        let decoded = images
            .par_iter()
            .enumerate()
            .map(|(i, img)| Ok((img, self.decoded(heads, i, img.width(), img.height())?)))
            .collect::<Result<Vec<_>>>()?;
        // With a refiner, every image's boxes go through it in one batch.
        let boxes: Vec<Vec<(BBox, f32)>> = match &self.refiner {
            Some(r) => self.refined(r, &decoded)?,
            None => decoded.into_iter().map(|(_, b)| b).collect(),
        };
        self.assemble(heads, images, |i, img| {
            self.embed_boxes(heads, i, &boxes[i], img.width(), img.height())
        })
    }

    /// The segmentation-upper-bound percepts of a batch whose heads are computed (what
    /// [`FrontEnd::perceive_boxes`] gives), so one forward pass serves both kinds.
    pub fn box_percepts(
        &self,
        heads: &Heads,
        images: &[RgbImage],
        boxes: &[Vec<BBox>],
    ) -> Result<Vec<Percept>> {
        check_box_lists(images, boxes)?;
        self.assemble(heads, images, |i, img| {
            let b: Vec<(BBox, f32)> = boxes[i].iter().map(|&b| (b, 1.0)).collect();
            self.embed_boxes(heads, i, &b, img.width(), img.height())
        })
    }

    /// One percept an image: its proposals from `proposals(i, image)` and its global
    /// feature from `heads` (which must be the heads of exactly these images).
    fn assemble(
        &self,
        heads: &Heads,
        images: &[RgbImage],
        proposals: impl Fn(usize, &RgbImage) -> Result<Vec<Proposal>> + Sync,
    ) -> Result<Vec<Percept>> {
        let global = heads.global.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        if global.len() != images.len() {
            return Err(GroundingError::Image(format!(
                "heads of {} images for {} images",
                global.len(),
                images.len()
            )));
        }
        let percept = |(i, (img, global)): (usize, (&RgbImage, Vec<f32>))| {
            Ok(Percept {
                proposals: proposals(i, img)?,
                global,
            })
        };
        images
            .par_iter()
            .zip(global)
            .enumerate()
            .map(percept)
            .collect()
    }
}

/// One box list an image, or an error naming both counts.
/// An error naming both counts unless `boxes` holds one box list per image.
pub fn check_box_lists(images: &[RgbImage], boxes: &[Vec<BBox>]) -> Result<()> {
    if images.len() != boxes.len() {
        return Err(GroundingError::Image(format!(
            "{} images but {} box lists",
            images.len(),
            boxes.len()
        )));
    }
    Ok(())
}

fn sigmoid(x: &Tensor) -> Result<Tensor> {
    // 1 / (1 + e^-x), in plain ops (the same on every device).
    Ok((x.neg()?.exp()? + 1.0)?.recip()?)
}

impl Perception for FrontEnd {
    type Error = GroundingError;

    fn k(&self) -> usize {
        self.cfg.k
    }

    fn dim(&self) -> usize {
        self.cfg.dim
    }

    fn global_dim(&self) -> usize {
        self.cfg.widths[2]
            + if self.cfg.depth {
                DEPTH_POOL * DEPTH_POOL
            } else {
                0
            }
    }

    fn perceive(&self, image: &RgbImage) -> Result<Percept> {
        Ok(self.perceive_batch(std::slice::from_ref(image))?.remove(0))
    }

    fn perceive_batch(&self, images: &[RgbImage]) -> Result<Vec<Percept>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let heads = self.infer(&self.input_tensor(images)?)?;
        self.percepts(&heads, images)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn small() -> FrontEndConfig {
        FrontEndConfig::tiny()
    }

    fn image(seed: u8, w: u32, h: u32) -> RgbImage {
        let data = (0..3 * w * h)
            .map(|i| (i as u8).wrapping_mul(seed).wrapping_add(seed))
            .collect();
        RgbImage::new(w, h, data).unwrap()
    }

    #[test]
    fn inference_gives_the_bits_of_training_forward() {
        // The default sizes (128 × 128 input, widths 16-32-64, the depth head), with and
        // without the stem skip, a batch of two frames of other sizes: every head of
        // `infer` is `forward`'s, bit for bit.
        for stem_skip in [false, true] {
            inference_matches_forward(&FrontEndConfig {
                stem_skip,
                ..FrontEndConfig::new(24)
            });
        }
    }

    fn inference_matches_forward(cfg: &FrontEndConfig) {
        let cfg = cfg.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (fe, _) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).unwrap();
        let x = fe
            .input_tensor(&[image(3, 300, 300), image(7, 160, 120)])
            .unwrap();
        let (a, b) = (fe.forward(&x).unwrap(), fe.infer(&x).unwrap());
        let bits = |t: &Tensor| -> Vec<u32> {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            v.into_iter().map(f32::to_bits).collect()
        };
        let pairs = [
            (&a.heat_logits, &b.heat_logits),
            (&a.ltrb, &b.ltrb),
            (&a.coarse, &b.coarse),
            (&a.global, &b.global),
            (a.depth.as_ref().unwrap(), b.depth.as_ref().unwrap()),
        ];
        for (i, (a, b)) in pairs.into_iter().enumerate() {
            assert_eq!(a.dims(), b.dims());
            assert!(bits(a) == bits(b), "head {i} differs");
        }
        // The frozen snapshot the agents perceive with: the same heads and proposals.
        let frozen = fe.frozen().unwrap();
        let c = frozen.infer(&x).unwrap();
        for (i, (a, c)) in [
            (&a.heat_logits, &c.heat_logits),
            (&a.ltrb, &c.ltrb),
            (&a.coarse, &c.coarse),
            (&a.global, &c.global),
            (a.depth.as_ref().unwrap(), c.depth.as_ref().unwrap()),
        ]
        .into_iter()
        .enumerate()
        {
            assert!(
                bits(a) == bits(c),
                "head {i} of the frozen front end differs"
            );
        }
        let img = image(3, 300, 300);
        assert_eq!(fe.perceive(&img).unwrap(), frozen.perceive(&img).unwrap());
    }

    #[test]
    fn shapes_proposals_and_seeds() {
        let cfg = small();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (fe, params) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).unwrap();
        // The heatmap bias starts at the prior.
        let b: Vec<f32> = params.get("heat.bias").unwrap().to_vec1().unwrap();
        assert_eq!(b, vec![HEAT_PRIOR_BIAS]);
        let x = fe
            .input_tensor(&[image(3, 64, 48), image(5, 32, 32)])
            .unwrap();
        assert_eq!(x.dims(), &[2, 3, 32, 32]);
        let heads = fe.forward(&x).unwrap();
        assert_eq!(heads.heat_logits.dims(), &[2, 1, 8, 8]);
        assert_eq!(heads.ltrb.dims(), &[2, 4, 8, 8]);
        assert_eq!(heads.coarse.dims(), &[2, 8, 4, 4]);
        // The coarse width and the 4 × 4 pooled depth.
        assert_eq!(heads.global.dims(), &[2, 8 + 16]);
        assert_eq!(heads.depth.as_ref().unwrap().dims(), &[2, 1, 4, 4]);
        assert_eq!(fe.global_dim(), 24);
        let b: Vec<f32> = params.get("depth.bias").unwrap().to_vec1().unwrap();
        assert_eq!(b, vec![DEPTH_PRIOR_BIAS]);
        // The pooled depth in the global feature is the depth grid (4 × 4 here).
        let grids = fe.depth_grids(&heads).unwrap().unwrap();
        let g: Vec<f32> = heads.global.get(1).unwrap().to_vec1().unwrap();
        for (a, b) in g[8..].iter().zip(&grids[1].log_depth) {
            assert!((a - b).abs() < 1e-6);
        }
        let p = fe.perceive(&image(3, 64, 48)).unwrap();
        assert!(!p.proposals.is_empty() && p.proposals.len() <= 5);
        assert_eq!(p.global.len(), 24);
        for q in &p.proposals {
            assert_eq!(q.embedding.len(), 6);
            let n: f32 = q.embedding.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-4);
            assert!(q.bbox.x1 <= 64.0 && q.bbox.y1 <= 48.0);
        }
        // Each proposal carries the depth of its box on its own frame's grid.
        let alone = fe
            .forward(&fe.input_tensor(&[image(3, 64, 48)]).unwrap())
            .unwrap();
        let grid = &fe.depth_grids(&alone).unwrap().unwrap()[0];
        for q in &p.proposals {
            let want = box_log_depth(grid, q.bbox, 64, 48);
            assert!((q.log_depth.unwrap() - want).abs() < 1e-6);
        }
        // Another decoding of the same network: at most 2 proposals, same best ones.
        let two = fe.clone().with_decoding(FrontEndConfig {
            k: 2,
            ..cfg.clone()
        });
        let p2 = two.perceive(&image(3, 64, 48)).unwrap();
        assert_eq!(p2.proposals[..], p.proposals[..2.min(p.proposals.len())]);
        // Same seed, same bits.
        let (fe2, _) =
            FrontEnd::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        assert_eq!(fe2.perceive(&image(3, 64, 48)).unwrap(), p);
    }

    #[test]
    fn given_boxes_take_the_embedding_under_their_centre() {
        let cfg = small();
        let (fe, _) =
            FrontEnd::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(4)).unwrap();
        let img = image(9, 64, 64);
        let heads = fe
            .forward(&fe.input_tensor(std::slice::from_ref(&img)).unwrap())
            .unwrap();
        // A 64-pixel image on a 4 × 4 coarse grid: 16 pixels a cell. Centre (40, 8) is
        // cell (row 0, column 2).
        let b = BBox::new(36.0, 0.0, 44.0, 16.0);
        let p = fe.embed_boxes(&heads, 0, &[(b, 0.3)], 64, 64).unwrap();
        let row = Tensor::new(&[2u32], &Device::Cpu).unwrap();
        let col: Vec<f32> = fe
            .embed_rows(&heads, &row)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let n = col.iter().map(|x| x * x).sum::<f32>().sqrt();
        for (a, c) in p[0].embedding.iter().zip(&col) {
            assert!((a - c / n).abs() < 1e-5);
        }
        assert_eq!((p[0].bbox, p[0].objectness), (b, 0.3));
        let seg = fe
            .perceive_boxes(std::slice::from_ref(&img), &[vec![b]])
            .unwrap();
        assert_eq!(seg[0].proposals[0].embedding, p[0].embedding);
        assert!(fe.perceive_boxes(&[], &[vec![b]]).is_err());
        // One forward pass serves the learned and the box percepts alike.
        let one = std::slice::from_ref(&img);
        assert_eq!(fe.box_percepts(&heads, one, &[vec![b]]).unwrap(), seg);
        assert_eq!(
            fe.percepts(&heads, one).unwrap(),
            fe.perceive_batch(one).unwrap()
        );
        assert!(fe.percepts(&heads, &[img.clone(), img.clone()]).is_err());
        assert!(fe.embed_boxes(&heads, 0, &[(b, 1.0)], 0, 64).is_err());
    }

    #[test]
    fn the_stem_skip_feeds_the_neck_and_leaves_the_other_weights() {
        let cfg = FrontEndConfig {
            stem_skip: true,
            ..small()
        };
        let seed = || ChaCha8Rng::seed_from_u64(1);
        let (fe, with) = FrontEnd::init(&cfg, &Device::Cpu, &mut seed()).unwrap();
        let (plain, without) = FrontEnd::init(&small(), &Device::Cpu, &mut seed()).unwrap();
        // A 2 × 2 kernel over the stem's 4 channels into the 4-channel neck.
        assert_eq!(with.get("skip.weight").unwrap().dims(), &[4, 4, 2, 2]);
        assert!(without.get("skip.weight").is_none());
        let values = |p: &Params, name: &str| -> Vec<f32> {
            p.get(name)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        for name in [
            "backbone.0.weight",
            "neck.weight",
            "embed.weight",
            "depth.weight",
        ] {
            assert_eq!(values(&with, name), values(&without, name), "{name}");
        }
        // It changes the box heads, not the embeddings' features.
        let x = fe.input_tensor(&[image(3, 32, 32)]).unwrap();
        let (a, b) = (fe.forward(&x).unwrap(), plain.forward(&x).unwrap());
        let v = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        assert_eq!(v(&a.coarse), v(&b.coarse));
        assert_ne!(v(&a.ltrb), v(&b.ltrb));
        // A config written before it has none.
        let old = r#"{"input":32,"widths":[4,8,8],"neck":4,"dim":6,"k":5,"min_score":0.0,"nms_iou":1.0,"depth":true}"#;
        let cfg: FrontEndConfig = serde_json::from_str(old).unwrap();
        assert!(!cfg.stem_skip);
        // And a config without it is written as before it existed.
        let plain = serde_json::to_string(&cfg).unwrap();
        assert!(!plain.contains("stem_skip"), "{plain}");
        let mut cfg = cfg;
        cfg.stem_skip = true;
        assert!(
            serde_json::to_string(&cfg)
                .unwrap()
                .contains(r#""stem_skip":true"#)
        );
    }

    #[test]
    fn every_variable_gets_a_gradient() {
        for stem_skip in [false, true] {
            gradients_reach_every_variable(&FrontEndConfig {
                stem_skip,
                ..small()
            });
        }
    }

    fn gradients_reach_every_variable(cfg: &FrontEndConfig) {
        let cfg = cfg.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (fe, params) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).unwrap();
        let heads = fe
            .forward(&fe.input_tensor(&[image(7, 32, 32)]).unwrap())
            .unwrap();
        // Only the heads' losses (the global feature is not trained directly): the
        // context stage must get its gradient through both upsampling paths.
        let rows = Tensor::new(&[0u32, 5, 15], &Device::Cpu).unwrap();
        let emb = fe.embed_rows(&heads, &rows).unwrap();
        let loss = (heads.heat_logits.sum_all().unwrap()
            + heads.ltrb.sqr().unwrap().sum_all().unwrap()
            + emb.sqr().unwrap().sum_all().unwrap()
            + heads.depth.as_ref().unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let missing = ddn_attribute::nn::missing_gradients(&params, &grads).unwrap();
        assert!(missing.is_empty(), "no or zero gradient for {missing:?}");
    }

    #[test]
    fn a_config_written_before_the_depth_head_has_none() {
        let old =
            r#"{"input":32,"widths":[4,8,8],"neck":4,"dim":6,"k":5,"min_score":0.0,"nms_iou":1.0}"#;
        let cfg: FrontEndConfig = serde_json::from_str(old).unwrap();
        assert!(!cfg.depth);
        let (fe, params) =
            FrontEnd::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        assert!(params.get("depth.weight").is_none());
        assert_eq!(fe.global_dim(), 8);
        let heads = fe
            .forward(&fe.input_tensor(&[image(3, 32, 32)]).unwrap())
            .unwrap();
        assert!(heads.depth.is_none() && fe.depth_grids(&heads).unwrap().is_none());
        assert_eq!(heads.global.dims(), &[1, 8]);
        let p = fe.perceive(&image(3, 32, 32)).unwrap();
        assert!(p.proposals.iter().all(|q| q.log_depth.is_none()));
        // The other weights of a seed do not depend on the depth head.
        let (_, with) =
            FrontEnd::init(&small(), &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        let embed = |p: &Params| -> Vec<f32> {
            let w = p.get("embed.weight").unwrap();
            w.flatten_all().unwrap().to_vec1().unwrap()
        };
        assert_eq!(embed(&params), embed(&with));
    }

    #[test]
    fn bad_configs_name_their_field() {
        let mut c = small();
        c.input = 40;
        assert!(c.validate().unwrap_err().to_string().contains("input"));
        let mut c = small();
        c.input = 48;
        assert!(c.validate().unwrap_err().to_string().contains("depth head"));
        c.depth = false;
        c.validate().unwrap();
        let mut c = small();
        c.k = 0;
        assert!(c.validate().unwrap_err().to_string().contains("k = 0"));
        let mut c = small();
        c.nms_iou = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("nms_iou"));
    }
}
