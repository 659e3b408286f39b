//! Box refinement: a second look at each proposal at the frame's own resolution.
//!
//! The front end reads a 128 × 128 resize of the frame, and its boxes come from a stride-4
//! grid: an object of 400 px in a 300 × 300 frame is about two of its cells wide, so its
//! box lands at IoU 0.3–0.5 as often as not (the perception section of README.md measures
//! it: two thirds of the large objects the top 16 miss have a proposal on them whose box is
//! too loose). The refiner, after the two-stage detectors' second stage (R-CNN's box
//! regression, Girshick et al. 2014; Cascade R-CNN, Cai and Vasconcelos 2018), crops each
//! proposal's neighbourhood — the box's centre, its sides × [`RefinerConfig::context`] —
//! out of the full frame, resamples it to a small square, and a small CNN regresses the
//! box again from that crop: a shift of the centre in units of the box's sides and a log
//! scale of each side. It is trained after the front end, on the front end's own proposals
//! over the training frames (each matched to the true box it overlaps most, at IoU ≥
//! [`MATCH_IOU`]) and on jittered true boxes, by the GIoU loss of the refined box, which
//! is invariant to the box's scale and so weighs a cup like a bed.
//!
//! Sizes, chosen on validation houses (the default front end of seed 2023, 2,116 objects
//! of ≥ 400 px; box recall@16 at IoU ≥ 0.5 for them went from 0.750 without a refiner):
//! 24 × 24 crops of twice the box's sides, three stride-2 3 × 3 convolutions of 8, 16 and
//! 32 channels and a hidden layer of 128, trained 9,000 steps of 128 crops: 0.844, in 101 s
//! of training (0.837 after 4,500 steps in 55 s). Wider ones scored within 0.005 of it at 2.5–4× its training time and up to
//! 3× its inference (32 × 32 crops and widths 16-32-64: 0.835 after 1,500 steps, 0.842
//! after 3,000; widths 12-24-48: 0.841); a hidden layer of 64 lost 0.008; refining the
//! 32 × 32 one's boxes a second time gained 0.006 and a third lost it again. About 0.15 M
//! multiply-adds a crop, 2.4 M for a frame's 16 proposals against the front end's 30 M;
//! the crate's bench times it.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use ddn_attribute::nn::{
    AdamW, AdamWConfig, Conv2d, Linear, Params, Scope, checkpoint, warmup_cosine,
};
use ddn_metrics::BBox;
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{GroundingError, Result};
use crate::front_end::input_value;
use crate::image::RgbImage;
use crate::train::{resume_with_log, save_with_log};

/// The checkpoint format of a refiner.
pub const FORMAT: &str = "ddn-refiner/1";

/// The refiner's checkpoint in a perception run folder, beside the front end's.
pub const REFINER_FILE: &str = "refiner.safetensors";

/// A proposal teaches the refiner the true box it overlaps most if their IoU is at least
/// this (below it the crop holds too little of the object to say where its sides are).
pub const MATCH_IOU: f32 = 0.3;

/// The smallest side of a crop's region, pixels (a box of a pixel or two would otherwise
/// be sampled as one flat colour).
const MIN_REGION: f32 = 8.0;

/// The largest log scale of a side a refinement may apply (e² ≈ 7.4 either way).
const MAX_LOG_SCALE: f32 = 2.0;

/// The refiner's sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefinerConfig {
    /// The side of the square crop the network reads, pixels (a multiple of 8).
    pub crop: usize,
    /// The crop's region: the box's centre, each side × this.
    pub context: f32,
    /// Channels of the three stride-2 convolutions.
    pub widths: [usize; 3],
    /// Units of the hidden layer.
    pub hidden: usize,
}

impl Default for RefinerConfig {
    fn default() -> Self {
        RefinerConfig {
            crop: 24,
            context: 2.0,
            widths: [8, 16, 32],
            hidden: 128,
        }
    }
}

impl RefinerConfig {
    /// A tiny refiner for tests: 8 × 8 crops, widths 2-4-4, 8 hidden units.
    pub fn tiny() -> RefinerConfig {
        RefinerConfig {
            crop: 8,
            context: 2.0,
            widths: [2, 4, 4],
            hidden: 8,
        }
    }

