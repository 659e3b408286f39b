//! The bundled default dataset, written by the ddn developers and compiled into the crate.
//!
//! Each theme file under `data/bundled/` is a JSON array of
//! `{"demand": "...", "objects": ["Type", ...], "lg": ["name", ...]}` entries. The
//! sentences are original (none is taken from the official DDN files); every one of the 109
//! types satisfies at least ten demands; each demand carries ten LG names, many of them
//! everyday objects outside the vocabulary. The splits are drawn once with
//! [`BUNDLED_SPLIT_SEED`] in the proportions of [`SplitSizes::BUNDLED`], so that no demand is
//! in two splits.

use std::path::Path;

use rand::SeedableRng;
use serde::Deserialize;

use crate::dataset::{Dataset, Demand, SplitSizes, Splits};
use crate::error::Result;
use crate::object::ObjectType;

/// The theme files, in the order their demands are numbered.
pub const THEMES: [(&str, &str); 6] = [
    ("furniture", include_str!("../data/bundled/furniture.json")),
    ("cooking", include_str!("../data/bundled/cooking.json")),
    ("tableware", include_str!("../data/bundled/tableware.json")),
    ("bathroom", include_str!("../data/bundled/bathroom.json")),
    (
        "electronics",
        include_str!("../data/bundled/electronics.json"),
    ),
    (
        "decor_sport",
        include_str!("../data/bundled/decor_sport.json"),
    ),
];

/// The seed of the bundled dataset's splits (ChaCha8). Changing it changes every
/// published number on the bundled data.
pub const BUNDLED_SPLIT_SEED: u64 = 2023;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    demand: String,
    objects: Vec<ObjectType>,
    lg: Vec<String>,
}

/// Parses entries in the bundled theme format from `text`; `origin` names the file in
/// errors.
pub fn parse_theme(origin: &Path, text: &str) -> Result<Vec<Demand>> {
    let entries: Vec<Entry> = crate::json::parse(origin, text)?;
    Ok(entries
        .into_iter()
        .map(|e| Demand {
            text: e.demand,
            objects: e.objects,
            lg: e.lg,
        })
        .collect())
}

/// The bundled dataset with its default splits.
///
/// ```
/// let ds = ddn_dataset::bundled()?;
/// assert!(ds.demands().len() >= 600);
/// assert!(ds.quirks().is_empty());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn bundled() -> Result<Dataset> {
    let mut demands = Vec::new();
    for (name, text) in THEMES {
        let origin = Path::new("ddn-dataset/data/bundled").join(format!("{name}.json"));
        demands.extend(parse_theme(&origin, text)?);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(BUNDLED_SPLIT_SEED);
    let splits = Splits::random(demands.len(), SplitSizes::BUNDLED, &mut rng)?;
    Dataset::new("bundled", demands, Vec::new(), splits)
}
