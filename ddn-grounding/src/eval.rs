//! Scores of a perception front end on labelled frames: box recall and precision among
//! the top k proposals at IoU ≥ 0.5, and how often a matched proposal's embedding is
//! nearest its object's type phrase (top-1, top-5 of the table), by object size.

use ddn_metrics::BBox;
use serde::{Deserialize, Serialize};

use crate::matching::{MatchCounts, assign};
use crate::perception::Percept;

/// A ground-truth object of an evaluation frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundTruth {
    /// Its box.
    pub bbox: BBox,
    /// Its row in the phrase table.
    pub type_index: usize,
    /// Its pixels in the frame.
    pub pixels: u32,
}

/// Scores over the objects of one size bin.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BinScore {
    /// The bin, e.g. `>= 400 px`.
    pub bin: String,
    /// Ground-truth objects in it.
    pub objects: usize,
    /// Share of them with a top-k proposal at IoU ≥ 0.5.
    pub box_recall_at_k: Option<f64>,
    /// Share of matched objects whose proposal embedding is nearest their type phrase.
    pub type_top1: Option<f64>,
    /// The same, within the 5 nearest.
    pub type_top5: Option<f64>,
    /// Objects matched one-to-one to a proposal (the type scores' denominator).
    pub matched: usize,
}

/// The whole evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerceptionScores {
    /// Proposals a frame considered.
    pub k: usize,
    /// Frames scored.
    pub frames: usize,
    /// Share of the top-k proposals at IoU ≥ 0.5 with some object.
    pub box_precision_at_k: Option<f64>,
    /// All objects, then each size bin.
    pub bins: Vec<BinScore>,
}

/// The pixel count that separates small from large objects (the 400 px at 300²).
pub const LARGE_PX: u32 = 400;

/// Scores `percepts` against `truths` (frame by frame) with the L2-normalised `phrases`
/// table (one row per type).
pub fn score(
    percepts: &[Percept],
    truths: &[Vec<GroundTruth>],
    phrases: &[Vec<f32>],
    k: usize,
) -> PerceptionScores {
    type Bin = (String, Box<dyn Fn(&GroundTruth) -> bool>);
    let bins: Vec<Bin> = vec![
        ("all".into(), Box::new(|_| true)),
        (
            format!(">= {LARGE_PX} px"),
            Box::new(|t| t.pixels >= LARGE_PX),
        ),
        (
            format!("< {LARGE_PX} px"),
            Box::new(|t| t.pixels < LARGE_PX),
        ),
    ];
    let mut counts = vec![MatchCounts::default(); bins.len()];
    let mut types = vec![(0usize, 0usize, 0usize); bins.len()]; // (matched, top1, top5)
    let mut precision = MatchCounts::default();
    for (p, gt) in percepts.iter().zip(truths) {
        let boxes: Vec<BBox> = p.proposals.iter().take(k).map(|q| q.bbox).collect();
        let all_truth: Vec<BBox> = gt.iter().map(|t| t.bbox).collect();
        precision.add(&boxes, &all_truth, k, 0.5);
        let matched = assign(&boxes, &all_truth, 0.5);
        // Truth index → the rank of its type for its matched proposal.
        let mut rank_of = vec![None; gt.len()];
        for (pi, ti) in matched.iter().enumerate() {
            if let Some(ti) = *ti {
                rank_of[ti] = Some(type_rank(
                    &p.proposals[pi].embedding,
                    phrases,
                    gt[ti].type_index,
                ));
            }
        }
        for (b, (_, keep)) in bins.iter().enumerate() {
            let idx: Vec<usize> = (0..gt.len()).filter(|&i| keep(&gt[i])).collect();
            let sub: Vec<BBox> = idx.iter().map(|&i| gt[i].bbox).collect();
            let mut c = MatchCounts::default();
            c.add(&boxes, &sub, k, 0.5);
            counts[b].truths += c.truths;
            counts[b].hit_truths += c.hit_truths;
            for &i in &idx {
                if let Some(r) = rank_of[i] {
                    types[b].0 += 1;
                    types[b].1 += usize::from(r == 0);
                    types[b].2 += usize::from(r < 5);
                }
            }
        }
    }
    let share = |a: usize, n: usize| (n > 0).then(|| a as f64 / n as f64);
    PerceptionScores {
        k,
        frames: percepts.len().min(truths.len()),
        box_precision_at_k: precision.precision(),
        bins: bins
            .iter()
            .zip(counts.iter().zip(&types))
            .map(|((name, _), (c, t))| BinScore {
                bin: name.clone(),
                objects: c.truths,
                box_recall_at_k: c.recall(),
                type_top1: share(t.1, t.0),
                type_top5: share(t.2, t.0),
                matched: t.0,
            })
            .collect(),
    }
}

