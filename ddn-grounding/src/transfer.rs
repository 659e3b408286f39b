//! Does the language → vision transfer work? The attribute module is trained on text
//! alone; here it ranks what the camera sees. For a frame with a satisfying object and
//! other objects in view, each of the front end's proposals is scored for the demand, and
//! the ranking is judged by whether a satisfying proposal comes first (top-1) and by its
//! average precision, against two references: the raw text space (the cosine between the
//! demand's text embedding and the proposal's embedding, no attribute module) and chance.
//!
//! The attribute module compares objects under a demand (objects that satisfy one demand
//! share attributes); it has no demand-to-object score of its own. A proposal's attribute
//! score is its cosine, in the demand-conditioned attribute space, to the demand's
//! *prototype*: the attribute feature of the demand's own text embedding put in the
//! module's object slot (the text and the type phrases share MiniLM's space). It uses the
//! demand's text only, never its true objects, so it is what an agent can compute for an
//! unseen demand. This prototype was chosen on validation houses with attribute-val demands
//! over the mean attribute feature of the 1, 2, 3, 5, 10 or 20 type phrases nearest the
//! demand's text, which ranked a little worse with both the bundled and the official
//! attribute module (see README.md).

use candle_core::Tensor;
use ddn_attribute::AttributeModule;
use ddn_attribute::eval::{EvalDemand, average_precision, chance_average_precision};
use ddn_attribute::nn::l2_normalize;
use ddn_metrics::BBox;
use rand::Rng;
use rand::seq::IndexedRandom;
use serde::{Deserialize, Serialize};

use crate::error::{GroundingError, Result};
use crate::eval::GroundTruth;
use crate::matching::assign;
use crate::perception::Percept;

/// One ranking: a demand, the proposals of one frame, and which of them satisfy it.
#[derive(Clone, Debug, PartialEq)]
pub struct TransferQuery {
    /// The frame it comes from (frames are counted once).
    pub frame: usize,
    /// The demand's text embedding.
    pub demand: Vec<f32>,
    /// The proposals' embeddings (L2-normalised), best objectness first.
    pub proposals: Vec<Vec<f32>>,
    /// Whether each proposal is matched to an object that satisfies the demand.
    pub relevant: Vec<bool>,
}

/// The transfer scores over a set of queries (`None` without any).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransferScore {
    /// Share of queries whose best-scored proposal satisfies the demand, attribute space.
    pub attribute_top1: Option<f64>,
    /// The same, raw text space.
    pub raw_top1: Option<f64>,
    /// The same for a uniformly random order (exact expectation).
    pub chance_top1: Option<f64>,
    /// Mean average precision of the satisfying proposals, attribute space.
    pub attribute_map: Option<f64>,
    /// The same, raw text space.
    pub raw_map: Option<f64>,
    /// The same for a uniformly random order (exact expectation).
    pub chance_map: Option<f64>,
    /// Frames with at least one query.
    pub frames: usize,
    /// Queries (frame, demand) ranked.
    pub queries: usize,
}

/// Average precision of `scores` (higher first, ties by index) for the `relevant` items,
/// and whether the first is relevant.
fn rank_score(scores: &[f32], relevant: &[bool]) -> (f64, bool) {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let ids: Vec<usize> = (0..relevant.len()).filter(|&i| relevant[i]).collect();
    let first = order.first().is_some_and(|&i| relevant[i]);
    (average_precision(&order, &ids, 1).0, first)
}

/// Transfer queries of frames with their percepts and true objects: for each frame, up to
/// two demands of `demands` (drawn with `rng`) for which some but not all of its top `k`
/// proposals are matched (one to one, IoU ≥ 0.5) to an object of a satisfying type.
pub fn transfer_queries(
    percepts: &[Percept],
    truths: &[Vec<GroundTruth>],
    demands: &[EvalDemand],
    k: usize,
    rng: &mut (impl Rng + ?Sized),
) -> Vec<TransferQuery> {
    let mut out = Vec::new();
    for (f, (p, gt)) in percepts.iter().zip(truths).enumerate() {
        let props = &p.proposals[..p.proposals.len().min(k)];
        let boxes: Vec<BBox> = props.iter().map(|q| q.bbox).collect();
        let truth_boxes: Vec<BBox> = gt.iter().map(|t| t.bbox).collect();
        let types: Vec<Option<usize>> = assign(&boxes, &truth_boxes, 0.5)
            .iter()
            .map(|m| m.map(|t| gt[t].type_index))
            .collect();
        let eligible: Vec<(&EvalDemand, Vec<bool>)> = demands
            .iter()
            .filter_map(|d| {
                let rel: Vec<bool> = types
                    .iter()
                    .map(|t| t.is_some_and(|t| d.types.contains(&t)))
                    .collect();
                let r = rel.iter().filter(|&&x| x).count();
                (r > 0 && r < rel.len()).then_some((d, rel))
            })
            .collect();
        for (d, rel) in eligible.sample(rng, 2) {
            out.push(TransferQuery {
                frame: f,
                demand: d.feature.clone(),
                proposals: props.iter().map(|q| q.embedding.clone()).collect(),
                relevant: rel.clone(),
            });
        }
    }
    out
}

