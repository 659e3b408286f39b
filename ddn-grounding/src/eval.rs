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
}
