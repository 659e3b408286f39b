//! From dense head outputs to boxes: peak decoding (CenterNet, Zhou et al. 2019, "Objects
//! as Points", §3, with TTFNet's distance-to-sides boxes, Liu et al. 2020) and
//! class-agnostic non-maximum suppression.
//!
//! A head predicts, on a grid of cells `stride` pixels apart, an objectness heatmap (one
//! probability per cell: is an object's centre here?) and, at every cell, the distances
//! from the cell's centre to the left, top, right and bottom sides of the object's box. An
//! object is a local maximum of the heatmap; its box is read at that cell.

use ddn_metrics::BBox;

/// Dense head outputs on an `h` × `w` grid of cells, `stride` input pixels apart.
#[derive(Clone, Copy, Debug)]
pub struct HeadMaps<'a> {
    /// Grid width in cells.
    pub w: usize,
    /// Grid height in cells.
    pub h: usize,
    /// Input pixels per cell.
    pub stride: f32,
    /// Objectness probabilities, row-major, `h · w`.
    pub heat: &'a [f32],
    /// Distances from each cell's centre (`(column + 0.5) · stride`, likewise for rows) to
    /// the box's left, top, right and bottom sides, in input pixels: four planes of `h · w`.
    pub ltrb: &'a [f32],
}

/// A decoded peak: its box, its score and its cell (row-major index into the grid).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Peak {
    /// The box in input pixels, clipped to `[0, image)`.
    pub bbox: BBox,
    /// The heatmap probability at the peak.
    pub score: f32,
    /// The peak's cell, `row · w + column`.
    pub cell: usize,
}

/// The `k` highest local maxima of the heatmap with a score of at least `min_score`, as
/// boxes in an image of `image_w` × `image_h` pixels, best first. A cell is a local maximum
/// when no neighbour in its 3 × 3 window scores higher (CenterNet's max-pool test); on a
/// plateau of equal scores only the first cell in raster order counts, so one object never
/// yields two peaks. Inputs of the wrong length give no peaks.
///
/// With `vote = Some(v)`, a peak's box is the heat-weighted mean of the boxes read at the
/// cells of its 3 × 3 window whose heat is at least `v` times the peak's (the peak
/// included): neighbouring cells see the object from a little aside, and their mean is
/// steadier than one cell's guess. `None` reads the peak's cell alone.
pub fn decode_peaks(
    maps: &HeadMaps<'_>,
    k: usize,
    min_score: f32,
    vote: Option<f32>,
    image_w: f32,
    image_h: f32,
) -> Vec<Peak> {
    let n = maps.w * maps.h;
    if maps.heat.len() != n || maps.ltrb.len() != 4 * n {
        return Vec::new();
    }
    let mut peaks: Vec<(f32, usize)> = Vec::new();
    for r in 0..maps.h {
        for c in 0..maps.w {
            let i = r * maps.w + c;
            let s = maps.heat[i];
            if s.is_nan() || s < min_score {
                continue;
            }
            let mut is_peak = true;
            'window: for rr in r.saturating_sub(1)..=(r + 1).min(maps.h - 1) {
                for cc in c.saturating_sub(1)..=(c + 1).min(maps.w - 1) {
                    let j = rr * maps.w + cc;
                    if j == i {
                        continue;
                    }
                    let t = maps.heat[j];
                    // Earlier cells win ties, later ones must be strictly lower.
                    if t > s || (t == s && j < i) {
                        is_peak = false;
                        break 'window;
                    }
                }
            }
            if is_peak {
                peaks.push((s, i));
            }
        }
    }
    peaks.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    peaks.truncate(k);
    peaks
        .into_iter()
        .map(|(score, i)| {
            let (r, c) = (i / maps.w, i % maps.w);
            // The box read at cell j: its centre minus and plus the distances.
            let read = |j: usize| -> [f32; 4] {
                let cx = ((j % maps.w) as f32 + 0.5) * maps.stride;
                let cy = ((j / maps.w) as f32 + 0.5) * maps.stride;
                let d = |plane: usize| maps.ltrb[plane * n + j].max(0.0);
                [cx - d(0), cy - d(1), cx + d(2), cy + d(3)]
            };
            let b = match vote {
                None => read(i),
                Some(v) => {
                    let (mut acc, mut weight) = ([0f32; 4], 0f32);
                    for rr in r.saturating_sub(1)..=(r + 1).min(maps.h - 1) {
                        for cc in c.saturating_sub(1)..=(c + 1).min(maps.w - 1) {
                            let j = rr * maps.w + cc;
                            let h = maps.heat[j];
                            if j == i || h >= v * score {
                                for (a, x) in acc.iter_mut().zip(read(j)) {
                                    *a += h * x;
                                }
                                weight += h;
                            }
                        }
                    }
                    if weight > 0.0 {
                        acc.map(|a| a / weight)
                    } else {
                        read(i)
                    }
                }
            };
            let bbox = BBox::new(
                b[0].clamp(0.0, image_w),
                b[1].clamp(0.0, image_h),
                b[2].clamp(0.0, image_w),
                b[3].clamp(0.0, image_h),
            );
            Peak {
                bbox,
                score,
                cell: i,
            }
        })
        .collect()
}