    /// Checks every setting, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = GroundingError::invalid;
        if !(8..=256).contains(&self.crop) || !self.crop.is_multiple_of(8) {
            return bad(
                "refiner.crop",
                self.crop.to_string(),
                "8..=256 pixels, a multiple of 8",
            );
        }
        if !(self.context >= 1.0 && self.context <= 8.0) {
            return bad(
                "refiner.context",
                self.context.to_string(),
                "a factor in [1, 8]",
            );
        }
        if self.widths.contains(&0) || self.hidden == 0 {
            return bad(
                "refiner.widths",
                format!("{:?} (hidden {})", self.widths, self.hidden),
                "positive widths and hidden units",
            );
        }
        Ok(())
    }

    /// The region a crop of box `b` covers: `b`'s centre, each side × `context` (at least
    /// 8 px).
    pub fn region(&self, b: BBox) -> BBox {
        let (cx, cy) = ((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0);
        let hw = ((b.x1 - b.x0) * self.context).max(MIN_REGION) / 2.0;
        let hh = ((b.y1 - b.y0) * self.context).max(MIN_REGION) / 2.0;
        BBox::new(cx - hw, cy - hh, cx + hw, cy + hh)
    }

    /// The crop of `region` out of `img`, `crop` × `crop` pixels, channels first (bytes):
    /// bilinear samples at the centres of the crop's pixels, mid-grey (128) outside the
    /// image.
    pub fn crop_bytes(&self, img: &RgbImage, region: BBox) -> Vec<u8> {
        let c = self.crop;
        let (w, h) = (img.width() as isize, img.height() as isize);
        let px = img.as_bytes();
        // Each crop column's left source pixel and weight, and each row's: bilinear taps at
        // the centres of the crop's pixels.
        let taps = |start: f32, extent: f32| -> Vec<(isize, f32)> {
            let step = extent / c as f32;
            (0..c)
                .map(|i| {
                    let f = start + (i as f32 + 0.5) * step - 0.5;
                    let f0 = f.floor();
                    (f0 as isize, f - f0)
                })
                .collect()
        };
        let cols = taps(region.x0, region.x1 - region.x0);
        let rows = taps(region.y0, region.y1 - region.y0);
        let at = |x: isize, y: isize, ch: usize| -> f32 {
            if x < 0 || y < 0 || x >= w || y >= h {
                128.0
            } else {
                f32::from(px[3 * (y * w + x) as usize + ch])
            }
        };
        // Rounded half up (the values are in [0, 255]; `f32::round` is a library call
        // here).
        let byte = |v: f32| (v + 0.5).min(255.0) as u8;
        let mut out = vec![128u8; 3 * c * c];
        let plane = c * c;
        for (v, &(y, ty)) in rows.iter().enumerate() {
            let row_inside = y >= 0 && y + 1 < h;
            for (u, &(x, tx)) in cols.iter().enumerate() {
                let o = v * c + u;
                if row_inside && x >= 0 && x + 1 < w {
                    // All four taps inside the image: no bounds to check.
                    let i00 = 3 * (y * w + x) as usize;
                    let i10 = i00 + 3 * w as usize;
                    let q = &px[i00..i00 + 6];
                    let r = &px[i10..i10 + 6];
                    for ch in 0..3 {
                        let top = f32::from(q[ch]) * (1.0 - tx) + f32::from(q[ch + 3]) * tx;
                        let bottom = f32::from(r[ch]) * (1.0 - tx) + f32::from(r[ch + 3]) * tx;
                        out[ch * plane + o] = byte(top * (1.0 - ty) + bottom * ty);
                    }
                } else {
                    for ch in 0..3 {
                        let top = at(x, y, ch) * (1.0 - tx) + at(x + 1, y, ch) * tx;
                        let bottom = at(x, y + 1, ch) * (1.0 - tx) + at(x + 1, y + 1, ch) * tx;
                        out[ch * plane + o] = byte(top * (1.0 - ty) + bottom * ty);
                    }
                }
            }
        }
        out
    }
}

/// A box moved by a refinement `d` = (shift x, shift y, log scale x, log scale y): the
/// centre shifted by `d[0]` and `d[1]` times the box's width and height, each side scaled
/// by e^`d[2]` and e^`d[3]` (clamped to ±2).
pub fn apply_refinement(b: BBox, d: [f32; 4]) -> BBox {
    let (w, h) = (b.x1 - b.x0, b.y1 - b.y0);
    let (cx, cy) = (
        (b.x0 + b.x1) / 2.0 + d[0] * w,
        (b.y0 + b.y1) / 2.0 + d[1] * h,
    );
    let c = |v: f32| v.clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE).exp();
    let (hw, hh) = (w * c(d[2]) / 2.0, h * c(d[3]) / 2.0);
    BBox::new(cx - hw, cy - hh, cx + hw, cy + hh)
}

/// The true box `g` in the frame of proposal `p`: its corners (x0, y0, x1, y1) relative to
/// `p`'s centre, in units of `p`'s width and height (so `p` itself is ±0.5).
pub fn relative_target(p: BBox, g: BBox) -> [f32; 4] {
    let (w, h) = ((p.x1 - p.x0).max(1e-3), (p.y1 - p.y0).max(1e-3));
    let (cx, cy) = ((p.x0 + p.x1) / 2.0, (p.y0 + p.y1) / 2.0);
    [
        (g.x0 - cx) / w,
        (g.y0 - cy) / h,
        (g.x1 - cx) / w,
        (g.y1 - cy) / h,
    ]
}

