//! The instruction input of the `w/o text encoder` ablation (the paper's "w/o BERT"): a bag
//! of words over the vocabulary of the training instructions, which the policy maps to its
//! instruction feature with a learned MLP ([`WordsConfig`])
//! instead of reading the frozen text encoder's feature.
//!
//! In the paper the instruction reaches the agent twice: BERT encodes it for the policy's
//! transformer, and the attribute module reads the demand through CLIP's text tower, the
//! space its language grounding was trained in. Here one text encoder serves both; the
//! ablation takes away the first path only, so the attribute features and scores stay
//! those of the method (and its feature store is shared) and what changes is the token the
//! policy queries its proposals with. A word of an unseen instruction that no training
//! instruction has is dropped, which is what this ablation measures on unseen instructions.

use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};
use crate::learned::model::WordsConfig;
use crate::learned::store::FeatureStore;

/// The words of a text as the vocabulary counts them: lowercase runs of letters and
/// digits ("I'm thirsty." gives `i`, `m`, `thirsty`).
pub fn tokens(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
}

/// The sorted distinct words of the training instructions, each an input of the bag.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Vocabulary {
    words: Vec<String>,
}

impl Vocabulary {
    /// The words of `texts` (see [`tokens`]); an error when they hold none.
    pub fn from_texts<'a>(texts: impl IntoIterator<Item = &'a str>) -> Result<Self> {
        let mut words: Vec<String> = texts.into_iter().flat_map(tokens).collect();
        words.sort_unstable();
        words.dedup();
        if words.is_empty() {
            return Err(PolicyError::Model(
                "a bag-of-words vocabulary needs at least one training instruction with a word"
                    .into(),
            ));
        }
        Ok(Vocabulary { words })
    }

    /// Its words, sorted.
    pub fn words(&self) -> &[String] {
        &self.words
    }

    /// How many words (the width of a bag).
    pub fn len(&self) -> usize {
        self.words.len()
    }

    /// Whether it has no word (never, for one built by [`from_texts`](Self::from_texts)).
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// The bag of `text`: each known word's count, the vector scaled to unit length (all
    /// zeros when no word of `text` is known).
    pub fn bag(&self, text: &str) -> Vec<f32> {
        let mut v = vec![0f32; self.words.len()];
        for w in tokens(text) {
            if let Ok(i) = self.words.binary_search(&w) {
                v[i] += 1.0;
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm > 0.0 {
            v.iter_mut().for_each(|x| *x /= norm);
        }
        v
    }

    /// How many of the words of `text` it knows, and how many `text` has.
    pub fn coverage(&self, text: &str) -> (usize, usize) {
        let mut known = 0;
        let mut all = 0;
        for w in tokens(text) {
            all += 1;
            known += usize::from(self.words.binary_search(&w).is_ok());
        }
        (known, all)
    }

    /// The store's trajectories with the bag of their instruction's words as their demand
    /// input instead of the text feature: `instructions` gives each trajectory's (id,
    /// instruction), in the store's order. The slots (the attribute features of the text
    /// feature) are kept, so the ablation trains on the method's own store.
    pub fn bag_store(&self, store: &mut FeatureStore, instructions: &[(&str, &str)]) -> Result<()> {
        if store.trajectories.len() != instructions.len() {
            return Err(PolicyError::Model(format!(
                "a feature store of {} trajectories for {} instructions",
                store.trajectories.len(),
                instructions.len()
            )));
        }
        for (t, (id, text)) in store.trajectories.iter_mut().zip(instructions) {
            if t.id != *id {
                return Err(PolicyError::Model(format!(
                    "the feature store holds trajectory {:?} where {id:?} was expected; the store was made from other trajectories",
                    t.id
                )));
            }
            t.demand = self.bag(text);
        }
        store.shape.demand_dim = self.len();
        Ok(())
    }

    /// The configuration of a policy reading its bags through an MLP of `hidden` units.
    pub fn config(&self, hidden: usize) -> WordsConfig {
        WordsConfig {
            vocabulary: self.len(),
            hidden,
            fingerprint: self.fingerprint(),
        }
    }

    /// FNV-64 of its words, in hex (run identities name it by this).
    pub fn fingerprint(&self) -> String {
        use ddn_dataset::hash::{FNV_OFFSET, fnv64_words};
        let mut h = FNV_OFFSET;
        for w in &self.words {
            h = fnv64_words(h, w.as_bytes());
            h = fnv64_words(h, b"\n");
        }
        format!("{h:016x}")
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn words_are_lowercase_alphanumeric_runs_sorted_and_distinct() {
        let v = Vocabulary::from_texts(["I'm thirsty.", "I am THIRSTY, and cold"]).unwrap();
        assert_eq!(v.words(), ["am", "and", "cold", "i", "m", "thirsty"]);
        assert_eq!(v.len(), 6);
        assert!(Vocabulary::from_texts(["", " ,. "]).is_err());
    }

    #[test]
    fn a_bag_counts_known_words_at_unit_length_and_drops_unknown_ones() {
        let v = Vocabulary::from_texts(["i am thirsty", "i am cold"]).unwrap();
        // am, cold, i, thirsty
        let b = v.bag("I am thirsty, thirsty!");
        let n = (1.0f32 + 1.0 + 4.0).sqrt();
        assert_eq!(b, vec![1.0 / n, 0.0, 1.0 / n, 2.0 / n]);
        assert_eq!(v.coverage("I am hungry"), (2, 3));
        // An instruction of unknown words only is the empty bag, not NaN.
        assert_eq!(v.bag("hungry tonight"), vec![0.0; 4]);
        assert_ne!(
            v.fingerprint(),
            Vocabulary::from_texts(["i am"]).unwrap().fingerprint()
        );
    }
}
