//! Work split across machines: shard `I` of `N` takes the items whose index is `I` modulo
//! `N`, a fixed and disjoint part, so `N` shards together do exactly the unsharded work and
//! their outputs merge, in index order, into what one unsharded run writes.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The folder of a run folder that holds its shards' folders.
pub const SHARDS_DIR: &str = "shards";

/// Shard `index` of `count` (`0 <= index < count`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Shard {
    /// Which shard, from 0.
    pub index: usize,
    /// How many shards.
    pub count: usize,
}

impl Shard {
    /// The whole work (shard 0 of 1).
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Shard `index` of `count`; `None` unless `index < count`.
    pub fn new(index: usize, count: usize) -> Option<Shard> {
        (index < count).then_some(Shard { index, count })
    }

    /// Whether item `k` is this shard's.
    pub fn contains(&self, k: usize) -> bool {
        k % self.count == self.index
    }

    /// Whether this is the whole work.
    pub fn is_whole(&self) -> bool {
        self.count == 1
    }

    /// The folder a shard writes into, beside its siblings: `shard-I-of-N`.
    pub fn dir_name(&self) -> String {
        format!("shard-{}-of-{}", self.index, self.count)
    }

    /// Where this shard of a run folder `out` works: `OUT/shards/shard-I-of-N`.
    pub fn folder(&self, out: &Path) -> PathBuf {
        out.join(SHARDS_DIR).join(self.dir_name())
    }

    /// The shard a folder name of [`Shard::dir_name`] stands for.
    pub fn from_dir_name(name: &str) -> Option<Shard> {
        let (i, n) = name.strip_prefix("shard-")?.split_once("-of-")?;
        format!("{i}/{n}").parse().ok()
    }

    /// Every shard of `count`.
    pub fn all(count: usize) -> impl Iterator<Item = Shard> {
        (0..count).map(move |index| Shard { index, count })
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;

    /// `I/N` with `0 <= I < N <= 100000`.
    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("{s:?} is not a shard I/N with 0 <= I < N <= 100000 (e.g. 0/4)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let i: usize = i.trim().parse().map_err(|_| bad())?;
        let n: usize = n.trim().parse().map_err(|_| bad())?;
        if n > 100_000 {
            return Err(bad());
        }
        Shard::new(i, n).ok_or_else(bad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_indices() {
        let n = 3;
        for k in 0..20 {
            assert_eq!(Shard::all(n).filter(|s| s.contains(k)).count(), 1);
        }
        assert!(Shard::WHOLE.contains(7));
    }

    #[test]
    fn parses_and_refuses() {
        assert_eq!("1/4".parse::<Shard>(), Ok(Shard { index: 1, count: 4 }));
        assert_eq!(Shard { index: 1, count: 4 }.to_string(), "1/4");
        let s = Shard { index: 2, count: 5 };
        assert_eq!(Shard::from_dir_name(&s.dir_name()), Some(s));
        assert_eq!(
            s.folder(Path::new("run")),
            Path::new("run/shards/shard-2-of-5")
        );
        assert_eq!(Shard::from_dir_name("shard-5-of-5"), None);
        for bad in ["4/4", "1", "a/3", "0/0", "-1/3", "0/100001"] {
            let e = bad.parse::<Shard>().unwrap_err();
            assert!(e.contains("I/N"), "{bad}: {e}");
        }
    }
}
