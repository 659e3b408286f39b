//! Coarse depth: what the front end learns to see of free space. A navigating agent must
//! know whether the way ahead is open, and an object detector's features do not say it (the
//! policy of the previous release walked into walls in 93% of its MoveAheads). So the
//! front end also predicts, from RGB alone, the log-depth of each cell of its stride-8 grid,
//! trained against the renderer's depth, and a 4 × 4 pooling of that prediction joins the
//! global feature. Depth is a training target only: at test time the agent reads RGB.

use ddn_metrics::BBox;
use serde::{Deserialize, Serialize};

use crate::error::{GroundingError, Result};

/// Depths are clamped to this range (metres) before the logarithm; "nothing drawn"
/// (infinite) counts as the far end.
pub const DEPTH_RANGE: (f32, f32) = (0.1, 10.0);

/// Cells a side of the pooled depth the global feature carries.
pub const DEPTH_POOL: usize = 4;

/// Mean log-depth (natural log of metres) over the cells of a square grid laid over an
/// image, row-major.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthGrid {
    /// Cells a side.
    pub side: usize,
    /// `side²` mean log-depths, row-major.
    pub log_depth: Vec<f32>,
}

fn log_clamped(d: f32) -> f32 {
    let (lo, hi) = DEPTH_RANGE;
    if d.is_nan() { hi } else { d.clamp(lo, hi) }.ln()
}

impl DepthGrid {
    /// The grid of a `width` × `height` depth image in metres (row-major): each cell the
    /// mean log-depth of the pixels whose centres fall in it. A depth image of the wrong
    /// size, an empty one or a grid bigger than the image is an error naming the sizes.
    pub fn from_depth(depth: &[f32], width: usize, height: usize, side: usize) -> Result<Self> {
        if width == 0 || height == 0 || depth.len() != width * height {
            return Err(GroundingError::Image(format!(
                "a depth image of {} values for {width} × {height} pixels",
                depth.len()
            )));
        }
        if side == 0 || side > width.min(height) {
            return Err(GroundingError::Image(format!(
                "a {side} × {side} depth grid over a {width} × {height} image; the grid needs 1 to {} cells a side",
                width.min(height)
            )));
        }
        let mut sum = vec![0f64; side * side];
        let mut count = vec![0u32; side * side];
        for y in 0..height {
            let r = (y * side) / height;
            for x in 0..width {
                let c = (x * side) / width;
                sum[r * side + c] += f64::from(log_clamped(depth[y * width + x]));
                count[r * side + c] += 1;
            }
        }
        Ok(DepthGrid {
            side,
            log_depth: sum
                .iter()
                .zip(&count)
                .map(|(&s, &n)| (s / f64::from(n.max(1))) as f32)
                .collect(),
        })
    }

    /// The same depth on a grid of `side` cells a side, which must divide this grid's side
    /// (each new cell the mean of the cells it covers).
    pub fn pooled(&self, side: usize) -> Result<DepthGrid> {
        if side == 0 || !self.side.is_multiple_of(side) {
            return Err(GroundingError::Image(format!(
                "a {}-cell depth grid cannot be pooled to {side} cells a side (it must divide {})",
                self.side, self.side
            )));
        }
        let f = self.side / side;
        let mut out = vec![0f32; side * side];
        for r in 0..self.side {
            for c in 0..self.side {
                out[(r / f) * side + c / f] += self.log_depth[r * self.side + c];
            }
        }
        let n = (f * f) as f32;
        Ok(DepthGrid {
            side,
            log_depth: out.into_iter().map(|v| v / n).collect(),
        })
    }

    /// The grid of the left–right mirror image.
    pub fn mirrored(&self) -> DepthGrid {
        let s = self.side;
        let mut log_depth = self.log_depth.clone();
        for row in log_depth.chunks_mut(s.max(1)) {
            row.reverse();
        }
        DepthGrid { side: s, log_depth }
    }
}

