//! Demands, world- and language-grounding mappings, and splits.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;

use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::error::{DatasetError, Result};
use crate::object::{NUM_OBJECT_TYPES, ObjectType};

/// A demand instruction with its world-grounding (WG) and language-grounding (LG) mappings.
///
/// - `objects` (WG): the object types, among the 109, that satisfy the demand in a house.
/// - `lg` (LG): free-text object names a language model named for the demand (ten in the
///   official data); they are not restricted to the vocabulary and train the attribute module.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Demand {
    /// The instruction, e.g. "I am thirsty.".
    pub text: String,
    /// Satisfying object types, without repeats, in the order the source lists them.
    pub objects: Vec<ObjectType>,
    /// Language-grounding object names, trimmed; empty where the source has none.
    pub lg: Vec<String>,
}

impl Demand {
    /// Whether `t` satisfies this demand (exact type match).
    pub fn is_satisfied_by(&self, t: ObjectType) -> bool {
        self.objects.contains(&t)
    }

    /// Words in the instruction, split on whitespace.
    pub fn word_count(&self) -> usize {
        self.text.split_whitespace().count()
    }
}

/// Index of a demand in its [`Dataset`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct DemandId(pub u32);

impl DemandId {
    /// The index as `usize`.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// The five splits of DDN.
///
/// `Seen` instructions train the navigation policy and `Unseen` ones test it (the paper's
/// "seen / unseen instruction" settings); the three attribute splits train, validate and test
/// the attribute module on language alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    /// Instructions the policy is trained on.
    Seen,
    /// Instructions held out for the navigation tests.
    Unseen,
    /// Attribute-module training demands.
    AttributeTrain,
    /// Attribute-module validation demands.
    AttributeVal,
    /// Attribute-module test demands.
    AttributeTest,
}

impl Split {
    /// All splits, in table order.
    pub const ALL: [Split; 5] = [
        Split::Seen,
        Split::Unseen,
        Split::AttributeTrain,
        Split::AttributeVal,
        Split::AttributeTest,
    ];

    /// The name used in messages and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Split::Seen => "seen",
            Split::Unseen => "unseen",
            Split::AttributeTrain => "attribute-train",
            Split::AttributeVal => "attribute-val",
            Split::AttributeTest => "attribute-test",
        }
    }

    /// Whether the split is one of the three attribute-module splits.
    pub const fn is_attribute(self) -> bool {
        matches!(
            self,
            Split::AttributeTrain | Split::AttributeVal | Split::AttributeTest
        )
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Which demands belong to which split.
///
/// Two families must each be disjoint: {seen, unseen} and the three attribute splits. An
/// overlap *across* the families (an unseen instruction the attribute module trained on) is
/// allowed but reported as a [`Quirk::SplitOverlap`]: the official data has 211 of them.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Splits {
    members: BTreeMap<Split, Vec<DemandId>>,
}

/// Sizes for [`Splits::random`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitSizes {
    /// Seen (policy-training) instructions.
    pub seen: usize,
    /// Unseen (navigation-test) instructions.
    pub unseen: usize,
    /// Fractions of the remaining demands for attribute train / val / test, in per mille
    /// (the paper's 1,692 / 241 / 485 ≈ 700 / 100 / 200).
    pub attribute_per_mille: [u32; 3],
}

impl SplitSizes {
    /// The proportions used for the bundled dataset: 200 seen, 300 unseen, the rest
    /// 70 % / 10 % / 20 % for the attribute module, all five disjoint.
    pub const BUNDLED: SplitSizes = SplitSizes {
        seen: 200,
        unseen: 300,
        attribute_per_mille: [700, 100, 200],
    };
}

impl Splits {
    /// Splits from explicit member lists (duplicates inside one list are dropped).
    pub fn new(members: impl IntoIterator<Item = (Split, Vec<DemandId>)>) -> Self {
        let mut map = BTreeMap::new();
        for (split, ids) in members {
            let mut seen = HashSet::new();
            let ids: Vec<DemandId> = ids.into_iter().filter(|i| seen.insert(*i)).collect();
            map.insert(split, ids);
        }
        Splits { members: map }
    }

    /// The members of `split` (empty if the split is absent).
    pub fn get(&self, split: Split) -> &[DemandId] {
        self.members.get(&split).map_or(&[], Vec::as_slice)
    }

    /// The splits that contain `id`.
    pub fn splits_of(&self, id: DemandId) -> Vec<Split> {
        self.members
            .iter()
            .filter(|(_, m)| m.contains(&id))
            .map(|(s, _)| *s)
            .collect()
    }

