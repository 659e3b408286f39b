//! Dataset statistics, as in the DDN paper's supplementary material: counts, the
//! histograms of satisfying types per instruction, of instructions per type and of words per
//! instruction, and the most frequent words.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;

use serde::Serialize;

use crate::dataset::{Dataset, Split};
use crate::object::{NUM_OBJECT_TYPES, ObjectType};

/// Words left out of the most-frequent-words list: function words that say nothing about a
/// demand ("I", "a", "to", …).
pub const STOP_WORDS: &[&str] = &[
    "a",
    "an",
    "the",
    "i",
    "i'm",
    "im",
    "me",
    "my",
    "to",
    "for",
    "of",
    "and",
    "or",
    "in",
    "on",
    "it",
    "is",
    "am",
    "be",
    "that",
    "this",
    "with",
    "some",
    "something",
    "want",
    "need",
    "so",
    "can",
    "at",
    "from",
    "up",
    "all",
    "just",
    "would",
    "like",
    "i'd",
    "i've",
    "have",
    "has",
    "do",
    "are",
    "was",
    "its",
    "it's",
    "but",
    "not",
    "by",
    "as",
    "into",
    "out",
    "off",
    "them",
    "they",
    "there",
    "where",
    "what",
    "which",
    "when",
    "if",
    "any",
    "get",
    "you",
    "your",
    "after",
    "before",
    "while",
    "down",
    "over",
    "without",
    "about",
    "too",
    "more",
    "one",
    "our",
    "we",
    "us",
    "how",
    "here",
    "no",
    "very",
    "really",
    "will",
    "could",
    "should",
];

/// Per-split demand counts.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct SplitCount {
    /// The split.
    pub split: Split,
    /// Demands in it.
    pub demands: usize,
    /// Distinct object types its demands cover.
    pub types_covered: usize,
}

/// Everything `ddn dataset stats` prints.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DatasetStats {
    /// The dataset's name.
    pub name: String,
    /// Demand instructions with a WG mapping.
    pub instructions: usize,
    /// Distinct (demand, satisfying type) pairs.
    pub pairs: usize,
    /// Object types that satisfy at least one demand.
    pub types_used: usize,
    /// Per split.
    pub splits: Vec<SplitCount>,
    /// Demands with a non-empty LG list.
    pub lg_demands: usize,
    /// LG names in all.
    pub lg_names: usize,
    /// Distinct LG names (case-insensitive).
    pub lg_distinct: usize,
    /// Distinct LG names that are not the phrase of one of the 109 types.
    pub lg_outside_vocabulary: usize,
    /// LG entries without a WG mapping.
    pub lg_orphans: usize,
    /// Satisfying types per instruction → number of instructions.
    pub types_per_instruction: BTreeMap<usize, usize>,
    /// Mean satisfying types per instruction.
    pub mean_types_per_instruction: f64,
    /// Instructions each type satisfies, most first (ties by type order).
    pub instructions_per_type: Vec<(ObjectType, usize)>,
    /// Words per instruction → number of instructions.
    pub words_per_instruction: BTreeMap<usize, usize>,
    /// Mean words per instruction.
    pub mean_words_per_instruction: f64,
    /// The 25 most frequent words outside [`STOP_WORDS`], with counts.
    pub top_words: Vec<(String, usize)>,
}

/// Lower-cases a word and strips surrounding punctuation (apostrophes inside are kept).
fn normalise_word(w: &str) -> String {
    w.trim_matches(|c: char| !c.is_alphanumeric() && c != '\'')
        .trim_matches('\'')
        .to_lowercase()
}

impl DatasetStats {
    /// Computes the statistics of `dataset`.
    ///
    /// ```
    /// let ds = ddn_dataset::bundled()?;
    /// let s = ddn_dataset::DatasetStats::of(&ds);
    /// assert_eq!(s.types_used, 109);
    /// assert_eq!(s.types_per_instruction.values().sum::<usize>(), s.instructions);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn of(dataset: &Dataset) -> Self {
        let demands = dataset.demands();
        let n = demands.len();
        let mut per_type = [0usize; NUM_OBJECT_TYPES];
        let mut tpi = BTreeMap::new();
        let mut wpi = BTreeMap::new();
        let mut words: HashMap<String, usize> = HashMap::new();
        let stop: HashSet<&str> = STOP_WORDS.iter().copied().collect();
        for d in demands {
            *tpi.entry(d.objects.len()).or_insert(0) += 1;
            *wpi.entry(d.word_count()).or_insert(0) += 1;
            for o in &d.objects {
                per_type[o.index()] += 1;
            }
            for w in d.text.split_whitespace() {
                let w = normalise_word(w);
                if !w.is_empty() && !stop.contains(w.as_str()) {
                    *words.entry(w).or_insert(0) += 1;
                }
            }
        }
        let mut instructions_per_type: Vec<(ObjectType, usize)> = ObjectType::ALL
            .iter()
            .map(|t| (*t, per_type[t.index()]))
            .collect();
        instructions_per_type.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut top_words: Vec<(String, usize)> = words.into_iter().collect();
        top_words.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        top_words.truncate(25);

