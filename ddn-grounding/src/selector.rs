//! The visual-grounding selector: at Done, which of the frame's proposals names the object
//! that satisfies the demand.
//!
//! A [`Selector`] reads [`Candidates`]: the demand's text feature, the frame's
//! [`Percept`] (boxes, objectness, text-space embeddings, the global feature) and, per
//! proposal, its attribute feature and attribute score under the demand (what
//! `ddn-policy`'s step encoder computes with the attribute module). It returns the chosen
//! proposal and a confidence, or nothing when the frame has no proposal (the agent then calls
//! Done without a box: SSR fails, NSR is judged as usual).
//!
//! Two selectors exist: [`AttributeArgmax`], training-free (the proposal whose attribute
//! feature is closest to the demand's own), and the trained classifier
//! [`VgModel`](crate::vg::VgModel).

use ddn_metrics::BBox;

use crate::error::{GroundingError, Result};
use crate::perception::Percept;

/// Per-proposal scalars a selector token reads besides the embedding and the attribute
/// feature: the box (x0, y0, x1, y1 as fractions of the frame's width and height), the
/// objectness and the attribute score.
pub const BOX_INPUTS: usize = 6;

/// The per-proposal scalars of a token, with the proposal's predicted log-depth among
/// them (`depth`, [`Candidates::token_inputs`]) or without it.
pub fn box_inputs(depth: bool) -> usize {
    BOX_INPUTS + usize::from(depth)
}

/// What a selector chooses from: one frame's proposals under one demand.
#[derive(Clone, Copy, Debug)]
pub struct Candidates<'a> {
    /// The demand's text feature.
    pub demand: &'a [f32],
    /// The frame's proposals and global feature.
    pub percept: &'a Percept,
    /// Each proposal's attribute feature under the demand, row-major (proposals ×
    /// attribute dimension).
    pub attributes: &'a [f32],
    /// Each proposal's attribute score under the demand (higher: more likely to satisfy it).
    pub scores: &'a [f32],
    /// The frame's width in pixels.
    pub width: u32,
    /// The frame's height in pixels.
    pub height: u32,
}

impl Candidates<'_> {
    /// Proposals to choose from.
    pub fn len(&self) -> usize {
        self.percept.proposals.len()
    }

    /// Whether there is nothing to choose.
    pub fn is_empty(&self) -> bool {
        self.percept.proposals.is_empty()
    }

    /// Width of an attribute feature (0 when there are no proposals).
    pub fn attribute_dim(&self) -> usize {
        self.attributes.len().checked_div(self.len()).unwrap_or(0)
    }

    /// Checks that the per-proposal arrays agree with the proposals.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        if self.scores.len() != n || (n > 0 && !self.attributes.len().is_multiple_of(n)) {
            return Err(GroundingError::Input(format!(
                "{n} proposals with {} scores and {} attribute values (one score and one attribute feature a proposal expected)",
                self.scores.len(),
                self.attributes.len()
            )));
        }
        if self.width == 0 || self.height == 0 {
            return Err(GroundingError::Input(format!(
                "a {} × {} frame",
                self.width, self.height
            )));
        }
        Ok(())
    }

    /// The selector tokens' inputs, `k` rows of [embedding, attribute feature, box, objectness,
    /// score] (zeros past the proposals, at most `k` of which are read), and the keep-mask
    /// of the rows (1 for a proposal). With `depth`, each row also holds the proposal's
    /// predicted log-depth ([`Proposal::log_depth`](crate::Proposal::log_depth), 0 where
    /// the front end has no depth head) before the score, which stays last.
    pub fn token_inputs(&self, k: usize, depth: bool) -> Result<(Vec<f32>, Vec<f32>)> {
        self.validate()?;
        let a = self.attribute_dim();
        let e = self
            .percept
            .proposals
            .first()
            .map_or(0, |p| p.embedding.len());
        let w = e + a + box_inputs(depth);
        let mut rows = vec![0f32; k * w];
        let mut mask = vec![0f32; k];
        let (fw, fh) = (self.width as f32, self.height as f32);
        for (i, p) in self.percept.proposals.iter().take(k).enumerate() {
            if p.embedding.len() != e {
                return Err(GroundingError::Input(format!(
                    "proposal {i} has a {}-d embedding, proposal 0 a {e}-d one",
                    p.embedding.len()
                )));
            }
            let row = &mut rows[i * w..(i + 1) * w];
            row[..e].copy_from_slice(&p.embedding);
            row[e..e + a].copy_from_slice(&self.attributes[i * a..(i + 1) * a]);
            let b = p.bbox;
            row[e + a..e + a + 5].copy_from_slice(&[
                b.x0 / fw,
                b.y0 / fh,
                b.x1 / fw,
                b.y1 / fh,
                p.objectness,
            ]);
            if depth {
                row[w - 2] = p.log_depth.unwrap_or(0.0);
            }
            row[w - 1] = self.scores[i];
            mask[i] = 1.0;
        }
        Ok((rows, mask))
    }
}