/// The cell, along one axis of `extent` pixels cut into `side` cells, that holds the
/// coordinate `v` (clamped to the grid).
pub(crate) fn grid_cell(v: f32, extent: f32, side: usize) -> usize {
    ((v / extent * side as f32).floor().max(0.0) as usize).min(side - 1)
}

/// The log-depth of what `bbox` (pixels of a `width` × `height` frame that `grid` covers)
/// holds: the median of the cells whose centres fall in the box's central half (half its
/// width and half its height, so the background around an object's outline counts little),
/// or, for a box too small to hold a cell centre there, the cell under its centre. This is
/// how far the policy sees each proposal: whether a satisfying object is within the 1.5 m
/// of a success is a fact about its distance, which the box alone says poorly.
pub fn box_log_depth(grid: &DepthGrid, bbox: BBox, width: u32, height: u32) -> f32 {
    let side = grid.side.max(1);
    let (w, h) = (width.max(1) as f32, height.max(1) as f32);
    let (qw, qh) = ((bbox.x1 - bbox.x0) / 4.0, (bbox.y1 - bbox.y0) / 4.0);
    let (x0, x1, y0, y1) = (bbox.x0 + qw, bbox.x1 - qw, bbox.y0 + qh, bbox.y1 - qh);
    let centre = |i: usize, extent: f32| (i as f32 + 0.5) / side as f32 * extent;
    let mut cells: Vec<f32> = Vec::new();
    for r in 0..side {
        let cy = centre(r, h);
        if cy < y0 || cy > y1 {
            continue;
        }
        for c in 0..side {
            let cx = centre(c, w);
            if cx >= x0 && cx <= x1 {
                cells.push(grid.log_depth[r * side + c]);
            }
        }
    }
    if cells.is_empty() {
        let (r, c) = (
            grid_cell((y0 + y1) / 2.0, h, side),
            grid_cell((x0 + x1) / 2.0, w, side),
        );
        return grid.log_depth.get(r * side + c).copied().unwrap_or(0.0);
    }
    cells.sort_by(f32::total_cmp);
    let m = cells.len() / 2;
    if cells.len() % 2 == 1 {
        cells[m]
    } else {
        (cells[m - 1] + cells[m]) / 2.0
    }
}

/// How well predicted grids match true ones: the mean absolute error of log-depth, and the
/// share of cells within a factor 1.25 of the truth (the δ < 1.25 accuracy of monocular
/// depth estimation, Eigen et al. 2014).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DepthScores {
    /// Cells scored.
    pub cells: usize,
    /// Mean |predicted − true| log-depth.
    pub log_l1: f32,
    /// Share of cells with max(p/t, t/p) < 1.25.
    pub delta1: f32,
}

