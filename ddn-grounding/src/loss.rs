//! Training targets and losses of the front end: CenterNet's focal loss on a Gaussian
//! heatmap (Zhou et al. 2019, §3), TTFNet's GIoU loss on the distances to a box's sides at
//! every cell of the object's central region, weighted by the Gaussian (Liu et al. 2020,
//! §3.2; GIoU: Rezatofighi et al. 2019), and a symmetric InfoNCE between the centre
//! embeddings and the frozen text embeddings of the objects' type phrases (CLIP's loss,
//! Radford et al. 2021, with the 109 phrases as one side).

use std::collections::BTreeMap;

use candle_core::{D, DType, Device, Tensor};
use ddn_metrics::BBox;

use crate::error::Result;
use crate::front_end::{COARSE_STRIDE, FINE_STRIDE, FrontEnd, FrontEndConfig, Heads};

/// A ground-truth object of a training frame: its box in the frame's pixels and the index
/// of its type phrase in the text table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    /// The box.
    pub bbox: BBox,
    /// Row of the type phrase in the text-embedding table.
    pub type_index: usize,
}

/// A box-regression sample: a fine cell, the distances from its centre to the object's
/// left, top, right and bottom sides in fine cells, and its weight (an object's samples
/// weigh 1 together).
pub type BoxSample = (usize, [f32; 4], f32);

/// One frame's targets on the grids.
#[derive(Clone, Debug, PartialEq)]
pub struct GridTargets {
    /// The Gaussian heatmap on the fine grid, row-major, exactly 1 at each object's centre
    /// cell.
    pub heat: Vec<f32>,
    /// Box samples on the fine grid.
    pub boxes: Vec<BoxSample>,
    /// Embedding samples: (coarse cell under the object's centre, type row).
    pub embeds: Vec<(usize, usize)>,
    /// Objects with box samples (the box loss's denominator).
    pub objects: usize,
    /// Positive (centre) cells of the heatmap (the focal loss's denominator).
    pub centres: usize,
    /// True log-depth on the coarse grid, row-major, when the frame has depth (the depth
    /// head's target).
    pub depth: Option<Vec<f32>>,
}

/// Gaussian values below this are outside an object's box-sample region (about the central
/// half of its box: TTFNet's β ≈ 0.54).
const REGION: f32 = 0.3;

impl GridTargets {
    /// The targets of the left–right mirror image (for flip augmentation): exact, since the
    /// grids are symmetric.
    pub fn mirrored(&self, cfg: &FrontEndConfig) -> GridTargets {
        let (gf, gc) = (cfg.fine_grid(), cfg.coarse_grid());
        let flip = |cell: usize, g: usize| (cell / g) * g + (g - 1 - cell % g);
        let mut heat = vec![0f32; self.heat.len()];
        for (i, &v) in self.heat.iter().enumerate() {
            heat[flip(i, gf)] = v;
        }
        GridTargets {
            heat,
            boxes: self
                .boxes
                .iter()
                .map(|&(c, [l, t, r, b], w)| (flip(c, gf), [r, t, l, b], w))
                .collect(),
            embeds: self.embeds.iter().map(|&(c, t)| (flip(c, gc), t)).collect(),
            objects: self.objects,
            centres: self.centres,
            depth: self.depth.as_ref().map(|d| {
                let mut m = d.clone();
                for row in m.chunks_mut(gc) {
                    row.reverse();
                }
                m
            }),
        }
    }
}

