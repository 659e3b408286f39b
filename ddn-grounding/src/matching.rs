//! Matching predicted boxes to ground truth: the counts behind box recall@k and
//! precision@k, and the one-to-one assignment that says which proposal shows which object.

use ddn_metrics::BBox;

/// Counts over many frames: `recall = hit_truths / truths`, `precision = hit_proposals /
/// proposals`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MatchCounts {
    /// Ground-truth boxes.
    pub truths: usize,
    /// Ground-truth boxes with at least one proposal at IoU ≥ the threshold.
    pub hit_truths: usize,
    /// Proposals considered (at most k a frame).
    pub proposals: usize,
    /// Proposals at IoU ≥ the threshold with some ground-truth box.
    pub hit_proposals: usize,
}

impl MatchCounts {
    /// Adds one frame: the first `k` of `proposals` (best first) against `truths`.
    pub fn add(&mut self, proposals: &[BBox], truths: &[BBox], k: usize, iou: f32) {
        let top = &proposals[..proposals.len().min(k)];
        self.truths += truths.len();
        self.hit_truths += truths
            .iter()
            .filter(|t| top.iter().any(|p| p.iou(t) >= iou))
            .count();
        self.proposals += top.len();
        self.hit_proposals += top
            .iter()
            .filter(|p| truths.iter().any(|t| p.iou(t) >= iou))
            .count();
    }

    /// Adds another set of counts.
    pub fn merge(&mut self, other: &MatchCounts) {
        self.truths += other.truths;
        self.hit_truths += other.hit_truths;
        self.proposals += other.proposals;
        self.hit_proposals += other.hit_proposals;
    }

    /// Share of ground-truth boxes found (`None` without any).
    pub fn recall(&self) -> Option<f64> {
        (self.truths > 0).then(|| self.hit_truths as f64 / self.truths as f64)
    }

    /// Share of proposals that show an object (`None` without any).
    pub fn precision(&self) -> Option<f64> {
        (self.proposals > 0).then(|| self.hit_proposals as f64 / self.proposals as f64)
    }
}

/// One-to-one assignment of proposals to ground-truth boxes: pairs by descending IoU,
/// each proposal and each truth used once, only pairs with IoU ≥ `iou`. Returns, for each
/// proposal, the index of its truth.
pub fn assign(proposals: &[BBox], truths: &[BBox], iou: f32) -> Vec<Option<usize>> {
    let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
    for (p, pb) in proposals.iter().enumerate() {
        for (t, tb) in truths.iter().enumerate() {
            let v = pb.iou(tb);
            if v >= iou {
                pairs.push((v, p, t));
            }
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut out = vec![None; proposals.len()];
    let mut used = vec![false; truths.len()];
    for (_, p, t) in pairs {
        if out[p].is_none() && !used[t] {
            out[p] = Some(t);
            used[t] = true;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recall_and_precision_at_k() {
        let truths = [
            BBox::new(0.0, 0.0, 10.0, 10.0),
            BBox::new(50.0, 50.0, 60.0, 60.0),
        ];
        let props = [
            BBox::new(0.0, 0.0, 10.0, 9.0),    // hits truth 0
            BBox::new(30.0, 30.0, 40.0, 40.0), // hits nothing
            BBox::new(50.0, 50.0, 60.0, 60.0), // hits truth 1, but third
        ];
        let mut c = MatchCounts::default();
        c.add(&props, &truths, 2, 0.5);
        assert_eq!(c.recall(), Some(0.5));
        assert_eq!(c.precision(), Some(0.5));
        let mut all = MatchCounts::default();
        all.add(&props, &truths, 16, 0.5);
        assert_eq!(all.recall(), Some(1.0));
        assert!((all.precision().unwrap_or(0.0) - 2.0 / 3.0).abs() < 1e-12);
        all.merge(&c);
        assert_eq!(all.truths, 4);
        assert_eq!(MatchCounts::default().recall(), None);
    }

    #[test]
    fn assignment_is_one_to_one_by_iou() {
        let truths = [
            BBox::new(0.0, 0.0, 10.0, 10.0),
            BBox::new(2.0, 0.0, 12.0, 10.0),
        ];
        let props = [
            BBox::new(1.0, 0.0, 11.0, 10.0),
            BBox::new(0.0, 0.0, 10.0, 10.0),
        ];
        // Proposal 1 is exactly truth 0; proposal 0 then takes truth 1.
        assert_eq!(assign(&props, &truths, 0.5), vec![Some(1), Some(0)]);
        assert_eq!(assign(&props, &truths[..1], 0.5), vec![None, Some(0)]);
        assert_eq!(assign(&props, &[], 0.5), vec![None, None]);
    }
}