/// Why the objects of ≥ [`LARGE_PX`] pixels that the top k proposals miss (no proposal at
/// IoU ≥ 0.5) are missed, each at the first step of the decoding that loses them: the
/// heatmap's local maxima (every one, box-voted) → those of at least `min_score` → those
/// non-maximum suppression keeps → the first k.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MissReasons {
    /// Objects of ≥ [`LARGE_PX`] pixels scored.
    pub objects: usize,
    /// Those with no top-k proposal at IoU ≥ 0.5 (`objects` × (1 − recall)).
    pub missed: usize,
    /// No local maximum's box reaches IoU 0.3 with it: the heatmap has no peak for it.
    pub no_peak: usize,
    /// The best local maximum's box has IoU 0.3–0.5: found, but boxed too loosely.
    pub loose_box: usize,
    /// Every local maximum at IoU ≥ 0.5 scores below `min_score`.
    pub below_min_score: usize,
    /// Some do not, but suppression removes all of them (a better-scored box overlaps).
    pub suppressed: usize,
    /// One survives suppression but ranks below the first k.
    pub beyond_k: usize,
}

/// [`MissReasons`] of one decoding, frame by frame: `top` are the proposals scored (the
/// first `k` of each), `kept` the same decoding with no limit on their number, and `open`
/// every local maximum (no score floor, no suppression, no limit), all best first.
pub fn miss_reasons(
    top: &[Percept],
    kept: &[Percept],
    open: &[Percept],
    truths: &[Vec<GroundTruth>],
    k: usize,
    min_score: f32,
) -> MissReasons {
    let mut m = MissReasons::default();
    let boxes = |p: &Percept| -> Vec<(BBox, f32)> {
        p.proposals.iter().map(|q| (q.bbox, q.objectness)).collect()
    };
    for (((t, kp), op), gt) in top.iter().zip(kept).zip(open).zip(truths) {
        let (t, kp, op) = (boxes(t), boxes(kp), boxes(op));
        for g in gt.iter().filter(|g| g.pixels >= LARGE_PX) {
            m.objects += 1;
            let hit = |b: &(BBox, f32)| b.0.iou(&g.bbox) >= 0.5;
            if t.iter().take(k).any(hit) {
                continue;
            }
            m.missed += 1;
            let best = op.iter().map(|b| b.0.iou(&g.bbox)).fold(0f32, f32::max);
            if best < 0.3 {
                m.no_peak += 1;
            } else if best < 0.5 {
                m.loose_box += 1;
            } else if !op.iter().any(|b| hit(b) && b.1 >= min_score) {
                m.below_min_score += 1;
            } else if !kp.iter().any(hit) {
                m.suppressed += 1;
            } else {
                m.beyond_k += 1;
            }
        }
    }
    m
}

/// How many phrases are strictly nearer `embedding` than phrase `truth` (0: it is nearest).
pub fn type_rank(embedding: &[f32], phrases: &[Vec<f32>], truth: usize) -> usize {
    let dot = |p: &[f32]| p.iter().zip(embedding).map(|(a, b)| a * b).sum::<f32>();
    let Some(t) = phrases.get(truth).map(|p| dot(p)) else {
        return phrases.len();
    };
    phrases.iter().filter(|p| dot(p) > t).count()
}