/// The targets of a frame of `image_w` × `image_h` pixels on the `cfg` grids. Each object
/// spreads an elliptic Gaussian on the fine grid (σ a sixth of its size, at least half a
/// cell); its box samples are the cells inside its box where that Gaussian is at least
/// 0.3 (always its centre cell), weighted by the Gaussian. Where objects share a cell, the
/// smaller one keeps it, for box samples and for the embedding's coarse cell alike (small
/// objects are the fragile ones).
pub fn grid_targets(
    cfg: &FrontEndConfig,
    image_w: f32,
    image_h: f32,
    objects: &[Target],
) -> GridTargets {
    let g = cfg.fine_grid();
    let gc = cfg.coarse_grid();
    let (sx, sy) = (
        cfg.input as f32 / image_w / FINE_STRIDE as f32,
        cfg.input as f32 / image_h / FINE_STRIDE as f32,
    );
    // Fine cells a coarse cell is wide (the embedding's cell under an object's centre).
    let fine_per_coarse = (COARSE_STRIDE / FINE_STRIDE) as f32;
    let mut heat = vec![0f32; g * g];
    let mut order: Vec<&Target> = objects
        .iter()
        .filter(|t| t.bbox.width() > 0.0 && t.bbox.height() > 0.0)
        .collect();
    order.sort_by(|a, b| b.bbox.area().total_cmp(&a.bbox.area()));
    // Fine cell → (object, distances, Gaussian); coarse cell → type. Smaller objects come
    // later and overwrite.
    let mut owner: BTreeMap<usize, (usize, [f32; 4], f32)> = BTreeMap::new();
    let mut embeds: BTreeMap<usize, usize> = BTreeMap::new();
    let mut centres = std::collections::BTreeSet::new();
    for (o, t) in order.iter().enumerate() {
        let (x0, y0, x1, y1) = (
            t.bbox.x0 * sx,
            t.bbox.y0 * sy,
            t.bbox.x1 * sx,
            t.bbox.y1 * sy,
        );
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let (c, r) = (
            (cx.floor().max(0.0) as usize).min(g - 1),
            (cy.floor().max(0.0) as usize).min(g - 1),
        );
        let (sgx, sgy) = (((x1 - x0) / 6.0).max(0.5), ((y1 - y0) / 6.0).max(0.5));
        for rr in 0..g {
            for cc in 0..g {
                let (dx, dy) = (cc as f32 - c as f32, rr as f32 - r as f32);
                let v = (-(dx * dx) / (2.0 * sgx * sgx) - (dy * dy) / (2.0 * sgy * sgy)).exp();
                let i = rr * g + cc;
                heat[i] = heat[i].max(v);
                let (px, py) = (cc as f32 + 0.5, rr as f32 + 0.5);
                let inside = px > x0 && px < x1 && py > y0 && py < y1;
                if (rr, cc) == (r, c) || (inside && v >= REGION) {
                    // The centre cell of a box thinner than a cell: distances of at least
                    // a tenth of a cell, so the GIoU stays defined.
                    let d = [px - x0, py - y0, x1 - px, y1 - py].map(|d| d.max(0.1));
                    owner.insert(i, (o, d, v));
                }
            }
        }
        centres.insert(r * g + c);
        let (ccx, ccy) = (
            ((cx / fine_per_coarse).floor().max(0.0) as usize).min(gc - 1),
            ((cy / fine_per_coarse).floor().max(0.0) as usize).min(gc - 1),
        );
        embeds.insert(ccy * gc + ccx, t.type_index);
    }
    let mut total = vec![0f32; order.len()];
    for &(o, _, v) in owner.values() {
        total[o] += v;
    }
    GridTargets {
        heat,
        boxes: owner
            .into_iter()
            .map(|(cell, (o, d, v))| (cell, d, v / total[o]))
            .collect(),
        embeds: embeds.into_iter().collect(),
        objects: total.iter().filter(|&&t| t > 0.0).count(),
        centres: centres.len(),
        depth: None,
    }
}

/// The parts of the loss of a batch.
#[derive(Clone, Debug)]
pub struct Losses {
    /// The weighted sum, for backward.
    pub total: Tensor,
    /// Focal heatmap loss.
    pub heat: f32,
    /// GIoU box loss (1 − GIoU, weighted mean over objects).
    pub boxes: f32,
    /// Symmetric InfoNCE of embeddings against type phrases.
    pub embedding: f32,
    /// Mean absolute log-depth error of the depth head over the cells of the frames with
    /// depth (0 without the head or without depth).
    pub depth: f32,
}

/// Weights and the InfoNCE temperature.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossWeights {
    /// GIoU weight (TTFNet: 5).
    pub boxes: f64,
    /// Embedding loss weight.
    pub embedding: f64,
    /// Depth loss weight.
    pub depth: f64,
    /// InfoNCE temperature.
    pub temperature: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            boxes: 5.0,
            embedding: 1.0,
            depth: 1.0,
            temperature: 0.07,
        }
    }
}

