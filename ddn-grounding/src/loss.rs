//! Training targets and losses of the front end: CenterNet's focal loss on a Gaussian
//! heatmap, L1 on box size and centre offset at object centres (Zhou et al. 2019, §3), and
//! a symmetric InfoNCE between the centre embeddings and the frozen text embeddings of the
//! objects' type phrases (CLIP's loss, Radford et al. 2021, with the 109 phrases as one
//! side).

use candle_core::{D, Device, Tensor};
use ddn_metrics::BBox;

use crate::error::Result;
use crate::front_end::{FrontEndConfig, Heads};

/// A ground-truth object of a training frame: its box in the frame's pixels and the index
/// of its type phrase in the text table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    /// The box.
    pub bbox: BBox,
    /// Row of the type phrase in the text-embedding table.
    pub type_index: usize,
}

/// One frame's targets on the grid.
#[derive(Clone, Debug, PartialEq)]
pub struct GridTargets {
    /// The Gaussian heatmap, `h · w`, exactly 1 at each object's centre cell.
    pub heat: Vec<f32>,
    /// Per object kept: (centre cell, width and height in cells, offset x and y in cells,
    /// type row).
    pub centres: Vec<(usize, [f32; 4], usize)>,
}

/// The targets of a frame of `image_w` × `image_h` pixels on the `cfg` grid. Each object
/// spreads an elliptic Gaussian (σ a sixth of its size in cells, at least half a cell);
/// where two objects share a centre cell, the smaller keeps it (small objects are the
/// fragile ones).
pub fn grid_targets(
    cfg: &FrontEndConfig,
    image_w: f32,
    image_h: f32,
    objects: &[Target],
) -> GridTargets {
    let stride = cfg.stride() as f32;
    let g = cfg.input / cfg.stride();
    let (sx, sy) = (
        cfg.input as f32 / image_w / stride,
        cfg.input as f32 / image_h / stride,
    );
    let mut heat = vec![0f32; g * g];
    let mut order: Vec<&Target> = objects.iter().collect();
    order.sort_by(|a, b| b.bbox.area().total_cmp(&a.bbox.area()));
    let mut by_cell: std::collections::BTreeMap<usize, ([f32; 4], usize)> = Default::default();
    for t in order {
        let (cx, cy) = (
            (t.bbox.x0 + t.bbox.x1) / 2.0 * sx,
            (t.bbox.y0 + t.bbox.y1) / 2.0 * sy,
        );
        let (bw, bh) = (t.bbox.width() * sx, t.bbox.height() * sy);
        let (c, r) = (
            (cx.floor() as usize).min(g - 1),
            (cy.floor() as usize).min(g - 1),
        );
        let (sgx, sgy) = ((bw / 6.0).max(0.5), (bh / 6.0).max(0.5));
        for rr in 0..g {
            for cc in 0..g {
                let (dx, dy) = (cc as f32 - c as f32, rr as f32 - r as f32);
                let v = (-(dx * dx) / (2.0 * sgx * sgx) - (dy * dy) / (2.0 * sgy * sgy)).exp();
                let cell = &mut heat[rr * g + cc];
                *cell = cell.max(v);
            }
        }
        by_cell.insert(
            r * g + c,
            ([bw, bh, cx - c as f32, cy - r as f32], t.type_index),
        );
    }
    GridTargets {
        heat,
        centres: by_cell
            .into_iter()
            .map(|(cell, (b, t))| (cell, b, t))
            .collect(),
    }
}

/// The parts of the loss of a batch.
#[derive(Clone, Debug)]
pub struct Losses {
    /// The weighted sum, for backward.
    pub total: Tensor,
    /// Focal heatmap loss.
    pub heat: f32,
    /// L1 box size (cells).
    pub size: f32,
    /// L1 centre offset (cells).
    pub offset: f32,
    /// Symmetric InfoNCE of embeddings against type phrases.
    pub embedding: f32,
}

/// Weights and the InfoNCE temperature.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossWeights {
    /// Size L1 weight (CenterNet: 0.1).
    pub size: f64,
    /// Offset L1 weight (CenterNet: 1).
    pub offset: f64,
    /// Embedding loss weight.
    pub embedding: f64,
    /// InfoNCE temperature.
    pub temperature: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            size: 0.1,
            offset: 1.0,
            embedding: 1.0,
            temperature: 0.07,
        }
    }
}

fn log_softmax(x: &Tensor) -> Result<Tensor> {
    // Plain ops (candle's fused softmax has no gradient, CANDLE-NOTES trap 1).
    let m = x.max_keepdim(D::Minus1)?.detach();
    let shifted = x.broadcast_sub(&m)?;
    let lse = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
    Ok(shifted.broadcast_sub(&lse)?)
}

