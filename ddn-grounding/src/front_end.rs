//! The learned perception front end: one small CNN pass over a downscaled frame gives
//! class-agnostic boxes (CenterNet-style heads: objectness heatmap, box size, centre
//! offset) and, at every cell, an embedding trained against the frozen text encoder's
//! embeddings of the 109 type phrases, so a proposal's embedding lives where the attribute
//! module expects an object name's feature. Its pooled backbone features are the global
//! image feature (the paper's MAE/ResNet feature).
//!
//! Sizes, from CANDLE-NOTES' measurements on this 2-core CPU: at 128 × 128 a 4-layer net of
//! widths 16-32-64-64 (strides 2-2-2-1, total stride 8: a 16 × 16 grid) costs about 3 ms
//! a frame forward and trains at about 70 frames/s; width costs quadratically, so the
//! early layers stay thin.

use candle_core::{DType, Device, Tensor};
use ddn_attribute::nn::{Conv2d, Params, Scope};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::decode::{HeadMaps, decode_peaks};
use crate::error::{GroundingError, Result};
use crate::image::RgbImage;
use crate::perception::{DEFAULT_K, Percept, Perception, Proposal};

/// The front end's sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrontEndConfig {
    /// The side of the square network input, pixels (frames are resized to it).
    pub input: usize,
    /// Backbone widths; every layer is a 3 × 3 convolution, stride 2 for the first three
    /// and 1 after, so the grid stride is 8 with four or more layers.
    pub widths: Vec<usize>,
    /// Embedding dimension: the text encoder's (384 for MiniLM).
    pub dim: usize,
    /// Proposals a frame.
    pub k: usize,
    /// The lowest objectness a proposal may have.
    pub min_score: f32,
}

impl FrontEndConfig {
    /// A tiny front end for the crate's tests: 32 × 32 input, widths 4-8-8, 6-d
    /// embeddings, k = 5.
    #[cfg(test)]
    pub(crate) fn tiny() -> FrontEndConfig {
        FrontEndConfig {
            input: 32,
            widths: vec![4, 8, 8],
            dim: 6,
            k: 5,
            min_score: 0.0,
        }
    }

    /// The default: 128 × 128 input, widths 16-32-64-64, k = 16, embeddings of `dim`.
    pub fn new(dim: usize) -> FrontEndConfig {
        FrontEndConfig {
            input: 128,
            widths: vec![16, 32, 64, 64],
            dim,
            k: DEFAULT_K,
            min_score: 0.05,
        }
    }

    /// The grid stride in input pixels.
    pub fn stride(&self) -> usize {
        1 << self.widths.len().min(3)
    }

    /// Checks every setting, naming the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = GroundingError::invalid;
        if self.widths.is_empty() || self.widths.contains(&0) || self.widths.len() > 8 {
            return bad(
                "widths",
                format!("{:?}", self.widths),
                "1 to 8 positive widths",
            );
        }
        if !(16..=1024).contains(&self.input) || !self.input.is_multiple_of(self.stride()) {
            return bad(
                "input",
                self.input.to_string(),
                "16..=1024 pixels, a multiple of the grid stride",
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
        Ok(())
    }
}

/// The heads' outputs for a batch, on a grid of `h` × `w` cells.
#[derive(Clone, Debug)]
pub struct Heads {
    /// Objectness logits, (n, 1, h, w).
    pub heat_logits: Tensor,
    /// Box width and height in cells, (n, 2, h, w).
    pub size: Tensor,
    /// Centre offset within the cell, x and y in cells, (n, 2, h, w).
    pub offset: Tensor,
    /// Embeddings, not normalised, (n, dim, h, w).
    pub embedding: Tensor,
    /// The global feature: backbone features averaged over the grid, (n, last width).
    pub global: Tensor,
}

/// The learned front end (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct FrontEnd {
    cfg: FrontEndConfig,
    backbone: Vec<Conv2d>,
    heat: Conv2d,
    boxes: Conv2d,
    embed: Conv2d,
    device: Device,
}