/// Greedy class-agnostic non-maximum suppression: visits boxes by descending score (ties
/// by index) and keeps each one whose IoU with every kept box is at most `iou`. Returns
/// the indices kept, best first.
pub fn nms(boxes: &[BBox], scores: &[f32], iou: f32) -> Vec<usize> {
    let mut order: Vec<usize> = (0..boxes.len().min(scores.len())).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut kept: Vec<usize> = Vec::new();
    for i in order {
        if kept.iter().all(|&j| boxes[i].iou(&boxes[j]) <= iou) {
            kept.push(i);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6 × 8 grid at stride 4 with two hand-made blobs and a plateau.
    fn maps() -> (Vec<f32>, Vec<f32>) {
        let (w, h) = (8, 6);
        let n = w * h;
        let mut heat = vec![0.05f32; n];
        // Blob A peaking at (row 1, col 2) = 0.9, neighbours 0.5.
        for (r, c, v) in [
            (1, 2, 0.9),
            (1, 1, 0.5),
            (1, 3, 0.5),
            (0, 2, 0.5),
            (2, 2, 0.5),
        ] {
            heat[r * w + c] = v;
        }
        // Blob B at (row 4, col 6) = 0.7.
        heat[4 * w + 6] = 0.7;
        heat[4 * w + 5] = 0.3;
        // A plateau of two equal cells at (row 3, cols 0-1): one peak only.
        heat[3 * w] = 0.4;
        heat[3 * w + 1] = 0.4;
        let mut ltrb = vec![0.0f32; 4 * n];
        // A: 3 left, 1 up, 5 right, 2 down of its cell's centre.
        for (plane, v) in [3.0, 1.0, 5.0, 2.0].into_iter().enumerate() {
            ltrb[plane * n + w + 2] = v;
        }
        // B: a huge box, clipped to the image; a negative distance counts as 0.
        for (plane, v) in [100.0, 1.0, 100.0, -4.0].into_iter().enumerate() {
            ltrb[plane * n + 4 * w + 6] = v;
        }
        (heat, ltrb)
    }

    /// The maps on the 8 × 6 grid at stride 4.
    fn grid<'a>(heat: &'a [f32], ltrb: &'a [f32]) -> HeadMaps<'a> {
        HeadMaps {
            w: 8,
            h: 6,
            stride: 4.0,
            heat,
            ltrb,
        }
    }

    #[test]
    fn decodes_hand_made_heatmaps() {
        let (heat, ltrb) = maps();
        let m = grid(&heat, &ltrb);
        let p = decode_peaks(&m, 16, 0.1, None, 32.0, 24.0);
        let cells: Vec<usize> = p.iter().map(|p| p.cell).collect();
        assert_eq!(cells, vec![8 + 2, 4 * 8 + 6, 3 * 8], "{p:?}");
        // A: cell centre ((2 + 0.5) · 4, (1 + 0.5) · 4) = (10, 6).
        assert_eq!(p[0].bbox, BBox::new(7.0, 5.0, 15.0, 8.0));
        assert!((p[0].score - 0.9).abs() < 1e-6);
        // B: centre (26, 18), 100 to each side: clipped to [0, 32]; bottom 0.
        assert_eq!(p[1].bbox, BBox::new(0.0, 17.0, 32.0, 18.0));
        // k and the threshold cut.
        assert_eq!(decode_peaks(&m, 1, 0.1, None, 32.0, 24.0).len(), 1);
        assert_eq!(decode_peaks(&m, 16, 0.8, None, 32.0, 24.0).len(), 1);
        // Wrong lengths: nothing.
        let bad = HeadMaps {
            heat: &heat[1..],
            ..m
        };
        assert!(decode_peaks(&bad, 16, 0.0, None, 32.0, 24.0).is_empty());
        let bad = HeadMaps {
            ltrb: &ltrb[4..],
            ..m
        };
        assert!(decode_peaks(&bad, 16, 0.0, None, 32.0, 24.0).is_empty());
    }

    #[test]
    fn voting_averages_the_boxes_of_hot_neighbours() {
        let (heat, mut ltrb) = maps();
        let n = 48;
        // A's right neighbour (0.5 of 0.9) reads a box 4 pixels further right: (11, 5) to
        // (19, 8) from its centre (14, 6).
        for (plane, v) in [3.0, 1.0, 5.0, 2.0].into_iter().enumerate() {
            ltrb[plane * n + 8 + 3] = v;
        }
        let m = grid(&heat, &ltrb);
        // Votes of cells at >= 0.5 of the peak: A's four 0.5-neighbours count; the others
        // read all-zero distances, i.e. points at their centres.
        let p = decode_peaks(&m, 1, 0.1, Some(0.5), 32.0, 24.0);
        let w = 0.9 + 4.0 * 0.5;
        let x0 = (0.9 * 7.0 + 0.5 * 11.0 + 0.5 * 6.0 + 0.5 * 10.0 + 0.5 * 10.0) / w;
        assert!((p[0].bbox.x0 - x0).abs() < 1e-5, "{:?} vs {x0}", p[0].bbox);
        // A threshold above every neighbour: the peak's own box.
        let alone = decode_peaks(&m, 1, 0.1, Some(0.6), 32.0, 24.0);
        assert_eq!(alone[0].bbox, BBox::new(7.0, 5.0, 15.0, 8.0));
    }

    #[test]
    fn nms_keeps_the_best_of_overlapping_boxes() {
        let boxes = [
            BBox::new(0.0, 0.0, 10.0, 10.0),
            BBox::new(1.0, 1.0, 11.0, 11.0), // IoU 0.68 with the first
            BBox::new(20.0, 20.0, 30.0, 30.0),
            BBox::new(0.0, 0.0, 10.0, 10.0), // a copy of the first, lower score
        ];
        let scores = [0.6, 0.9, 0.5, 0.4];
        assert_eq!(nms(&boxes, &scores, 0.5), vec![1, 2]);
        assert_eq!(nms(&boxes, &scores, 0.7), vec![1, 0, 2]);
        assert!(nms(&[], &[], 0.5).is_empty());
    }
}