    /// Deterministic random splits of `n` demands: a seeded shuffle, then consecutive
    /// chunks for seen, unseen and the attribute splits, so that no demand is in two splits.
    ///
    /// ```
    /// use ddn_dataset::{Split, SplitSizes, Splits};
    /// use rand::SeedableRng;
    /// let sizes = SplitSizes { seen: 2, unseen: 3, attribute_per_mille: [700, 100, 200] };
    /// let a = Splits::random(20, sizes, &mut rand_chacha::ChaCha8Rng::seed_from_u64(7))?;
    /// let b = Splits::random(20, sizes, &mut rand_chacha::ChaCha8Rng::seed_from_u64(7))?;
    /// assert_eq!(a, b);
    /// assert_eq!(a.get(Split::Unseen).len(), 3);
    /// assert_eq!(a.get(Split::AttributeTrain).len(), 10); // 70 % of the 15 left, rounded down
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn random(n: usize, sizes: SplitSizes, rng: &mut impl Rng) -> Result<Self> {
        if sizes.seen + sizes.unseen > n {
            return Err(DatasetError::SplitTooLarge {
                requested: sizes.seen + sizes.unseen,
                available: n,
            });
        }
        let total: u32 = sizes.attribute_per_mille.iter().sum();
        if total == 0 || total > 1000 {
            return Err(DatasetError::Invalid(format!(
                "attribute split fractions must sum to 1..=1000 per mille, got {total}"
            )));
        }
        let mut ids: Vec<DemandId> = (0..n as u32).map(DemandId).collect();
        ids.shuffle(rng);
        let rest = n - sizes.seen - sizes.unseen;
        let [tr, va, _] = sizes.attribute_per_mille;
        let n_train = rest * tr as usize / 1000;
        let n_val = rest * va as usize / 1000;
        // Test takes whatever is left of its share so rounding never drops a demand when the
        // fractions sum to 1000.
        let n_test = if total == 1000 {
            rest - n_train - n_val
        } else {
            rest * sizes.attribute_per_mille[2] as usize / 1000
        };
        let mut chunks = Vec::new();
        let mut at = 0;
        for (split, len) in [
            (Split::Seen, sizes.seen),
            (Split::Unseen, sizes.unseen),
            (Split::AttributeTrain, n_train),
            (Split::AttributeVal, n_val),
            (Split::AttributeTest, n_test),
        ] {
            let mut part = ids[at..at + len].to_vec();
            part.sort();
            chunks.push((split, part));
            at += len;
        }
        Ok(Splits::new(chunks))
    }
}

/// A soft problem found in a dataset: the data loads, but a user should know.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
#[non_exhaustive]
pub enum Quirk {
    /// A WG list names the same type twice (kept once).
    DuplicateObject {
        /// File and 1-based line of the demand.
        location: String,
        /// The demand.
        demand: String,
        /// The repeated type.
        object: ObjectType,
    },
    /// An LG list is empty.
    EmptyLg {
        /// The demand.
        demand: String,
    },
    /// An LG list names the same object twice, ignoring case (kept once).
    DuplicateLgName {
        /// The demand.
        demand: String,
        /// The repeated name.
        name: String,
    },
    /// An LG entry whose demand has no WG mapping (kept aside, unused by navigation).
    LgWithoutWg {
        /// The demand.
        demand: String,
    },
    /// A demand with a WG mapping but no LG entry.
    WgWithoutLg {
        /// The demand.
        demand: String,
    },
    /// LG names carried leading or trailing spaces (trimmed).
    LgTrimmed {
        /// How many names were trimmed.
        count: usize,
    },
    /// A demand in two splits of different families (e.g. unseen and attribute-train).
    SplitOverlap {
        /// The demand.
        demand: String,
        /// One split.
        first: Split,
        /// The other split.
        second: Split,
    },
    /// A demand in no split at all (unused by training and by the tests).
    Unassigned {
        /// The demand.
        demand: String,
    },
}

impl fmt::Display for Quirk {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Quirk::DuplicateObject {
                location,
                demand,
                object,
            } => write!(f, "{location}: {demand:?} lists {object} twice (kept once)"),
            Quirk::EmptyLg { demand } => write!(f, "{demand:?} has an empty LG list"),
            Quirk::DuplicateLgName { demand, name } => {
                write!(f, "{demand:?} names LG object {name:?} twice (kept once)")
            }
            Quirk::LgWithoutWg { demand } => {
                write!(f, "LG entry {demand:?} has no WG mapping (unused)")
            }
            Quirk::WgWithoutLg { demand } => write!(f, "{demand:?} has no LG entry"),
            Quirk::LgTrimmed { count } => {
                write!(f, "{count} LG names had stray spaces (trimmed)")
            }
            Quirk::SplitOverlap {
                demand,
                first,
                second,
            } => write!(
                f,
                "{demand:?} is in both the {first} and the {second} split"
            ),
            Quirk::Unassigned { demand } => write!(f, "{demand:?} is in no split"),
        }
    }
}