/// Scores `queries` with `module`; `dim` is the text encoder's dimension. Queries with no
/// relevant or no irrelevant proposal, or of another dimension, are an error (they rank
/// nothing).
pub fn score_transfer(
    module: &AttributeModule,
    dim: usize,
    queries: &[TransferQuery],
    device: &candle_core::Device,
) -> Result<TransferScore> {
    let (mut a_top, mut r_top, mut c_top) = (0.0, 0.0, 0.0);
    let (mut a_map, mut r_map, mut c_map) = (0.0, 0.0, 0.0);
    let mut frames = std::collections::BTreeSet::new();
    for q in queries {
        let n = q.proposals.len();
        let r = q.relevant.iter().filter(|&&x| x).count();
        if q.relevant.len() != n
            || r == 0
            || r == n
            || q.demand.len() != dim
            || q.proposals.iter().any(|e| e.len() != dim)
        {
            return Err(GroundingError::Image(format!(
                "a transfer query needs {dim}-d embeddings and proposals of which some but not all are relevant; frame {} has {n} proposals, {r} relevant, a {}-d demand",
                q.frame,
                q.demand.len()
            )));
        }
        frames.insert(q.frame);
        let norm = q
            .demand
            .iter()
            .map(|x| x * x)
            .sum::<f32>()
            .sqrt()
            .max(1e-12);
        let d: Vec<f32> = q.demand.iter().map(|x| x / norm).collect();
        // Raw: the demand's text against each proposal.
        let raw: Vec<f32> = q
            .proposals
            .iter()
            .map(|e| e.iter().zip(&d).map(|(a, b)| a * b).sum::<f32>())
            .collect();
        // Attribute: row 0 is the prototype (the demand in the object slot), then the
        // proposals, all under the demand.
        let mut objects: Vec<f32> = Vec::with_capacity((n + 1) * dim);
        objects.extend_from_slice(&d);
        for e in &q.proposals {
            objects.extend_from_slice(e);
        }
        let objects = Tensor::from_vec(objects, (n + 1, dim), device)?;
        let demand = Tensor::from_vec(d, (1, dim), device)?.repeat((n + 1, 1))?;
        let y = l2_normalize(&module.forward(&demand, &objects)?)?;
        let attr: Vec<f32> = y
            .narrow(0, 1, n)?
            .matmul(&y.narrow(0, 0, 1)?.t()?)?
            .flatten_all()?
            .to_vec1()?;
        let (ap, first) = rank_score(&attr, &q.relevant);
        a_map += ap;
        a_top += f64::from(u8::from(first));
        let (ap, first) = rank_score(&raw, &q.relevant);
        r_map += ap;
        r_top += f64::from(u8::from(first));
        c_map += chance_average_precision(n, r);
        c_top += r as f64 / n as f64;
    }
    let k = queries.len() as f64;
    let mean = |v: f64| (!queries.is_empty()).then(|| v / k);
    Ok(TransferScore {
        attribute_top1: mean(a_top),
        raw_top1: mean(r_top),
        chance_top1: mean(c_top),
        attribute_map: mean(a_map),
        raw_map: mean(r_map),
        chance_map: mean(c_map),
        frames: frames.len(),
        queries: queries.len(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::Device;
    use ddn_attribute::AttributeConfig;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn ranks_and_chance_by_hand() {
        // Relevant at ranks 1 and 3: AP = (1 + 2/3) / 2.
        let (ap, first) = rank_score(&[0.9, 0.5, 0.7, 0.1], &[true, false, false, true]);
        assert!((ap - (1.0 + 0.5) / 2.0).abs() < 1e-12, "{ap}");
        assert!(first);
        let (ap, first) = rank_score(&[0.9, 0.5, 0.7], &[false, true, true]);
        assert!((ap - (0.5 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
        assert!(!first);
        // Chance: one relevant of n has E[AP] = H(n) / n.
        assert!((chance_average_precision(3, 1) - (1.0 + 0.5 + 1.0 / 3.0) / 3.0).abs() < 1e-12);
        assert!((chance_average_precision(4, 4) - 1.0).abs() < 1e-12);
        // Against the mean over all orders of 3 items with 2 relevant.
        let perms = [
            [0, 1, 2],
            [0, 2, 1],
            [1, 0, 2],
            [1, 2, 0],
            [2, 0, 1],
            [2, 1, 0],
        ];
        let rel = [true, true, false];
        let mean: f64 = perms
            .iter()
            .map(|p| {
                let s: Vec<f32> = (0..3)
                    .map(|i| 3.0 - p.iter().position(|&x| x == i).unwrap() as f32)
                    .collect();
                rank_score(&s, &rel).0
            })
            .sum::<f64>()
            / 6.0;
        assert!((chance_average_precision(3, 2) - mean).abs() < 1e-12);
    }

    #[test]
    fn queries_need_a_satisfying_and_another_object_in_view() {
        use crate::perception::Proposal;
        let b = |x: f32| BBox::new(x, 0.0, x + 10.0, 10.0);
        let prop = |x: f32, e: f32| Proposal {
            bbox: b(x),
            objectness: 0.9,
            embedding: vec![e, 0.0],
            log_depth: None,
        };
        let percept = Percept {
            proposals: vec![prop(0.0, 1.0), prop(20.0, -1.0), prop(50.0, 0.5)],
            global: vec![],
        };
        let truth = |x: f32, t: usize| GroundTruth {
            bbox: b(x),
            type_index: t,
            pixels: 100,
        };
        // The third proposal shows nothing.
        let truths = vec![vec![truth(0.0, 0), truth(20.0, 1)]];
        let demand = |types: Vec<usize>| EvalDemand {
            feature: vec![0.0, 1.0],
            types,
        };
        let demands = [demand(vec![0]), demand(vec![2]), demand(vec![0, 1])];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let q = transfer_queries(
            std::slice::from_ref(&percept),
            &truths,
            &demands,
            16,
            &mut rng,
        );
        // Demand 0: proposal 0 relevant. Demand 1: nothing in view. Demand 2: proposals 0
        // and 1 relevant, the empty proposal not: eligible too.
        assert_eq!(q.len(), 2);
        let mut rel: Vec<Vec<bool>> = q.iter().map(|q| q.relevant.clone()).collect();
        rel.sort();
        assert_eq!(rel, vec![vec![true, false, false], vec![true, true, false]]);
        // With only the first two proposals (k = 2), demand 2 has nothing to rank against.
        let q = transfer_queries(&[percept], &truths, &demands, 2, &mut rng);
        assert_eq!(q.len(), 1);
        assert_eq!(q[0].relevant, vec![true, false]);
    }

    #[test]
    fn raw_space_finds_the_proposal_that_matches_the_demand() {
        let dev = Device::Cpu;
        let dim = 4;
        let cfg = AttributeConfig::mlp(dim, dim);
        let (module, _) =
            AttributeModule::init(&cfg, &dev, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        let q = TransferQuery {
            frame: 7,
            demand: vec![0.1, 0.0, 2.0, 0.0],
            proposals: vec![vec![1.0, 0.0, 0.0, 0.0], vec![0.0, 0.0, 1.0, 0.0]],
            relevant: vec![false, true],
        };
        let s = score_transfer(&module, dim, &[q.clone(), q.clone()], &dev).unwrap();
        assert_eq!((s.raw_top1, s.raw_map), (Some(1.0), Some(1.0)));
        assert_eq!((s.chance_top1, s.chance_map), (Some(0.5), Some(0.75)));
        assert_eq!((s.frames, s.queries), (1, 2));
        assert!(s.attribute_top1.is_some_and(|v| (0.0..=1.0).contains(&v)));
        // No queries: no scores.
        let none = score_transfer(&module, dim, &[], &dev).unwrap();
        assert_eq!((none.raw_top1, none.queries), (None, 0));
        // Nothing to rank: refused, naming the frame.
        let bad = TransferQuery {
            relevant: vec![true, true],
            ..q
        };
        let e = score_transfer(&module, dim, &[bad], &dev).unwrap_err();
        assert!(e.to_string().contains("frame 7"), "{e}");
    }
}
