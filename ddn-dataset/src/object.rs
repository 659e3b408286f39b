//! The vocabulary: the 109 object types of the DDN benchmark.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::DatasetError;

macro_rules! object_types {
    ($($variant:ident),+ $(,)?) => {
        /// One of the 109 object types of the DDN benchmark, spelled exactly as ProcTHOR and
        /// AI2-THOR spell `objectType` (the keys of the official `answer.json`).
        ///
        /// The discriminant is the type's index in [`ObjectType::ALL`] (alphabetical order),
        /// which is how other crates index per-type tables.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        #[non_exhaustive]
        #[allow(missing_docs)]
        pub enum ObjectType {
            $($variant),+
        }

        impl ObjectType {
            /// Every object type, in alphabetical (ASCII) order of their names.
            pub const ALL: [ObjectType; object_types!(@count $($variant)+)] = [$(ObjectType::$variant),+];

            /// The ProcTHOR spelling, e.g. `"ArmChair"`.
            pub const fn as_str(self) -> &'static str {
                match self {
                    $(ObjectType::$variant => stringify!($variant)),+
                }
            }
        }
    };
    (@count $($t:ident)+) => { 0 $(+ object_types!(@one $t))+ };
    (@one $t:ident) => { 1 };
}

object_types!(
    AlarmClock,
    AluminumFoil,
    Apple,
    ArmChair,
    BaseballBat,
    BasketBall,
    Bed,
    Blinds,
    Book,
    Boots,
    Bottle,
    Bowl,
    Box,
    Bread,
    ButterKnife,
    CD,
    Candle,
    Cart,
    CellPhone,
    Chair,
    Cloth,
    ClothesDryer,
    CoffeeMachine,
    CoffeeTable,
    CounterTop,
    CreditCard,
    Cup,
    Desk,
    DeskLamp,
    Desktop,
    DiningTable,
    DishSponge,
    DogBed,
    Doorframe,
    Doorway,
    Dresser,
    Dumbbell,
    Egg,
    Faucet,
    FloorLamp,
    Footstool,
    Fork,
    Fridge,
    GarbageBag,
    GarbageCan,
    HandTowel,
    HandTowelHolder,
    HousePlant,
    Kettle,
    KeyChain,
    Knife,
    Ladle,
    Laptop,
    LaundryHamper,
    Lettuce,
    LightSwitch,
    Microwave,
    Mug,
    Newspaper,
    Ottoman,
    Painting,
    Pan,
    PaperTowelRoll,
    Pen,
    Pencil,
    PepperShaker,
    Pillow,
    Plate,
    Plunger,
    Pot,
    Potato,
    RemoteControl,
    RoomDecor,
    Safe,
    SaltShaker,
    ScrubBrush,
    ShelvingUnit,
    ShowerCurtain,
    ShowerHead,
    SideTable,
    Sink,
    SoapBar,
    SoapBottle,
    Sofa,
    Spatula,
    Spoon,
    SprayBottle,
    Statue,
    Stool,
    TVStand,
    TableTopDecor,
    TeddyBear,
    Television,
    TennisRacket,
    TissueBox,
    Toaster,
    Toilet,
    ToiletPaper,
    ToiletPaperHanger,
    Tomato,
    Towel,
    TowelHolder,
    VacuumCleaner,
    Vase,
    WashingMachine,
    Watch,
    WateringCan,
    Window,
    WineBottle,
);

/// The number of object types in the DDN benchmark.
pub const NUM_OBJECT_TYPES: usize = ObjectType::ALL.len();

impl ObjectType {
    /// The type's position in [`ObjectType::ALL`], in `0..NUM_OBJECT_TYPES`.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The type at `index` in [`ObjectType::ALL`], if there is one.
    pub fn from_index(index: usize) -> Option<Self> {
        Self::ALL.get(index).copied()
    }

    /// Parses an exact ProcTHOR spelling. Unknown names are an error that lists the nearest
    /// valid names (see [`ObjectType::suggestions`]).
    ///
    /// ```
    /// use ddn_dataset::ObjectType;
    /// assert_eq!(ObjectType::parse("ArmChair")?, ObjectType::ArmChair);
    /// let err = ObjectType::parse("Armchair").unwrap_err();
    /// assert!(err.to_string().contains("ArmChair"));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn parse(name: &str) -> Result<Self, DatasetError> {
        // The list is sorted by ASCII order of the names, so a binary search is exact.
        Self::ALL
            .binary_search_by(|t| t.as_str().cmp(name))
            .map(|i| Self::ALL[i])
            .map_err(|_| DatasetError::UnknownObjectType {
                name: name.to_owned(),
                suggestions: Self::suggestions(name),
            })
    }

    /// The (at most three) valid names nearest to `name`: case-insensitive edit distance,
    /// with names that contain `name` (or are contained in it) ranked first.
    pub fn suggestions(name: &str) -> Vec<&'static str> {
        let lower = name.to_ascii_lowercase();
        let mut scored: Vec<(usize, &'static str)> = Self::ALL
            .iter()
            .map(|t| {
                let cand = t.as_str().to_ascii_lowercase();
                let mut d = levenshtein(&lower, &cand);
                if !lower.is_empty() && (cand.contains(&lower) || lower.contains(&cand)) {
                    d = d.min(1);
                }
                (d, t.as_str())
            })
            .collect();
        scored.sort();
        let limit = (name.chars().count() / 2).max(3);
        scored
            .into_iter()
            .filter(|(d, _)| *d <= limit)
            .take(3)
            .map(|(_, s)| s)
            .collect()
    }

    /// The type as a lower-case phrase for text encoders: `ArmChair` → `"arm chair"`,
    /// `TVStand` → `"tv stand"`, `CD` → `"cd"`. Words break at each lower→upper change and
    /// before the last capital of an acronym run followed by a lower-case letter.
    pub fn phrase(self) -> String {
        camel_to_phrase(self.as_str())
    }
}