/// A DDN dataset: demands with their WG and LG mappings, and the splits.
///
/// Built by [`Dataset::new`], which enforces the hard rules (at least one demand; non-empty,
/// unique instructions;
/// non-empty WG lists without repeats; splits that name existing demands; each split family
/// disjoint). [`Dataset::quirks`] reports the soft ones.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    name: String,
    demands: Vec<Demand>,
    by_text: HashMap<String, DemandId>,
    lg_orphans: Vec<(String, Vec<String>)>,
    splits: Splits,
}

impl Dataset {
    /// Checks the hard rules and builds the dataset. `lg_orphans` are LG entries whose demand
    /// has no WG mapping.
    pub fn new(
        name: impl Into<String>,
        demands: Vec<Demand>,
        lg_orphans: Vec<(String, Vec<String>)>,
        splits: Splits,
    ) -> Result<Self> {
        let mut by_text = HashMap::with_capacity(demands.len());
        if demands.is_empty() {
            return Err(DatasetError::Invalid(
                "a dataset needs at least one demand".into(),
            ));
        }
        if demands.len() > u32::MAX as usize {
            return Err(DatasetError::Invalid("too many demands".into()));
        }
        for (i, d) in demands.iter().enumerate() {
            if d.text.trim().is_empty() {
                return Err(DatasetError::Invalid(format!("demand #{i} has empty text")));
            }
            if d.objects.is_empty() {
                return Err(DatasetError::Invalid(format!(
                    "demand {:?} lists no satisfying object type",
                    d.text
                )));
            }
            let mut seen = [false; NUM_OBJECT_TYPES];
            for o in &d.objects {
                if std::mem::replace(&mut seen[o.index()], true) {
                    return Err(DatasetError::Invalid(format!(
                        "demand {:?} lists {o} twice",
                        d.text
                    )));
                }
            }
            if by_text.insert(d.text.clone(), DemandId(i as u32)).is_some() {
                return Err(DatasetError::Invalid(format!(
                    "demand {:?} appears twice",
                    d.text
                )));
            }
        }
        for (split, ids) in &splits.members {
            if let Some(bad) = ids.iter().find(|i| i.index() >= demands.len()) {
                return Err(DatasetError::Invalid(format!(
                    "the {split} split names demand #{} of {}",
                    bad.0,
                    demands.len()
                )));
            }
        }
        let families: [&[Split]; 2] = [
            &[Split::Seen, Split::Unseen],
            &[
                Split::AttributeTrain,
                Split::AttributeVal,
                Split::AttributeTest,
            ],
        ];
        for family in families {
            let mut owner: HashMap<DemandId, Split> = HashMap::new();
            for &s in family {
                for &id in splits.get(s) {
                    if let Some(prev) = owner.insert(id, s) {
                        return Err(DatasetError::SplitOverlap {
                            demand: demands[id.index()].text.clone(),
                            first: prev.name(),
                            second: s.name(),
                        });
                    }
                }
            }
        }
        Ok(Dataset {
            name: name.into(),
            demands,
            by_text,
            lg_orphans,
            splits,
        })
    }

    /// A short name for reports ("bundled", or the folder it came from).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// All demands, in source order.
    pub fn demands(&self) -> &[Demand] {
        &self.demands
    }

    /// The demand with id `id`.
    ///
    /// # Panics
    /// If `id` is not from this dataset.
    pub fn demand(&self, id: DemandId) -> &Demand {
        &self.demands[id.index()]
    }

    /// Looks a demand up by its exact text.
    pub fn find(&self, text: &str) -> Option<DemandId> {
        self.by_text.get(text).copied()
    }