/// The index of the phrase nearest `embedding`.
pub fn nearest_type(embedding: &[f32], phrases: &[Vec<f32>]) -> Option<usize> {
    let dot = |p: &[f32]| p.iter().zip(embedding).map(|(a, b)| a * b).sum::<f32>();
    (0..phrases.len()).max_by(|&a, &b| {
        dot(&phrases[a])
            .total_cmp(&dot(&phrases[b]))
            .then(b.cmp(&a))
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::perception::Proposal;

    #[test]
    fn scores_by_size_and_type() {
        let phrases = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![0.6, 0.8]];
        let truths = vec![vec![
            GroundTruth {
                bbox: BBox::new(0.0, 0.0, 30.0, 30.0),
                type_index: 0,
                pixels: 900,
            },
            GroundTruth {
                bbox: BBox::new(50.0, 50.0, 60.0, 60.0),
                type_index: 1,
                pixels: 100,
            },
            GroundTruth {
                bbox: BBox::new(80.0, 0.0, 99.0, 19.0),
                type_index: 2,
                pixels: 361,
            },
        ]];
        let prop = |b: BBox, e: Vec<f32>| Proposal {
            bbox: b,
            objectness: 0.9,
            embedding: e,
            log_depth: None,
        };
        let percepts = vec![Percept {
            proposals: vec![
                prop(BBox::new(0.0, 0.0, 30.0, 28.0), vec![1.0, 0.0]), // large, type right
                prop(BBox::new(50.0, 50.0, 60.0, 60.0), vec![0.8, 0.6]), // small, type 2nd
                prop(BBox::new(200.0, 200.0, 210.0, 210.0), vec![0.0, 1.0]), // nothing
            ],
            global: vec![],
        }];
        let s = score(&percepts, &truths, &phrases, 16);
        assert_eq!(s.frames, 1);
        assert!((s.box_precision_at_k.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        let all = &s.bins[0];
        assert_eq!((all.objects, all.matched), (3, 2));
        assert!((all.box_recall_at_k.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(all.type_top1, Some(0.5));
        assert_eq!(all.type_top5, Some(1.0));
        assert_eq!(s.bins[1].objects, 1);
        assert_eq!(s.bins[1].box_recall_at_k, Some(1.0));
        assert_eq!(s.bins[2].objects, 2);
        assert_eq!(s.bins[2].box_recall_at_k, Some(0.5));
        // With k = 1 only the first proposal counts.
        assert_eq!(score(&percepts, &truths, &phrases, 1).bins[0].matched, 1);
        assert_eq!(nearest_type(&[0.7, 0.7], &phrases), Some(2));
    }

    #[test]
    fn each_missed_large_object_gets_the_step_that_lost_it() {
        let prop = |b: BBox, objectness: f32| Proposal {
            bbox: b,
            objectness,
            embedding: vec![],
            log_depth: None,
        };
        let percept = |props: Vec<Proposal>| Percept {
            proposals: props,
            global: vec![],
        };
        let square = |x: f32| BBox::new(x, 0.0, x + 30.0, 30.0);
        let truth = |x: f32| GroundTruth {
            bbox: square(x),
            type_index: 0,
            pixels: 900,
        };
        // Six large objects 100 px apart and a small one: found (0), no peak (100), a
        // loose box (200), a peak under the score floor (300), suppressed (400), beyond
        // k (500), and a small miss that is not counted (600).
        let truths = vec![vec![
            truth(0.0),
            truth(100.0),
            truth(200.0),
            truth(300.0),
            truth(400.0),
            truth(500.0),
            GroundTruth {
                bbox: BBox::new(600.0, 0.0, 610.0, 10.0),
                type_index: 0,
                pixels: 100,
            },
        ]];
        let loose = BBox::new(200.0, 0.0, 245.0, 45.0); // IoU 900 / 2025 = 0.44
        let open = vec![percept(vec![
            prop(square(0.0), 0.9),
            prop(loose, 0.8),
            prop(square(300.0), 0.05),
            prop(square(400.0), 0.6),
            prop(square(500.0), 0.3),
        ])];
        let kept = vec![percept(vec![
            prop(square(0.0), 0.9),
            prop(loose, 0.8),
            prop(square(500.0), 0.3),
        ])];
        let top = vec![percept(vec![prop(square(0.0), 0.9), prop(loose, 0.8)])];
        let m = miss_reasons(&top, &kept, &open, &truths, 2, 0.1);
        assert_eq!(
            m,
            MissReasons {
                objects: 6,
                missed: 5,
                no_peak: 1,
                loose_box: 1,
                below_min_score: 1,
                suppressed: 1,
                beyond_k: 1,
            }
        );
        // With room for three proposals the one beyond k is found.
        let top3 = vec![kept[0].clone()];
        let m = miss_reasons(&top3, &kept, &open, &truths, 3, 0.1);
        assert_eq!((m.missed, m.beyond_k), (4, 0));
    }
}