/// 1 − GIoU between refinements `d` (n, 4), read as [`apply_refinement`] reads them on the
/// unit box, and targets (n, 4) from [`relative_target`]: (n).
pub fn refinement_loss(d: &Tensor, target: &Tensor) -> Result<Tensor> {
    let col = |t: &Tensor, i: usize| t.narrow(1, i, 1);
    let half = |i: usize| -> Result<Tensor> {
        Ok((col(d, i)?.clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE)?.exp()? * 0.5)?)
    };
    let (hw, hh) = (half(2)?, half(3)?);
    let (cx, cy) = (col(d, 0)?, col(d, 1)?);
    let (px0, px1) = ((&cx - &hw)?, (&cx + &hw)?);
    let (py0, py1) = ((&cy - &hh)?, (&cy + &hh)?);
    let (gx0, gy0, gx1, gy1) = (
        col(target, 0)?,
        col(target, 1)?,
        col(target, 2)?,
        col(target, 3)?,
    );
    let iw = (px1.minimum(&gx1)? - px0.maximum(&gx0)?)?.relu()?;
    let ih = (py1.minimum(&gy1)? - py0.maximum(&gy0)?)?.relu()?;
    let inter = (iw * ih)?;
    let area_p = ((&hw * &hh)? * 4.0)?;
    let area_g = ((&gx1 - &gx0)? * (&gy1 - &gy0)?)?;
    let union = ((area_p + area_g)? - &inter)?;
    let cw = (px1.maximum(&gx1)? - px0.minimum(&gx0)?)?;
    let ch = (py1.maximum(&gy1)? - py0.minimum(&gy0)?)?;
    let hull = (cw * ch)?;
    let giou = ((inter / &union)? - ((&hull - union)? / hull)?)?;
    Ok((giou.neg()? + 1.0)?.squeeze(1)?)
}

/// The refiner (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct BoxRefiner {
    cfg: RefinerConfig,
    convs: [Conv2d; 3],
    hidden: Linear,
    out: Linear,
    device: Device,
}

impl BoxRefiner {
    /// A refiner with weights drawn from `rng` into `s`'s store.
    pub fn new(
        cfg: &RefinerConfig,
        mut s: Scope<'_>,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Self> {
        cfg.validate()?;
        let device = s.device().clone();
        let [a, b, c] = cfg.widths;
        let convs = [
            Conv2d::new(s.pp("conv.0"), 3, a, 3, 2, rng)?,
            Conv2d::new(s.pp("conv.1"), a, b, 3, 2, rng)?,
            Conv2d::new(s.pp("conv.2"), b, c, 3, 2, rng)?,
        ];
        let side = cfg.crop / 8;
        let hidden = Linear::new(s.pp("hidden"), c * side * side, cfg.hidden, rng)?;
        let out = Linear::new(s.pp("out"), cfg.hidden, 4, rng)?;
        Ok(BoxRefiner {
            cfg: cfg.clone(),
            convs,
            hidden,
            out,
            device,
        })
    }

    /// A new refiner with its own parameter store.
    pub fn init(
        cfg: &RefinerConfig,
        device: &Device,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<(BoxRefiner, Params)> {
        let mut params = Params::new(device);
        let r = BoxRefiner::new(cfg, params.root(), rng)?;
        Ok((r, params))
    }

    /// A snapshot for inference (every layer frozen; the same bits).
    pub fn frozen(&self) -> Result<BoxRefiner> {
        Ok(BoxRefiner {
            cfg: self.cfg.clone(),
            convs: [
                self.convs[0].frozen()?,
                self.convs[1].frozen()?,
                self.convs[2].frozen()?,
            ],
            hidden: self.hidden.frozen()?,
            out: self.out.frozen()?,
            device: self.device.clone(),
        })
    }

    /// The sizes.
    pub fn config(&self) -> &RefinerConfig {
        &self.cfg
    }

    /// Crops (bytes from [`RefinerConfig::crop_bytes`], one after another) to the network's
    /// input (n, 3, crop, crop), scaled as the front end scales its input.
    pub fn input_tensor(&self, crops: &[u8]) -> Result<Tensor> {
        let c = self.cfg.crop;
        let n = crops.len() / (3 * c * c);
        let v: Vec<f32> = crops.iter().map(|&b| input_value(b)).collect();
        Ok(Tensor::from_vec(v, (n, 3, c, c), &self.device)?)
    }

    /// The refinements (n, 4) of an input batch, with the gradient graph training needs.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, false)
    }

    fn forward_with(&self, x: &Tensor, inference: bool) -> Result<Tensor> {
        let mut h = x.clone();
        for conv in &self.convs {
            h = if inference {
                conv.forward_inference(&h, true)?
            } else {
                conv.forward(&h)?.relu()?
            };
        }
        let n = h.dim(0)?;
        let h = h.reshape((n, h.elem_count() / n.max(1)))?;
        let h = self.hidden.forward(&h)?.relu()?;
        Ok(self.out.forward(&h)?)
    }