impl fmt::Display for ObjectType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ObjectType {
    type Err = DatasetError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
}

impl Serialize for ObjectType {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for ObjectType {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        ObjectType::parse(&name).map_err(serde::de::Error::custom)
    }
}

/// Splits a CamelCase identifier into a lower-case phrase (`"TableTopDecor"` →
/// `"table top decor"`). Exposed for free-form names that follow ProcTHOR's convention.
pub fn camel_to_phrase(name: &str) -> String {
    let chars: Vec<char> = name.chars().collect();
    let mut out = String::with_capacity(name.len() + 4);
    for (i, &c) in chars.iter().enumerate() {
        if i > 0 && c.is_ascii_uppercase() {
            let prev = chars[i - 1];
            let next_lower = chars.get(i + 1).is_some_and(|n| n.is_ascii_lowercase());
            if prev.is_ascii_lowercase() || (prev.is_ascii_uppercase() && next_lower) {
                out.push(' ');
            }
        }
        out.push(c.to_ascii_lowercase());
    }
    out
}

/// Edit distance (insertions, deletions, substitutions) between two strings, by characters.
pub(crate) fn levenshtein(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let up = row[j + 1];
            row[j + 1] = (diag + usize::from(ca != cb)).min(up + 1).min(row[j] + 1);
            diag = up;
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vocabulary_is_sorted_and_complete() {
        assert_eq!(NUM_OBJECT_TYPES, 109);
        for w in ObjectType::ALL.windows(2) {
            assert!(w[0].as_str() < w[1].as_str(), "{} >= {}", w[0], w[1]);
        }
        for (i, t) in ObjectType::ALL.iter().enumerate() {
            assert_eq!(t.index(), i);
            assert_eq!(ObjectType::from_index(i), Some(*t));
            assert_eq!(ObjectType::parse(t.as_str()).ok(), Some(*t));
        }
        assert_eq!(ObjectType::from_index(109), None);
    }

    #[test]
    fn parsing_is_exact_and_suggests() {
        for bad in ["armchair", "Arm Chair", "ArmChairs", " ArmChair", ""] {
            let err = ObjectType::parse(bad).unwrap_err();
            match err {
                DatasetError::UnknownObjectType { suggestions, .. } if !bad.is_empty() => {
                    assert_eq!(suggestions.first(), Some(&"ArmChair"), "{bad:?}")
                }
                DatasetError::UnknownObjectType { .. } => {}
                other => panic!("unexpected {other:?}"),
            }
        }
        let s = ObjectType::suggestions("Toiletpaper");
        assert_eq!(s[0], "ToiletPaper");
        assert!(ObjectType::suggestions("Xylophone-Quartet-Stand").is_empty());
    }

    #[test]
    fn phrases() {
        assert_eq!(ObjectType::ArmChair.phrase(), "arm chair");
        assert_eq!(ObjectType::TVStand.phrase(), "tv stand");
        assert_eq!(ObjectType::CD.phrase(), "cd");
        assert_eq!(ObjectType::TableTopDecor.phrase(), "table top decor");
        assert_eq!(
            ObjectType::ToiletPaperHanger.phrase(),
            "toilet paper hanger"
        );
        assert_eq!(ObjectType::Box.phrase(), "box");
        assert_eq!(camel_to_phrase("HTMLParser"), "html parser");
    }

    #[test]
    fn levenshtein_basics() {
        assert_eq!(levenshtein("kitten", "sitting"), 3);
        assert_eq!(levenshtein("", "abc"), 3);
        assert_eq!(levenshtein("same", "same"), 0);
    }

    #[test]
    fn serde_uses_the_procthor_spelling() {
        let j = serde_json::to_string(&ObjectType::TVStand).unwrap();
        assert_eq!(j, "\"TVStand\"");
        let back: ObjectType = serde_json::from_str(&j).unwrap();
        assert_eq!(back, ObjectType::TVStand);
        assert!(serde_json::from_str::<ObjectType>("\"Tvstand\"").is_err());
    }
}