/// CenterNet's prior for the heatmap bias, so training starts from p ≈ 0.1 everywhere
/// instead of 0.5 (Zhou et al. 2019, §4; Lin et al. 2017, focal loss §4.1).
const HEAT_PRIOR_BIAS: f32 = -2.19;

impl FrontEnd {
    /// A front end with weights drawn from `rng` into `s`'s store.
    pub fn new(
        cfg: &FrontEndConfig,
        mut s: Scope<'_>,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<FrontEnd> {
        cfg.validate()?;
        let device = s.device().clone();
        let mut backbone = Vec::new();
        let mut cin = 3;
        for (i, &w) in cfg.widths.iter().enumerate() {
            let stride = if i < 3 { 2 } else { 1 };
            backbone.push(Conv2d::new(
                s.pp(&format!("backbone.{i}")),
                cin,
                w,
                3,
                stride,
                rng,
            )?);
            cin = w;
        }
        let heat = Conv2d::new(s.pp("heat"), cin, 1, 1, 1, rng)?;
        let boxes = Conv2d::new(s.pp("boxes"), cin, 4, 1, 1, rng)?;
        let embed = Conv2d::new(s.pp("embed"), cin, cfg.dim, 1, 1, rng)?;
        Ok(FrontEnd {
            cfg: cfg.clone(),
            backbone,
            heat,
            boxes,
            embed,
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
        // The heatmap bias starts at the prior (the draw above is kept, so the RNG stream
        // does not depend on this choice).
        if let Some(b) = params.get("heat.bias") {
            b.set(&Tensor::full(HEAT_PRIOR_BIAS, 1, device)?)?;
        }
        Ok((fe, params))
    }

    /// The sizes.
    pub fn config(&self) -> &FrontEndConfig {
        &self.cfg
    }

    /// Images to the network's input: resized to `input`², channels first, scaled to about
    /// [-2, 2] ((v / 255 - 0.5) / 0.25), (n, 3, input, input).
    pub fn input_tensor(&self, images: &[RgbImage]) -> Result<Tensor> {
        let s = self.cfg.input;
        let mut v = Vec::with_capacity(images.len() * 3 * s * s);
        for img in images {
            let r = if img.width() as usize == s && img.height() as usize == s {
                img.clone()
            } else {
                img.resize(s as u32, s as u32)?
            };
            let px = r.as_bytes();
            for c in 0..3 {
                v.extend(
                    px.iter()
                        .skip(c)
                        .step_by(3)
                        .map(|&b| (f32::from(b) / 255.0 - 0.5) * 4.0),
                );
            }
        }
        Ok(Tensor::from_vec(v, (images.len(), 3, s, s), &self.device)?)
    }

    /// The heads on a batch of input tensors (see [`FrontEnd::input_tensor`]).
    pub fn forward(&self, x: &Tensor) -> Result<Heads> {
        let mut f = x.clone();
        for conv in &self.backbone {
            f = conv.forward(&f)?.relu()?;
        }
        let b = self.boxes.forward(&f)?;
        Ok(Heads {
            heat_logits: self.heat.forward(&f)?,
            size: b.narrow(1, 0, 2)?,
            offset: b.narrow(1, 2, 2)?,
            embedding: self.embed.forward(&f)?,
            global: f.mean((2, 3))?,
        })
    }

    /// Decodes the heads of image `i` of a batch into proposals in an image of
    /// `width` × `height` pixels: the top k heatmap peaks, each with the L2-normalised
    /// embedding of its cell.
    pub fn proposals(
        &self,
        heads: &Heads,
        i: usize,
        width: u32,
        height: u32,
    ) -> Result<Vec<Proposal>> {
        let (_, _, h, w) = heads.heat_logits.dims4()?;
        let stride = self.cfg.stride() as f32;
        let heat: Vec<f32> = sigmoid(&heads.heat_logits.get(i)?)?
            .flatten_all()?
            .to_vec1()?;
        let size: Vec<f32> = (heads.size.get(i)? * f64::from(stride))?
            .flatten_all()?
            .to_vec1()?;
        let offset: Vec<f32> = heads.offset.get(i)?.flatten_all()?.to_vec1()?;
        let maps = HeadMaps {
            w,
            h,
            stride,
            heat: &heat,
            size: &size,
            offset: &offset,
        };
        let s = self.cfg.input as f32;
        let peaks = decode_peaks(&maps, self.cfg.k, self.cfg.min_score, s, s);
        let emb = heads.embedding.get(i)?.flatten_from(1)?; // (dim, h·w)
        let (sx, sy) = (width as f32 / s, height as f32 / s);
        peaks
            .into_iter()
            .map(|p| {
                let e: Vec<f32> = emb.narrow(1, p.cell, 1)?.flatten_all()?.to_vec1()?;
                let norm = e.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
                Ok(Proposal {
                    bbox: ddn_metrics::BBox::new(
                        p.bbox.x0 * sx,
                        p.bbox.y0 * sy,
                        p.bbox.x1 * sx,
                        p.bbox.y1 * sy,
                    ),
                    objectness: p.score,
                    embedding: e.into_iter().map(|x| x / norm).collect(),
                })
            })
            .collect()
    }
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
        self.cfg.widths.last().copied().unwrap_or(0)
    }

    fn perceive(&self, image: &RgbImage) -> Result<Percept> {
        Ok(self.perceive_batch(std::slice::from_ref(image))?.remove(0))
    }

    fn perceive_batch(&self, images: &[RgbImage]) -> Result<Vec<Percept>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let heads = self.forward(&self.input_tensor(images)?)?;
        let global = heads.global.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        images
            .iter()
            .zip(global)
            .enumerate()
            .map(|(i, (img, global))| {
                Ok(Percept {
                    proposals: self.proposals(&heads, i, img.width(), img.height())?,
                    global,
                })
            })
            .collect()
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
    fn shapes_proposals_and_seeds() {
        let cfg = small();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (fe, _) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).unwrap();
        let x = fe
            .input_tensor(&[image(3, 64, 48), image(5, 32, 32)])
            .unwrap();
        assert_eq!(x.dims(), &[2, 3, 32, 32]);
        let heads = fe.forward(&x).unwrap();
        assert_eq!(heads.heat_logits.dims(), &[2, 1, 4, 4]);
        assert_eq!(heads.size.dims(), &[2, 2, 4, 4]);
        assert_eq!(heads.embedding.dims(), &[2, 6, 4, 4]);
        assert_eq!(heads.global.dims(), &[2, 8]);
        let p = fe.perceive(&image(3, 64, 48)).unwrap();
        assert!(!p.proposals.is_empty() && p.proposals.len() <= 5);
        assert_eq!(p.global.len(), 8);
        for q in &p.proposals {
            assert_eq!(q.embedding.len(), 6);
            let n: f32 = q.embedding.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-4);
            assert!(q.bbox.x1 <= 64.0 && q.bbox.y1 <= 48.0);
        }
        // Same seed, same bits.
        let (fe2, _) =
            FrontEnd::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        assert_eq!(fe2.perceive(&image(3, 64, 48)).unwrap(), p);
    }

    #[test]
    fn every_variable_gets_a_gradient() {
        let cfg = small();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (fe, params) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).unwrap();
        let heads = fe
            .forward(&fe.input_tensor(&[image(7, 32, 32)]).unwrap())
            .unwrap();
        let loss = (heads.heat_logits.sum_all().unwrap()
            + heads.size.sqr().unwrap().sum_all().unwrap()
            + heads.offset.sum_all().unwrap()
            + heads.embedding.sqr().unwrap().sum_all().unwrap()
            + heads.global.sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let missing = ddn_attribute::nn::missing_gradients(&params, &grads).unwrap();
        assert!(missing.is_empty(), "no or zero gradient for {missing:?}");
    }

    #[test]
    fn bad_configs_name_their_field() {
        let mut c = small();
        c.input = 30;
        assert!(c.validate().unwrap_err().to_string().contains("input"));
        let mut c = small();
        c.k = 0;
        assert!(c.validate().unwrap_err().to_string().contains("k = 0"));
    }
}