    /// Ids of all demands.
    pub fn ids(&self) -> impl ExactSizeIterator<Item = DemandId> + '_ {
        (0..self.demands.len() as u32).map(DemandId)
    }

    /// LG entries without a WG mapping.
    pub fn lg_orphans(&self) -> &[(String, Vec<String>)] {
        &self.lg_orphans
    }

    /// The splits.
    pub fn splits(&self) -> &Splits {
        &self.splits
    }

    /// The demands of one split.
    pub fn split(&self, split: Split) -> impl Iterator<Item = &Demand> + '_ {
        self.splits.get(split).iter().map(|id| self.demand(*id))
    }

    /// A copy of the dataset with other splits (validated like [`Dataset::new`]).
    pub fn with_splits(&self, splits: Splits) -> Result<Self> {
        Dataset::new(
            self.name.clone(),
            self.demands.clone(),
            self.lg_orphans.clone(),
            splits,
        )
    }

    /// Number of (demand, satisfying type) pairs.
    pub fn num_pairs(&self) -> usize {
        self.demands.iter().map(|d| d.objects.len()).sum()
    }

    /// The inverse of the WG mapping: for each object type, the demands it satisfies, in
    /// demand order. Types that satisfy nothing map to an empty list.
    pub fn inverse(&self) -> InverseIndex {
        let mut by_type = vec![Vec::new(); NUM_OBJECT_TYPES];
        for (i, d) in self.demands.iter().enumerate() {
            for o in &d.objects {
                by_type[o.index()].push(DemandId(i as u32));
            }
        }
        InverseIndex { by_type }
    }

    /// The soft problems of this dataset: LG lists that are empty or repeat a name, demands
    /// without LG, orphan LG entries, overlaps across split families, demands in no split
    /// (only when the dataset has splits at all).
    pub fn quirks(&self) -> Vec<Quirk> {
        let mut q = Vec::new();
        for d in &self.demands {
            if d.lg.is_empty() {
                q.push(Quirk::EmptyLg {
                    demand: d.text.clone(),
                });
            }
        }
        for (text, _) in &self.lg_orphans {
            q.push(Quirk::LgWithoutWg {
                demand: text.clone(),
            });
        }
        let has_splits = Split::ALL.iter().any(|s| !self.splits.get(*s).is_empty());
        for id in self.ids() {
            let of = self.splits.splits_of(id);
            for (i, a) in of.iter().enumerate() {
                for b in &of[i + 1..] {
                    q.push(Quirk::SplitOverlap {
                        demand: self.demand(id).text.clone(),
                        first: *a,
                        second: *b,
                    });
                }
            }
            if has_splits && of.is_empty() {
                q.push(Quirk::Unassigned {
                    demand: self.demand(id).text.clone(),
                });
            }
        }
        q
    }
}

/// Object type → the demands it satisfies (the official `answer.json`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InverseIndex {
    by_type: Vec<Vec<DemandId>>,
}

impl InverseIndex {
    /// The demands `t` satisfies.
    pub fn demands_of(&self, t: ObjectType) -> &[DemandId] {
        &self.by_type[t.index()]
    }

    /// (type, demands) for every type that satisfies at least one demand, in type order.
    pub fn iter(&self) -> impl Iterator<Item = (ObjectType, &[DemandId])> + '_ {
        ObjectType::ALL
            .iter()
            .map(|t| (*t, self.demands_of(*t)))
            .filter(|(_, d)| !d.is_empty())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn demand(text: &str, objects: &[ObjectType]) -> Demand {
        Demand {
            text: text.into(),
            objects: objects.to_vec(),
            lg: vec!["x".into()],
        }
    }

    #[test]
    fn hard_rules() {
        use ObjectType::*;
        let ok = vec![
            demand("I am thirsty.", &[Cup, Mug]),
            demand("I am cold.", &[Bed]),
        ];
        assert!(Dataset::new("t", ok.clone(), vec![], Splits::default()).is_ok());
        let dup = vec![demand("a", &[Cup]), demand("a", &[Mug])];
        assert!(Dataset::new("t", dup, vec![], Splits::default()).is_err());
        let empty = vec![demand("a", &[])];
        assert!(Dataset::new("t", empty, vec![], Splits::default()).is_err());
        let rep = vec![demand("a", &[Cup, Cup])];
        assert!(Dataset::new("t", rep, vec![], Splits::default()).is_err());
        let overlap = Splits::new([
            (Split::Seen, vec![DemandId(0)]),
            (Split::Unseen, vec![DemandId(0)]),
        ]);
        let e = Dataset::new("t", ok.clone(), vec![], overlap).unwrap_err();
        assert!(matches!(e, DatasetError::SplitOverlap { .. }), "{e}");
        let out_of_range = Splits::new([(Split::Seen, vec![DemandId(9)])]);
        assert!(Dataset::new("t", ok.clone(), vec![], out_of_range).is_err());
        let cross = Splits::new([
            (Split::Unseen, vec![DemandId(0)]),
            (Split::AttributeTrain, vec![DemandId(0), DemandId(1)]),
        ]);
        let ds = Dataset::new("t", ok, vec![], cross).unwrap();
        assert_eq!(
            ds.quirks(),
            vec![Quirk::SplitOverlap {
                demand: "I am thirsty.".into(),
                first: Split::Unseen,
                second: Split::AttributeTrain
            }]
        );
    }

    #[test]
    fn random_splits_partition_everything() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let s = Splits::random(1000, SplitSizes::BUNDLED, &mut rng).unwrap();
        let total: usize = Split::ALL.iter().map(|x| s.get(*x).len()).sum();
        assert_eq!(total, 1000);
        assert_eq!(s.get(Split::AttributeTrain).len(), 350);
        assert_eq!(s.get(Split::AttributeVal).len(), 50);
        assert_eq!(s.get(Split::AttributeTest).len(), 100);
        assert!(Splits::random(10, SplitSizes::BUNDLED, &mut rng).is_err());
    }
}