    /// Each image's boxes refined: one batch through the network for all of them.
    pub fn refine(&self, items: &[(&RgbImage, Vec<BBox>)]) -> Result<Vec<Vec<BBox>>> {
        // Each image's crops on its own core.
        let per_image: Vec<Vec<u8>> = items
            .par_iter()
            .map(|(img, boxes)| {
                let mut c = Vec::with_capacity(boxes.len() * 3 * self.cfg.crop.pow(2));
                for &b in boxes {
                    c.extend(self.cfg.crop_bytes(img, self.cfg.region(b)));
                }
                c
            })
            .collect();
        let crops = per_image.concat();
        if crops.is_empty() {
            return Ok(items.iter().map(|_| Vec::new()).collect());
        }
        // Four numbers a box, the boxes of the images one after another.
        let d: Vec<f32> = self
            .forward_with(&self.input_tensor(&crops)?, true)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let mut first = 0;
        Ok(items
            .iter()
            .map(|(img, boxes)| {
                let (w, h) = (img.width() as f32, img.height() as f32);
                let rows = &d[4 * first..4 * (first + boxes.len())];
                first += boxes.len();
                boxes
                    .iter()
                    .zip(rows.chunks_exact(4))
                    .map(|(&b, r)| {
                        let r = apply_refinement(b, [r[0], r[1], r[2], r[3]]);
                        BBox::new(
                            r.x0.clamp(0.0, w),
                            r.y0.clamp(0.0, h),
                            r.x1.clamp(0.0, w),
                            r.y1.clamp(0.0, h),
                        )
                    })
                    .collect()
            })
            .collect())
    }
}

/// What the refiner learns from: crops (bytes, channels first) and the true box of each in
/// its proposal's frame ([`relative_target`]).
#[derive(Clone, Debug)]
pub struct RefinerSet {
    crop: usize,
    crops: Vec<u8>,
    targets: Vec<[f32; 4]>,
    fingerprint: String,
}

/// A frame the refiner learns from: the image, its true boxes and the front end's
/// proposals on it.
pub struct RefinerFrame<'a> {
    /// The frame.
    pub image: &'a RgbImage,
    /// Its labelled objects' boxes.
    pub truth: Vec<BBox>,
    /// The front end's boxes on it.
    pub proposals: Vec<BBox>,
}

impl RefinerSet {
    /// The examples of `frames`: every proposal that overlaps a true box by at least
    /// [`MATCH_IOU`] (with the box it overlaps most), and `jitters` boxes a true box drawn
    /// from `rng` about it (centre shifted by up to a quarter of each side, each side
    /// scaled by up to e^±0.4) that overlap it as much. `fingerprint` names the data for
    /// resume checks.
    pub fn build(
        cfg: &RefinerConfig,
        frames: &[RefinerFrame<'_>],
        jitters: usize,
        rng: &mut (impl Rng + ?Sized),
        fingerprint: String,
    ) -> Result<RefinerSet> {
        cfg.validate()?;
        let mut set = RefinerSet {
            crop: cfg.crop,
            crops: Vec::new(),
            targets: Vec::new(),
            fingerprint,
        };
        for f in frames {
            let mut pairs: Vec<(BBox, BBox)> = Vec::new();
            for &p in &f.proposals {
                let best = f
                    .truth
                    .iter()
                    .map(|g| (g.iou(&p), *g))
                    .max_by(|a, b| a.0.total_cmp(&b.0));
                if let Some((iou, g)) = best
                    && iou >= MATCH_IOU
                {
                    pairs.push((p, g));
                }
            }
            for &g in &f.truth {
                let (w, h) = (g.x1 - g.x0, g.y1 - g.y0);
                for _ in 0..jitters {
                    let dx = rng.random_range(-0.25f32..=0.25) * w;
                    let dy = rng.random_range(-0.25f32..=0.25) * h;
                    let sw = rng.random_range(-0.4f32..=0.4).exp();
                    let sh = rng.random_range(-0.4f32..=0.4).exp();
                    let (cx, cy) = ((g.x0 + g.x1) / 2.0 + dx, (g.y0 + g.y1) / 2.0 + dy);
                    let j = BBox::new(
                        cx - w * sw / 2.0,
                        cy - h * sh / 2.0,
                        cx + w * sw / 2.0,
                        cy + h * sh / 2.0,
                    );
                    if j.iou(&g) >= MATCH_IOU {
                        pairs.push((j, g));
                    }
                }
            }
            for (p, g) in pairs {
                set.crops.extend(cfg.crop_bytes(f.image, cfg.region(p)));
                set.targets.push(relative_target(p, g));
            }
        }
        if set.targets.is_empty() {
            return Err(GroundingError::Image(
                "the refiner has no examples: no proposal overlaps a true box and no true box was given".into(),
            ));
        }
        Ok(set)
    }

    /// Examples in the set.
    pub fn len(&self) -> usize {
        self.targets.len()
    }

    /// Whether it has none (never: [`RefinerSet::build`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    /// Example `i`'s crop, mirrored left to right when `mirror` is set, and its target
    /// (mirrored alike).
    fn example(&self, i: usize, mirror: bool, crop: &mut Vec<u8>) -> [f32; 4] {
        let c = self.crop;
        let bytes = &self.crops[i * 3 * c * c..(i + 1) * 3 * c * c];
        let t = self.targets[i];
        if !mirror {
            crop.extend_from_slice(bytes);
            return t;
        }
        for row in bytes.chunks_exact(c) {
            crop.extend(row.iter().rev());
        }
        [-t[2], t[1], -t[0], t[3]]
    }
}

/// How the refiner is trained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefinerTrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Crops per batch.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Jittered copies of each true box beside the front end's proposals.
    pub jitters: usize,
    /// Seed of the weights, the jitters and the batches.
    pub seed: u64,
}