/// A selector's choice.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Selection {
    /// The proposal's index among the candidates.
    pub index: usize,
    /// Its box, in the frame's pixels.
    pub bbox: BBox,
    /// How sure the selector is: a probability for a classifier (for one that abstains,
    /// the probability that some proposal is right), the attribute score for
    /// [`AttributeArgmax`].
    pub confidence: f32,
}

/// Picks the proposal that satisfies the demand.
pub trait Selector: Send + Sync {
    /// A short name for tables ("attribute argmax", "vg").
    fn name(&self) -> &str;

    /// The chosen proposal, or None when there are no proposals.
    fn select(&self, candidates: &Candidates<'_>) -> Result<Option<Selection>>;

    /// Whether its confidence is the probability that some proposal is right, learned
    /// against frames where none is (a selector that can abstain; see
    /// [`VgConfig::abstain`](crate::vg::VgConfig::abstain)): such a confidence can decide
    /// when to call Done. False by default.
    fn abstains(&self) -> bool {
        false
    }
}

impl<S: Selector + ?Sized> Selector for std::sync::Arc<S> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn select(&self, candidates: &Candidates<'_>) -> Result<Option<Selection>> {
        (**self).select(candidates)
    }
    fn abstains(&self) -> bool {
        (**self).abstains()
    }
}

/// The index of the largest of `values` (ties to the lower index), None when empty.
pub fn argmax(values: &[f32]) -> Option<usize> {
    values
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
        .map(|(i, _)| i)
}

/// The training-free selector: the proposal with the highest attribute score (what the
/// agent names when no trained selector is given).
#[derive(Clone, Copy, Debug, Default)]
pub struct AttributeArgmax;

impl Selector for AttributeArgmax {
    fn name(&self) -> &str {
        "attribute argmax"
    }

    fn select(&self, c: &Candidates<'_>) -> Result<Option<Selection>> {
        c.validate()?;
        Ok(argmax(c.scores).map(|i| Selection {
            index: i,
            bbox: c.percept.proposals[i].bbox,
            confidence: c.scores[i],
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::Proposal;

    fn percept(n: usize) -> Percept {
        Percept {
            proposals: (0..n)
                .map(|i| Proposal {
                    bbox: BBox::new(i as f32, 0.0, i as f32 + 10.0, 20.0),
                    objectness: 0.5,
                    embedding: vec![i as f32; 3],
                    log_depth: None,
                })
                .collect(),
            global: vec![0.0; 2],
        }
    }

    #[test]
    fn argmax_picks_the_best_score_and_nothing_from_nothing() {
        let p = percept(3);
        let attributes = vec![0.0; 3 * 4];
        let c = Candidates {
            demand: &[1.0],
            percept: &p,
            attributes: &attributes,
            scores: &[0.1, 0.7, 0.7],
            width: 100,
            height: 50,
        };
        let s = AttributeArgmax.select(&c).unwrap().unwrap();
        assert_eq!((s.index, s.bbox), (1, p.proposals[1].bbox));
        let empty = percept(0);
        let c = Candidates {
            percept: &empty,
            attributes: &[],
            scores: &[],
            ..c
        };
        assert_eq!(AttributeArgmax.select(&c).unwrap(), None);
    }

    #[test]
    fn token_inputs_lay_out_embedding_attribute_and_box() {
        let p = percept(2);
        let attributes = [1.0, 2.0, 3.0, 4.0];
        let c = Candidates {
            demand: &[1.0],
            percept: &p,
            attributes: &attributes,
            scores: &[0.25, -0.5],
            width: 100,
            height: 50,
        };
        let (rows, mask) = c.token_inputs(3, false).unwrap();
        let w = 3 + 2 + BOX_INPUTS;
        assert_eq!(rows.len(), 3 * w);
        assert_eq!(mask, vec![1.0, 1.0, 0.0]);
        assert_eq!(
            &rows[w..2 * w],
            &[1.0, 1.0, 1.0, 3.0, 4.0, 0.01, 0.0, 0.11, 0.4, 0.5, -0.5]
        );
        assert!(rows[2 * w..].iter().all(|&v| v == 0.0));
        let bad = Candidates {
            scores: &[0.25],
            ..c
        };
        let e = bad.token_inputs(3, false).unwrap_err().to_string();
        assert!(e.contains("2 proposals with 1 scores"), "{e}");
    }
}