/// 1 − GIoU of boxes given as distances from a common point to their sides, (n, 4) each.
pub fn giou_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let col = |t: &Tensor, i: usize| t.narrow(1, i, 1);
    let (pl, pt, pr, pb) = (col(pred, 0)?, col(pred, 1)?, col(pred, 2)?, col(pred, 3)?);
    let (gl, gt, gr, gb) = (
        col(target, 0)?,
        col(target, 1)?,
        col(target, 2)?,
        col(target, 3)?,
    );
    let area_p = ((&pl + &pr)? * (&pt + &pb)?)?;
    let area_g = ((&gl + &gr)? * (&gt + &gb)?)?;
    let iw = (pl.minimum(&gl)? + pr.minimum(&gr)?)?;
    let ih = (pt.minimum(&gt)? + pb.minimum(&gb)?)?;
    let inter = (iw * ih)?;
    let union = ((area_p + area_g)? - &inter)?;
    let iou = (inter / &union)?;
    let cw = (pl.maximum(&gl)? + pr.maximum(&gr)?)?;
    let ch = (pt.maximum(&gt)? + pb.maximum(&gb)?)?;
    let hull = (cw * ch)?;
    let giou = (iou - ((&hull - union)? / hull)?)?;
    Ok((giou.neg()? + 1.0)?.squeeze(1)?)
}

fn log_softmax(x: &Tensor) -> Result<Tensor> {
    // Plain ops (candle's fused softmax has no gradient, CANDLE-NOTES trap 1).
    let m = x.max_keepdim(D::Minus1)?.detach();
    let shifted = x.broadcast_sub(&m)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    Ok(shifted.broadcast_sub(&lse)?)
}