impl Default for RefinerTrainConfig {
    fn default() -> Self {
        RefinerTrainConfig {
            steps: 9000,
            batch: 128,
            lr: 2e-3,
            jitters: 2,
            seed: 2023,
        }
    }
}

impl RefinerTrainConfig {
    /// Checks every setting, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        crate::train::check_schedule(
            ["refine_steps", "refine_batch", "refine_lr"],
            self.steps,
            (self.batch, 4096, "1..=4096 crops"),
            self.lr,
        )?;
        if self.jitters > 64 {
            return GroundingError::invalid("refine_jitters", self.jitters.to_string(), "0..=64");
        }
        Ok(())
    }

    fn warmup(&self) -> usize {
        (self.steps / 10).min(50)
    }
}

/// The trainer of a refiner.
pub struct RefinerTrainer {
    refiner: BoxRefiner,
    params: Params,
    opt: AdamW,
    cfg: RefinerTrainConfig,
    data: RefinerSet,
    step: usize,
    log: Vec<(usize, f32)>,
}

impl RefinerTrainer {
    /// A trainer of a new refiner (weights from `ChaCha8Rng::seed_from_u64(seed)`) on
    /// `data`.
    pub fn new(
        model: &RefinerConfig,
        cfg: RefinerTrainConfig,
        data: RefinerSet,
        device: &Device,
    ) -> Result<RefinerTrainer> {
        cfg.validate()?;
        if data.crop != model.crop {
            return Err(GroundingError::Image(format!(
                "refiner examples of {0} × {0} crops for a refiner of {1} × {1}",
                data.crop, model.crop
            )));
        }
        let (refiner, params) =
            BoxRefiner::init(model, device, &mut ChaCha8Rng::seed_from_u64(cfg.seed))?;
        let opt = AdamW::new(
            AdamWConfig {
                lr: cfg.lr,
                ..AdamWConfig::default()
            },
            &params,
        )?;
        Ok(RefinerTrainer {
            refiner,
            params,
            opt,
            cfg,
            data,
            step: 0,
            log: Vec::new(),
        })
    }

    /// The refiner being trained.
    pub fn refiner(&self) -> &BoxRefiner {
        &self.refiner
    }

    /// Its variables.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Steps taken.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// Whether every step is taken.
    pub fn finished(&self) -> bool {
        self.step >= self.cfg.steps
    }

    /// The log so far: (step, mean loss of its batch).
    pub fn log(&self) -> &[(usize, f32)] {
        &self.log
    }

    /// One step. Step s draws its batch (with replacement) and which crops are mirrored
    /// from `ChaCha8Rng::seed_from_u64(seed)` on stream s + 1, so a resumed run takes the
    /// same steps as one never stopped.
    pub fn step(&mut self) -> Result<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(self.step as u64 + 1);
        let n = self.data.len();
        let mut crops = Vec::with_capacity(self.cfg.batch * 3 * self.data.crop.pow(2));
        let mut targets = Vec::with_capacity(self.cfg.batch * 4);
        for _ in 0..self.cfg.batch {
            let i = rng.random_range(0..n);
            let mirror = rng.random_bool(0.5);
            targets.extend(self.data.example(i, mirror, &mut crops));
        }
        let x = self.refiner.input_tensor(&crops)?;
        let t = Tensor::from_vec(targets, (self.cfg.batch, 4), &self.refiner.device)?;
        let loss = refinement_loss(&self.refiner.forward(&x)?, &t)?.mean_all()?;
        let lr = warmup_cosine(
            self.step,
            self.cfg.warmup(),
            self.cfg.steps,
            self.cfg.lr,
            0.05,
        );
        let grads = loss.backward()?;
        self.opt.step(&self.params, &grads, lr)?;
        self.step += 1;
        let l: f32 = loss.to_scalar()?;
        self.log.push((self.step, l));
        Ok(l)
    }

    fn metadata(&self) -> Result<HashMap<String, String>> {
        crate::train::trainer_identity(self.refiner.config(), &self.cfg, &self.data.fingerprint)
    }

    /// Writes weights, moments, settings and the log to `path`, atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let log: Vec<(usize, u32)> = self.log.iter().map(|&(s, l)| (s, l.to_bits())).collect();
        let at = (&self.params, &self.opt, self.step);
        save_with_log(path, FORMAT, at, self.metadata()?, &log)
    }

    /// Resumes from a checkpoint written by [`RefinerTrainer::save_checkpoint`] with the
    /// same settings and data; anything else is refused naming what differs.
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let id = self.metadata()?;
        let (step, log, _) =
            resume_with_log::<Vec<(usize, u32)>>(path, FORMAT, &id, &self.params, &mut self.opt)?;
        self.step = step;
        self.log = log
            .into_iter()
            .map(|(s, b)| (s, f32::from_bits(b)))
            .collect();
        Ok(())
    }
}