        let phrases: HashSet<String> = ObjectType::ALL
            .iter()
            .flat_map(|t| [t.phrase(), t.as_str().to_lowercase()])
            .collect();
        let mut lg_set = HashSet::new();
        let mut lg_names = 0;
        let mut lg_demands = 0;
        for d in demands {
            lg_demands += usize::from(!d.lg.is_empty());
            lg_names += d.lg.len();
            lg_set.extend(d.lg.iter().map(|s| s.to_lowercase()));
        }
        let lg_outside_vocabulary = lg_set.iter().filter(|s| !phrases.contains(*s)).count();

        let splits = Split::ALL
            .iter()
            .map(|s| {
                let mut cover = [false; NUM_OBJECT_TYPES];
                let mut count = 0;
                for d in dataset.split(*s) {
                    count += 1;
                    for o in &d.objects {
                        cover[o.index()] = true;
                    }
                }
                SplitCount {
                    split: *s,
                    demands: count,
                    types_covered: cover.iter().filter(|c| **c).count(),
                }
            })
            .collect();

        let pairs = dataset.num_pairs();
        let words_total: usize = demands.iter().map(|d| d.word_count()).sum();
        let mean = |num: usize| if n == 0 { 0.0 } else { num as f64 / n as f64 };
        DatasetStats {
            name: dataset.name().to_owned(),
            instructions: n,
            pairs,
            types_used: per_type.iter().filter(|c| **c > 0).count(),
            splits,
            lg_demands,
            lg_names,
            lg_distinct: lg_set.len(),
            lg_outside_vocabulary,
            lg_orphans: dataset.lg_orphans().len(),
            types_per_instruction: tpi,
            mean_types_per_instruction: mean(pairs),
            instructions_per_type,
            words_per_instruction: wpi,
            mean_words_per_instruction: mean(words_total),
            top_words,
        }
    }
}

fn histogram_line(h: &BTreeMap<usize, usize>) -> String {
    h.iter()
        .map(|(k, v)| format!("{k}:{v}"))
        .collect::<Vec<_>>()
        .join("  ")
}

impl fmt::Display for DatasetStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "dataset: {}", self.name)?;
        writeln!(f, "  instructions:            {}", self.instructions)?;
        writeln!(f, "  demand-object pairs:     {}", self.pairs)?;
        writeln!(
            f,
            "  object types used:       {} of {NUM_OBJECT_TYPES}",
            self.types_used
        )?;
        writeln!(
            f,
            "  types per instruction:   mean {:.2}; histogram {}",
            self.mean_types_per_instruction,
            histogram_line(&self.types_per_instruction)
        )?;
        writeln!(
            f,
            "  words per instruction:   mean {:.2}; histogram {}",
            self.mean_words_per_instruction,
            histogram_line(&self.words_per_instruction)
        )?;
        let ipt = &self.instructions_per_type;
        if let (Some(most), Some(least)) = (ipt.first(), ipt.last()) {
            writeln!(
                f,
                "  instructions per type:   mean {:.2}, most {} ({}), least {} ({})",
                self.pairs as f64 / ipt.len() as f64,
                most.0,
                most.1,
                least.0,
                least.1
            )?;
        }
        writeln!(f, "  splits:")?;
        for s in &self.splits {
            writeln!(
                f,
                "    {:<16} {:>5} instructions, {:>3} types covered",
                s.split.name(),
                s.demands,
                s.types_covered
            )?;
        }
        writeln!(
            f,
            "  LG: {} demands with names, {} names, {} distinct, {} outside the 109 types, {} entries without WG",
            self.lg_demands,
            self.lg_names,
            self.lg_distinct,
            self.lg_outside_vocabulary,
            self.lg_orphans
        )?;
        let top: Vec<String> = self
            .top_words
            .iter()
            .map(|(w, c)| format!("{w} ({c})"))
            .collect();
        writeln!(f, "  most frequent words:     {}", top.join(", "))?;
        writeln!(f, "  instructions per type (all):")?;
        for chunk in ipt.chunks(5) {
            let cells: Vec<String> = chunk
                .iter()
                .map(|(t, c)| format!("{:<18}{:>4}", t.as_str(), c))
                .collect();
            writeln!(f, "    {}", cells.join("  "))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_are_normalised() {
        assert_eq!(normalise_word("Thirsty."), "thirsty");
        assert_eq!(normalise_word("\"I'm"), "i'm");
        assert_eq!(normalise_word("boss's,"), "boss's");
        assert_eq!(normalise_word("--"), "");
    }
}