/// The loss of `heads` against `targets` (one per frame of the batch); `phrases` is the
/// (types, dim) table of L2-normalised text embeddings.
pub fn losses(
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
    let pos = y.ge(1.0 - 1e-6)?.to_dtype(candle_core::DType::F32)?;
    let neg = (pos.ones_like()? - &pos)?;
    let p = ((heads.heat_logits.neg()?.exp()? + 1.0)?.recip()?).clamp(1e-4, 1.0 - 1e-4)?;
    let one_p = (p.ones_like()? - &p)?;
    let pos_term = (one_p.sqr()? * p.log()?)?.mul(&pos)?;
    let neg_w = (y.ones_like()? - &y)?.powf(4.0)?;
    let neg_term = ((p.sqr()? * one_p.log()?)? * neg_w)?.mul(&neg)?;
    let n_pos: usize = targets.iter().map(|t| t.centres.len()).sum();
    let heat = ((pos_term + neg_term)?.sum_all()?.neg()? / n_pos.max(1) as f64)?;
    let mut total = heat.clone();
    let (mut size_v, mut offset_v, mut emb_v) = (0f32, 0f32, 0f32);
    if n_pos > 0 {
        let mut idx = Vec::with_capacity(n_pos);
        let (mut sizes, mut offsets, mut types) = (Vec::new(), Vec::new(), Vec::new());
        for (b, t) in targets.iter().enumerate() {
            for (cell, v, ty) in &t.centres {
                idx.push((b * cells + cell) as u32);
                sizes.extend([v[0], v[1]]);
                offsets.extend([v[2], v[3]]);
                types.push(*ty as u32);
            }
        }
        let idx = Tensor::from_vec(idx, n_pos, dev)?;
        // (n, c, h, w) → (n·h·w, c) rows, then the centre rows.
        let rows = |t: &Tensor| -> Result<Tensor> {
            let c = t.dim(1)?;
            Ok(t.permute((0, 2, 3, 1))?
                .reshape((n * cells, c))?
                .index_select(&idx, 0)?)
        };
        let size = (rows(&heads.size)? - Tensor::from_vec(sizes, (n_pos, 2), dev)?)?
            .abs()?
            .mean_all()?;
        let offset = (rows(&heads.offset)? - Tensor::from_vec(offsets, (n_pos, 2), dev)?)?
            .abs()?
            .mean_all()?;
        let e = rows(&heads.embedding)?;
        let e = e.broadcast_div(&(e.sqr()?.sum_keepdim(1)?.sqrt()? + 1e-6)?)?;
        let types_t = Tensor::from_vec(types.clone(), n_pos, dev)?;
        // Object → type over the whole table.
        let logits = (e.matmul(&phrases.t()?)? / w.temperature)?;
        let lp = log_softmax(&logits)?;
        let to_type = lp.gather(&types_t.unsqueeze(1)?, 1)?.mean_all()?.neg()?;
        // Type → object over the batch's objects: the other objects of the same type are
        // masked out, so each object is its phrase's one positive.
        let mut mask = vec![0f32; n_pos * n_pos];
        for i in 0..n_pos {
            for j in 0..n_pos {
                if i != j && types[i] == types[j] {
                    mask[i * n_pos + j] = -1e9;
                }
            }
        }
        let rev = (phrases.index_select(&types_t, 0)?.matmul(&e.t()?)? / w.temperature)?
            .broadcast_add(&Tensor::from_vec(mask, (n_pos, n_pos), dev)?)?;
        let diag = Tensor::arange(0u32, n_pos as u32, dev)?.unsqueeze(1)?;
        let to_object = log_softmax(&rev)?.gather(&diag, 1)?.mean_all()?.neg()?;
        let emb = ((to_type + to_object)? * 0.5)?;
        size_v = size.to_scalar()?;
        offset_v = offset.to_scalar()?;
        emb_v = emb.to_scalar()?;
        total = (total + (size * w.size)? + (offset * w.offset)? + (emb * w.embedding)?)?;
    }
    Ok(Losses {
        heat: heat.to_scalar()?,
        total,
        size: size_v,
        offset: offset_v,
        embedding: emb_v,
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
    fn targets_peak_at_centres() {
        // A 64 × 64 frame on a 4 × 4 grid (input 32, stride 8): 16 frame pixels a cell.
        let t = grid_targets(
            &cfg(),
            64.0,
            64.0,
            &[Target {
                bbox: BBox::new(16.0, 16.0, 48.0, 40.0),
                type_index: 3,
            }],
        );
        // Centre (32, 28) → cell (2, 1) with offset (0, 0.75); size 2 × 1.5 cells.
        assert_eq!(t.centres, vec![(4 + 2, [2.0, 1.5, 0.0, 0.75], 3)]);
        assert_eq!(t.heat[6], 1.0);
        assert!(t.heat.iter().enumerate().all(|(i, &v)| i == 6 || v < 1.0));
        // Two objects on one cell: the smaller keeps it.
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
        assert_eq!(t.centres.len(), 1);
        assert_eq!(t.centres[0].2, 2);
    }
}