/// A refiner's training log: (step, mean loss of its batch).
pub type RefinerLog = Vec<(usize, f32)>;

/// The refiner of the checkpoint at `path` and its training log, when its training is
/// finished and it was trained with `model`, `cfg` and examples named `fingerprint` (the
/// checkpoint [`RefinerTrainer::resume`] would take): read without building the examples,
/// which a finished run does not need. `None` when its training is not finished (build the
/// examples and resume it); a checkpoint of other settings or examples is refused naming
/// the file and what differs, as `resume` does.
pub fn load_finished(
    path: &Path,
    model: &RefinerConfig,
    cfg: &RefinerTrainConfig,
    fingerprint: &str,
    device: &Device,
) -> Result<Option<(BoxRefiner, RefinerLog)>> {
    let ck = checkpoint::load(path, FORMAT)?;
    let identity = crate::train::trainer_identity(model, cfg, fingerprint)?;
    checkpoint::check_identity(path, &ck.metadata, &identity)?;
    let step: usize = checkpoint::metadata_value(path, &ck.metadata, checkpoint::STEP_KEY)?;
    if step < cfg.steps {
        return Ok(None);
    }
    let log: Vec<(usize, u32)> = checkpoint::metadata_value(path, &ck.metadata, "log")?;
    let (r, params) = BoxRefiner::init(model, device, &mut ChaCha8Rng::seed_from_u64(0))?;
    params.import("model.", &ck.tensors)?;
    let log = log
        .into_iter()
        .map(|(s, b)| (s, f32::from_bits(b)))
        .collect();
    Ok(Some((r.frozen()?, log)))
}