/// [`DepthScores`] of `predicted` against `truth`, grid by grid (same sides).
pub fn depth_scores(predicted: &[DepthGrid], truth: &[DepthGrid]) -> Result<DepthScores> {
    if predicted.len() != truth.len() {
        return Err(GroundingError::Image(format!(
            "{} predicted depth grids for {} true ones",
            predicted.len(),
            truth.len()
        )));
    }
    let (mut cells, mut l1, mut ok) = (0usize, 0f64, 0usize);
    for (p, t) in predicted.iter().zip(truth) {
        if p.side != t.side {
            return Err(GroundingError::Image(format!(
                "a predicted depth grid of {} cells a side against a true one of {}",
                p.side, t.side
            )));
        }
        for (&a, &b) in p.log_depth.iter().zip(&t.log_depth) {
            let d = (a - b).abs();
            l1 += f64::from(d);
            ok += usize::from(d < 1.25f32.ln());
            cells += 1;
        }
    }
    Ok(DepthScores {
        cells,
        log_l1: (l1 / cells.max(1) as f64) as f32,
        delta1: ok as f32 / cells.max(1) as f32,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn grids_average_log_depth_and_pool_and_mirror() {
        // 4 × 2 pixels: left half 1 m, right half e m, one pixel infinite (10 m).
        let e = std::f32::consts::E;
        let d = [1.0, 1.0, e, f32::INFINITY, 1.0, 1.0, e, e];
        let g = DepthGrid::from_depth(&d, 4, 2, 2).unwrap();
        assert_eq!(g.side, 2);
        assert!(g.log_depth[0].abs() < 1e-6 && g.log_depth[2].abs() < 1e-6);
        assert!((g.log_depth[1] - (1.0 + 10f32.ln()) / 2.0).abs() < 1e-5);
        assert!((g.log_depth[3] - 1.0).abs() < 1e-6);
        let m = g.mirrored();
        assert_eq!(m.log_depth[0], g.log_depth[1]);
        assert_eq!(m.mirrored(), g);
        let p = g.pooled(1).unwrap();
        let mean = g.log_depth.iter().sum::<f32>() / 4.0;
        assert!((p.log_depth[0] - mean).abs() < 1e-6);
        // Near depths clamp at 0.1 m.
        let near = DepthGrid::from_depth(&[0.0; 4], 2, 2, 1).unwrap();
        assert!((near.log_depth[0] - 0.1f32.ln()).abs() < 1e-6);
    }

    #[test]
    fn a_box_reads_the_median_of_its_central_cells() {
        // A 4 × 4 grid over 40 × 40 pixels: log-depth r·4 + c.
        let grid = DepthGrid {
            side: 4,
            log_depth: (0..16).map(|v| v as f32).collect(),
        };
        // The whole frame: its central half holds the cells of centres 15 and 25 px, i.e.
        // rows and columns 1 and 2: values 5, 6, 9, 10, median 7.5.
        let all = box_log_depth(&grid, BBox::new(0.0, 0.0, 40.0, 40.0), 40, 40);
        assert!((all - 7.5).abs() < 1e-6, "{all}");
        // A box over the last column: central half x 32.5..37.5, y 10..30: the cells
        // (1, 3) and (2, 3), values 7 and 11.
        let col = box_log_depth(&grid, BBox::new(30.0, 0.0, 40.0, 40.0), 40, 40);
        assert!((col - 9.0).abs() < 1e-6, "{col}");
        // Too small for a cell centre: the cell under its centre (row 2, column 1).
        let tiny = box_log_depth(&grid, BBox::new(11.0, 21.0, 13.0, 23.0), 40, 40);
        assert_eq!(tiny, 9.0);
        // Frames of another size than the grid's cells scale with it.
        let wide = box_log_depth(&grid, BBox::new(22.0, 21.0, 26.0, 23.0), 80, 40);
        assert_eq!(wide, 9.0);
    }

    #[test]
    fn bad_sizes_are_named() {
        let err = DepthGrid::from_depth(&[1.0; 3], 2, 2, 1).unwrap_err();
        assert!(err.to_string().contains("3 values for 2 × 2"), "{err}");
        let err = DepthGrid::from_depth(&[1.0; 4], 2, 2, 3).unwrap_err();
        assert!(err.to_string().contains("1 to 2 cells"), "{err}");
        let g = DepthGrid::from_depth(&[1.0; 36], 6, 6, 6).unwrap();
        assert!(
            g.pooled(4)
                .unwrap_err()
                .to_string()
                .contains("must divide 6")
        );
    }

    #[test]
    fn scores_count_cells_within_a_quarter() {
        let t = DepthGrid {
            side: 1,
            log_depth: vec![0.0],
        };
        let near = DepthGrid {
            side: 1,
            log_depth: vec![0.1],
        };
        let far = DepthGrid {
            side: 1,
            log_depth: vec![-1.0],
        };
        let s = depth_scores(&[near, far], &[t.clone(), t.clone()]).unwrap();
        assert_eq!(s.cells, 2);
        assert!((s.log_l1 - 0.55).abs() < 1e-6);
        assert_eq!(s.delta1, 0.5);
        assert!(depth_scores(&[], &[t]).is_err());
    }
}