/// The loss of `fe`'s `heads` against `targets` (one per frame of the batch); `phrases` is the
/// (types, dim) table of L2-normalised text embeddings.
pub fn losses(
    fe: &FrontEnd,
    heads: &Heads,
    targets: &[GridTargets],
    phrases: &Tensor,
    w: &LossWeights,
) -> Result<Losses> {
    let dev: &Device = heads.heat_logits.device();
    let (n, _, gh, gw) = heads.heat_logits.dims4()?;
    let cells = gh * gw;
    // Focal loss (α = 2, β = 4) over every cell.
    let y: Vec<f32> = targets
        .iter()
        .flat_map(|t| t.heat.iter().copied())
        .collect();
    let y = Tensor::from_vec(y, (n, 1, gh, gw), dev)?;
    let pos = y.ge(1.0 - 1e-6)?.to_dtype(DType::F32)?;
    let neg = (pos.ones_like()? - &pos)?;
    let p = ((heads.heat_logits.neg()?.exp()? + 1.0)?.recip()?).clamp(1e-4, 1.0 - 1e-4)?;
    let one_p = (p.ones_like()? - &p)?;
    let pos_term = (one_p.sqr()? * p.log()?)?.mul(&pos)?;
    let neg_w = (y.ones_like()? - &y)?.powf(4.0)?;
    let neg_term = ((p.sqr()? * one_p.log()?)? * neg_w)?.mul(&neg)?;
    let n_pos: usize = targets.iter().map(|t| t.centres).sum();
    let heat = ((pos_term + neg_term)?.sum_all()?.neg()? / n_pos.max(1) as f64)?;
    let mut total = heat.clone();
    // (n, c, h, w) → (n·h·w, c) rows, then the rows at `idx`.
    let rows = |t: &Tensor, idx: &Tensor| -> Result<Tensor> {
        let (_, c, h, w) = t.dims4()?;
        Ok(t.permute((0, 2, 3, 1))?
            .reshape((n * h * w, c))?
            .index_select(idx, 0)?)
    };
    // GIoU at every box sample, each object's samples weighing 1 together.
    let n_obj: usize = targets.iter().map(|t| t.objects).sum();
    let mut boxes_v = 0f32;
    if n_obj > 0 {
        let (mut idx, mut dist, mut wt) = (Vec::new(), Vec::new(), Vec::new());
        for (b, t) in targets.iter().enumerate() {
            for &(cell, d, v) in &t.boxes {
                idx.push((b * cells + cell) as u32);
                dist.extend(d);
                wt.push(v);
            }
        }
        let m = idx.len();
        let idx = Tensor::from_vec(idx, m, dev)?;
        let l = giou_loss(
            &rows(&heads.ltrb, &idx)?,
            &Tensor::from_vec(dist, (m, 4), dev)?,
        )?;
        let boxes = ((l * Tensor::from_vec(wt, m, dev)?)?.sum_all()? / n_obj as f64)?;
        boxes_v = boxes.to_scalar()?;
        total = (total + (boxes * w.boxes)?)?;
    }
    let n_emb: usize = targets.iter().map(|t| t.embeds.len()).sum();
    let mut emb_v = 0f32;
    if n_emb > 0 {
        let (_, _, ch, cw) = heads.coarse.dims4()?;
        let (mut idx, mut types) = (Vec::with_capacity(n_emb), Vec::with_capacity(n_emb));
        for (b, t) in targets.iter().enumerate() {
            for &(cell, ty) in &t.embeds {
                idx.push((b * ch * cw + cell) as u32);
                types.push(ty as u32);
            }
        }
        let e = fe.embed_rows(heads, &Tensor::from_vec(idx, n_emb, dev)?)?;
        let e = e.broadcast_div(&(e.sqr()?.sum_keepdim(1)?.sqrt()? + 1e-6)?)?;
        let types_t = Tensor::from_vec(types.clone(), n_emb, dev)?;
        // Object → type over the whole table.
        let logits = (e.matmul(&phrases.t()?)? / w.temperature)?;
        let lp = log_softmax(&logits)?;
        let to_type = lp.gather(&types_t.unsqueeze(1)?, 1)?.mean_all()?.neg()?;
        // Type → object over the batch's objects: the other objects of the same type are
        // masked out, so each object is its phrase's one positive.
        let mut mask = vec![0f32; n_emb * n_emb];
        for i in 0..n_emb {
            for j in 0..n_emb {
                if i != j && types[i] == types[j] {
                    mask[i * n_emb + j] = -1e9;
                }
            }
        }
        let rev = (phrases.index_select(&types_t, 0)?.matmul(&e.t()?)? / w.temperature)?
            .broadcast_add(&Tensor::from_vec(mask, (n_emb, n_emb), dev)?)?;
        let diag = Tensor::arange(0u32, n_emb as u32, dev)?.unsqueeze(1)?;
        let to_object = log_softmax(&rev)?.gather(&diag, 1)?.mean_all()?.neg()?;
        let emb = ((to_type + to_object)? * 0.5)?;
        emb_v = emb.to_scalar()?;
        total = (total + (emb * w.embedding)?)?;
    }
    // Depth: the mean over cells of a smooth |predicted − true| log-depth (sqrt(d² + ε²),
    // whose gradient is defined at 0), over the frames that have depth.
    let mut depth_v = 0f32;
    if let Some(d) = &heads.depth {
        let (_, _, dh, dw) = d.dims4()?;
        let (mut idx, mut truth) = (Vec::new(), Vec::new());
        for (b, t) in targets.iter().enumerate() {
            if let Some(v) = &t.depth {
                idx.push(b as u32);
                truth.extend_from_slice(v);
            }
        }
        if !idx.is_empty() {
            let m = idx.len();
            let pred = d
                .reshape((n, dh * dw))?
                .index_select(&Tensor::from_vec(idx, m, dev)?, 0)?;
            let diff = (pred - Tensor::from_vec(truth, (m, dh * dw), dev)?)?;
            let l = ((diff.sqr()? + 1e-4)?.sqrt()? - 1e-2)?.mean_all()?;
            depth_v = l.to_scalar()?;
            total = (total + (l * w.depth)?)?;
        }
    }
    Ok(Losses {
        heat: heat.to_scalar()?,
        total,
        boxes: boxes_v,
        embedding: emb_v,
        depth: depth_v,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn cfg() -> FrontEndConfig {
        FrontEndConfig::tiny()
    }

    #[test]
    fn targets_peak_at_centres_and_sample_the_central_region() {
        // A 64 × 64 frame on the tiny config: input 32, an 8 × 8 fine grid (8 frame
        // pixels a cell) and a 4 × 4 coarse grid.
        let t = grid_targets(
            &cfg(),
            64.0,
            64.0,
            &[Target {
                bbox: BBox::new(16.0, 16.0, 48.0, 40.0),
                type_index: 3,
            }],
        );
        // Box (2, 2)–(6, 5) in fine cells, centre (4, 3.5): cell (row 3, column 4).
        assert_eq!(t.heat[3 * 8 + 4], 1.0);
        assert!(t.heat.iter().enumerate().all(|(i, &v)| i == 28 || v < 1.0));
        assert_eq!((t.objects, t.centres), (1, 1));
        let centre = t.boxes.iter().find(|b| b.0 == 28).unwrap();
        // From (4.5, 3.5): 2.5 left, 1.5 up, 1.5 right, 1.5 down.
        assert_eq!(centre.1, [2.5, 1.5, 1.5, 1.5]);
        // Several samples, all inside the box, weighing 1 together, the centre most.
        assert!(t.boxes.len() > 1);
        let sum: f32 = t.boxes.iter().map(|b| b.2).sum();
        assert!((sum - 1.0).abs() < 1e-5);
        assert!(t.boxes.iter().all(|b| b.2 <= centre.2));
        assert!(t.boxes.iter().all(|b| b.1.iter().all(|&d| d > 0.0)));
        // The embedding sits on the coarse cell under the centre: (row 1, column 2).
        assert_eq!(t.embeds, vec![(6, 3)]);
        // Two objects on one cell: the smaller keeps the embedding cell and its samples.
        let t = grid_targets(
            &cfg(),
            64.0,
            64.0,
            &[
                Target {
                    bbox: BBox::new(0.0, 0.0, 64.0, 64.0),
                    type_index: 1,
                },
                Target {
                    bbox: BBox::new(30.0, 30.0, 34.0, 34.0),
                    type_index: 2,
                },
            ],
        );
        assert_eq!(t.embeds, vec![(2 * 4 + 2, 2)]);
        assert_eq!(t.objects, 2);
        let small = t.boxes.iter().find(|b| b.0 == 4 * 8 + 4).unwrap();
        assert_eq!(small.2, 1.0);
    }

    #[test]
    fn mirrored_targets_are_the_targets_of_the_mirrored_frame() {
        let objects = [
            Target {
                bbox: BBox::new(4.0, 10.0, 30.0, 50.0),
                type_index: 0,
            },
            Target {
                bbox: BBox::new(40.0, 8.0, 60.0, 20.0),
                type_index: 1,
            },
        ];
        let mirror: Vec<Target> = objects
            .iter()
            .map(|t| Target {
                bbox: BBox::new(64.0 - t.bbox.x1, t.bbox.y0, 64.0 - t.bbox.x0, t.bbox.y1),
                ..*t
            })
            .collect();
        let a = grid_targets(&cfg(), 64.0, 64.0, &objects).mirrored(&cfg());
        let b = grid_targets(&cfg(), 64.0, 64.0, &mirror);
        assert_eq!(a.heat, b.heat);
        assert_eq!(a.embeds, b.embeds);
        let mut ab = a.boxes.clone();
        ab.sort_by_key(|x| x.0);
        assert_eq!(ab.len(), b.boxes.len());
        for (x, y) in ab.iter().zip(&b.boxes) {
            assert_eq!(x.0, y.0);
            for (p, q) in x.1.iter().zip(&y.1) {
                assert!((p - q).abs() < 1e-5);
            }
            assert!((x.2 - y.2).abs() < 1e-5);
        }
        // Depth mirrors with the frame: the tiny config's coarse grid is 4 × 4.
        let mut d = grid_targets(&cfg(), 64.0, 64.0, &objects);
        d.depth = Some((0..16).map(|i| i as f32).collect());
        let m = d.mirrored(&cfg()).depth.unwrap();
        assert_eq!(&m[..4], &[3.0, 2.0, 1.0, 0.0]);
        assert_eq!(d.mirrored(&cfg()).mirrored(&cfg()), d);
    }

    #[test]
    fn giou_is_zero_for_equal_boxes_and_grows_apart() {
        let dev = Device::Cpu;
        let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), (v.len() / 4, 4), &dev).unwrap();
        let g = t(&[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
        // Equal boxes; one half as wide (IoU 0.5, the hull is the union); one a cell wider
        // to the right (3 × 2 against 2 × 2: IoU 4/6, the hull is the union).
        let p = t(&[1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 1.0]);
        let l: Vec<f32> = giou_loss(&p, &g).unwrap().to_vec1().unwrap();
        assert!(l[0].abs() < 1e-6);
        assert!((l[1] - 0.5).abs() < 1e-6);
        assert!((l[2] - (1.0 - 4.0 / 6.0)).abs() < 1e-6);
    }
}