/// Loads the trained refiner of a checkpoint written by
/// [`RefinerTrainer::save_checkpoint`]. A damaged file, another format, or a refiner whose
/// training was paused before its last step is an error naming the file.
pub fn load_refiner(path: &Path, device: &Device) -> Result<BoxRefiner> {
    let ck = checkpoint::load(path, FORMAT)?;
    let cfg: RefinerConfig = checkpoint::metadata_value(path, &ck.metadata, "model_config")?;
    let train: RefinerTrainConfig = checkpoint::metadata_value(path, &ck.metadata, "train_config")?;
    let step: usize = checkpoint::metadata_value(path, &ck.metadata, checkpoint::STEP_KEY)?;
    if step < train.steps {
        return Err(GroundingError::Checkpoint(format!(
            "{}: the box refiner is trained to step {step} of {}; run `ddn train perception` on its folder again to finish it",
            path.display(),
            train.steps
        )));
    }
    let (r, params) = BoxRefiner::init(&cfg, device, &mut ChaCha8Rng::seed_from_u64(0))?;
    params.import("model.", &ck.tensors)?;
    Ok(r)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn image(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> RgbImage {
        let mut data = Vec::with_capacity(3 * (w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                data.extend(f(x, y));
            }
        }
        RgbImage::new(w, h, data).unwrap()
    }

    #[test]
    fn crops_sample_the_region_and_grey_outside() {
        let cfg = RefinerConfig::tiny();
        // Red rises with x; green is constant; blue marks y.
        let img = image(40, 40, |x, y| [(x * 5) as u8, 77, y as u8]);
        // A region exactly on pixels 8..16 of both axes: 8 pixels for 8 crop pixels, so
        // each sample is one pixel's value.
        let c = cfg.crop_bytes(&img, BBox::new(8.0, 8.0, 16.0, 16.0));
        assert_eq!(c.len(), 3 * 64);
        assert_eq!(&c[..8], &[40, 45, 50, 55, 60, 65, 70, 75]);
        assert!(c[64..128].iter().all(|&v| v == 77));
        assert_eq!(c[128 + 8 * 3], 11);
        // Wholly outside the image: mid-grey.
        let out = cfg.crop_bytes(&img, BBox::new(100.0, 100.0, 120.0, 120.0));
        assert!(out.iter().all(|&v| v == 128));
        // The region: the centre kept, the sides doubled, at least 8 px.
        assert_eq!(
            cfg.region(BBox::new(10.0, 10.0, 20.0, 14.0)),
            BBox::new(5.0, 8.0, 25.0, 16.0)
        );
        assert_eq!(
            cfg.region(BBox::new(10.0, 10.0, 11.0, 11.0)),
            BBox::new(6.5, 6.5, 14.5, 14.5)
        );
    }

    #[test]
    fn refinements_targets_and_the_loss_agree() {
        let p = BBox::new(10.0, 20.0, 30.0, 60.0);
        assert_eq!(apply_refinement(p, [0.0; 4]), p);
        // Shift right by half the width, double the height.
        let r = apply_refinement(p, [0.5, 0.0, 0.0, 2f32.ln()]);
        assert!((r.x0 - 20.0).abs() < 1e-4 && (r.x1 - 40.0).abs() < 1e-4);
        assert!((r.y0 - 0.0).abs() < 1e-4 && (r.y1 - 80.0).abs() < 1e-4);
        assert_eq!(relative_target(p, p), [-0.5, -0.5, 0.5, 0.5]);
        let t = relative_target(p, r);
        let dev = Device::Cpu;
        let target = Tensor::new(&[t, [-0.5, -0.5, 0.5, 0.5]], &dev).unwrap();
        let exact =
            Tensor::new(&[[0.5f32, 0.0, 0.0, 2f32.ln()], [0.0, 0.0, 0.0, 0.0]], &dev).unwrap();
        let l: Vec<f32> = refinement_loss(&exact, &target).unwrap().to_vec1().unwrap();
        assert!(l.iter().all(|v| v.abs() < 1e-5), "{l:?}");
        // Off target: the loss grows, up to 2 for boxes far apart.
        let off = Tensor::new(&[[0.0f32; 4], [5.0, 5.0, 0.0, 0.0]], &dev).unwrap();
        let l: Vec<f32> = refinement_loss(&off, &target).unwrap().to_vec1().unwrap();
        assert!(l[0] > 0.2 && l[1] > 1.5 && l[1] <= 2.0, "{l:?}");
    }

    #[test]
    fn every_variable_gets_a_gradient_and_shapes_hold() {
        let cfg = RefinerConfig::tiny();
        let (r, params) =
            BoxRefiner::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        let img = image(30, 30, |x, y| [(x * 7) as u8, (y * 5) as u8, 9]);
        let boxes = vec![
            BBox::new(2.0, 2.0, 12.0, 12.0),
            BBox::new(10.0, 5.0, 28.0, 29.0),
        ];
        let mut crops = cfg.crop_bytes(&img, cfg.region(boxes[0]));
        crops.extend(cfg.crop_bytes(&img, cfg.region(boxes[1])));
        let x = r.input_tensor(&crops).unwrap();
        assert_eq!(x.dims(), &[2, 3, 8, 8]);
        let d = r.forward(&x).unwrap();
        assert_eq!(d.dims(), &[2, 4]);
        let t = Tensor::new(
            &[[-0.4f32, -0.6, 0.5, 0.5], [-0.5, -0.5, 0.3, 0.7]],
            &Device::Cpu,
        )
        .unwrap();
        let loss = refinement_loss(&d, &t).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let missing = ddn_attribute::nn::missing_gradients(&params, &grads).unwrap();
        assert!(missing.is_empty(), "no or zero gradient for {missing:?}");
        // The frozen snapshot refines with the same bits as the training forward.
        let a = r.refine(&[(&img, boxes.clone())]).unwrap();
        let b = r
            .frozen()
            .unwrap()
            .refine(&[(&img, boxes.clone())])
            .unwrap();
        assert_eq!(a, b);
        let dv: Vec<Vec<f32>> = d.to_vec2().unwrap();
        let want = apply_refinement(boxes[1], [dv[1][0], dv[1][1], dv[1][2], dv[1][3]]);
        let got = a[0][1];
        // Clipped to the image.
        assert!((got.x0 - want.x0.clamp(0.0, 30.0)).abs() < 1e-4);
        assert!((got.y1 - want.y1.clamp(0.0, 30.0)).abs() < 1e-4);
        assert!(r.refine(&[(&img, Vec::new())]).unwrap()[0].is_empty());
    }

    fn frames() -> Vec<(RgbImage, Vec<BBox>)> {
        // A bright square on a dark floor, at a few places.
        (0..4u32)
            .map(|i| {
                let (x0, y0) = (4 + 3 * i, 6 + 2 * i);
                let img = image(32, 32, |x, y| {
                    let inside = (x0..x0 + 12).contains(&x) && (y0..y0 + 10).contains(&y);
                    if inside { [230, 200, 40] } else { [20, 30, 40] }
                });
                let truth = vec![BBox::new(
                    x0 as f32,
                    y0 as f32,
                    (x0 + 12) as f32,
                    (y0 + 10) as f32,
                )];
                (img, truth)
            })
            .collect()
    }

    fn set(jitters: usize) -> RefinerSet {
        let f = frames();
        let frames: Vec<RefinerFrame<'_>> = f
            .iter()
            .map(|(image, truth)| RefinerFrame {
                image,
                truth: truth.clone(),
                // One proposal near the object, one on empty floor.
                proposals: vec![
                    BBox::new(
                        truth[0].x0 + 2.0,
                        truth[0].y0 - 1.0,
                        truth[0].x1 + 3.0,
                        truth[0].y1,
                    ),
                    BBox::new(0.0, 26.0, 4.0, 30.0),
                ],
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        RefinerSet::build(
            &RefinerConfig::tiny(),
            &frames,
            jitters,
            &mut rng,
            "test".into(),
        )
        .unwrap()
    }

    #[test]
    fn examples_match_proposals_and_mirror_consistently() {
        let s = set(0);
        // Only the proposals on the object teach: one a frame.
        assert_eq!(s.len(), 4);
        let s3 = set(3);
        assert!(s3.len() > 4 && s3.len() <= 4 + 12);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let t = s.example(0, false, &mut a);
        let m = s.example(0, true, &mut b);
        assert_eq!(m, [-t[2], t[1], -t[0], t[3]]);
        let c = 8;
        assert_eq!(a[3], b[c - 1 - 3]);
        assert_eq!(a[2 * c * c + c + 1], b[2 * c * c + c + (c - 2)]);
        let none = RefinerSet::build(
            &RefinerConfig::tiny(),
            &[],
            2,
            &mut ChaCha8Rng::seed_from_u64(1),
            "x".into(),
        );
        assert!(none.unwrap_err().to_string().contains("no examples"));
    }

    fn trainer(steps: usize) -> RefinerTrainer {
        let cfg = RefinerTrainConfig {
            steps,
            batch: 16,
            lr: 1e-2,
            jitters: 4,
            seed: 5,
        };
        RefinerTrainer::new(&RefinerConfig::tiny(), cfg, set(4), &Device::Cpu).unwrap()
    }

    #[test]
    fn a_short_run_lowers_the_loss_and_resumes_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(REFINER_FILE);
        let mut t = trainer(60);
        for _ in 0..60 {
            t.step().unwrap();
        }
        let log = t.log();
        let mean = |s: &[(usize, f32)]| s.iter().map(|e| e.1).sum::<f32>() / s.len() as f32;
        assert!(mean(&log[50..]) < 0.8 * mean(&log[..10]), "{log:?}");
        // Paused at 25, resumed in a new trainer: the same bits as the run never paused.
        let mut a = trainer(60);
        for _ in 0..25 {
            a.step().unwrap();
        }
        a.save_checkpoint(&path).unwrap();
        let e = load_refiner(&path, &Device::Cpu).unwrap_err().to_string();
        assert!(
            e.contains("step 25 of 60") && e.contains(REFINER_FILE),
            "{e}"
        );
        let (model, cfg, examples) = (
            RefinerConfig::tiny(),
            a.cfg.clone(),
            a.data.fingerprint.clone(),
        );
        let finished = |p: &Path, f: &str| load_finished(p, &model, &cfg, f, &Device::Cpu);
        assert!(finished(&path, &examples).unwrap().is_none());
        let mut b = trainer(60);
        b.resume(&path).unwrap();
        while !b.finished() {
            b.step().unwrap();
        }
        assert_eq!(b.log(), t.log());
        let bits = |p: &Params| p.export().unwrap();
        assert_eq!(bits(b.params()), bits(t.params()));
        b.save_checkpoint(&path).unwrap();
        let loaded = load_refiner(&path, &Device::Cpu).unwrap();
        let f = frames();
        let boxes = vec![BBox::new(5.0, 5.0, 15.0, 15.0)];
        assert_eq!(
            loaded.refine(&[(&f[0].0, boxes.clone())]).unwrap(),
            t.refiner().refine(&[(&f[0].0, boxes.clone())]).unwrap()
        );
        // A finished checkpoint reads without its examples: the trained weights and log.
        let (done, log) = finished(&path, &examples).unwrap().unwrap();
        assert_eq!(log, t.log());
        assert_eq!(
            done.refine(&[(&f[0].0, boxes.clone())]).unwrap(),
            t.refiner()
                .frozen()
                .unwrap()
                .refine(&[(&f[0].0, boxes)])
                .unwrap()
        );
        let e = finished(&path, "other examples").unwrap_err().to_string();
        assert!(e.contains("fingerprint") && e.contains(REFINER_FILE), "{e}");
        // Another run's checkpoint is refused, naming what differs.
        let mut other = trainer(61);
        let e = other.resume(&path).unwrap_err().to_string();
        assert!(e.contains("train_config"), "{e}");
        // A damaged file names itself.
        std::fs::write(&path, b"not a checkpoint").unwrap();
        let e = load_refiner(&path, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains(REFINER_FILE), "{e}");
    }

    #[test]
    fn bad_configs_name_their_field() {
        let mut c = RefinerConfig::tiny();
        c.crop = 12;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("refiner.crop")
        );
        let mut c = RefinerConfig::tiny();
        c.context = 0.5;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("refiner.context")
        );
        let t = RefinerTrainConfig {
            batch: 0,
            ..RefinerTrainConfig::default()
        };
        assert!(
            t.validate()
                .unwrap_err()
                .to_string()
                .contains("refine_batch")
        );
    }
}
