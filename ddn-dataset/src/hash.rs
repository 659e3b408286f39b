//! Stable, dependency-free hashes for seeds and fingerprints, one copy for the workspace.
//!
//! Seeds derived here (per-episode agent streams, per-draw episode streams) and fingerprints
//! (model ids, data fingerprints) end up in run folders, so the functions are frozen: changing
//! one changes every figure that a seed reaches, and refuses every run folder keyed by it.

/// FNV-1a 64-bit offset basis.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64-bit prime.
pub const FNV_PRIME: u64 = 0x0100_0000_01b3;

/// FNV-1a over `bytes`, one byte at a time, starting from `h` (use [`FNV_OFFSET`] for a
/// fresh hash).
pub fn fnv1a(h: u64, bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(h, |h, &b| (h ^ u64::from(b)).wrapping_mul(FNV_PRIME))
}

/// A seed for the stream named `key` under `seed`: FNV-1a of `key` from `seed ^ FNV_OFFSET`.
/// ddn derives per-episode agent seeds this way (`keyed_seed(eval_seed, episode_id)`).
pub fn keyed_seed(seed: u64, key: &str) -> u64 {
    fnv1a(seed ^ FNV_OFFSET, key.as_bytes())
}

/// Mixes `bytes` (and their length, so consecutive pieces cannot run together) into `h`,
/// 8 bytes at a time, FNV-1a style: fast enough for fingerprinting 91 MB of model weights in
/// a few milliseconds. Not the same function as [`fnv1a`].
pub fn fnv64_words(mut h: u64, bytes: &[u8]) -> u64 {
    let mut words = bytes.chunks_exact(8);
    for w in words.by_ref() {
        let mut b = [0u8; 8];
        b.copy_from_slice(w);
        h = (h ^ u64::from_le_bytes(b)).wrapping_mul(FNV_PRIME);
    }
    for &b in words.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(FNV_PRIME);
    }
    (h ^ bytes.len() as u64).wrapping_mul(FNV_PRIME)
}

/// [`fnv64_words`] over bytes that arrive in pieces: [`Fnv64Words::finish`] gives what one
/// call on their concatenation gives, however they were cut, so a file's checksum can be
/// taken while its tensors are written a piece at a time.
#[derive(Clone, Debug)]
pub struct Fnv64Words {
    h: u64,
    pending: [u8; 8],
    filled: usize,
    len: u64,
}

impl Fnv64Words {
    /// A hash that starts from `h`, as [`fnv64_words`]'s first argument.
    pub fn new(h: u64) -> Fnv64Words {
        Fnv64Words {
            h,
            pending: [0; 8],
            filled: 0,
            len: 0,
        }
    }

    /// Mixes in the next piece.
    pub fn update(&mut self, mut bytes: &[u8]) {
        self.len += bytes.len() as u64;
        if self.filled > 0 {
            let take = (8 - self.filled).min(bytes.len());
            self.pending[self.filled..self.filled + take].copy_from_slice(&bytes[..take]);
            self.filled += take;
            bytes = &bytes[take..];
            if self.filled < 8 {
                return;
            }
            self.h = (self.h ^ u64::from_le_bytes(self.pending)).wrapping_mul(FNV_PRIME);
            self.filled = 0;
        }
        let mut words = bytes.chunks_exact(8);
        for w in words.by_ref() {
            let mut b = [0u8; 8];
            b.copy_from_slice(w);
            self.h = (self.h ^ u64::from_le_bytes(b)).wrapping_mul(FNV_PRIME);
        }
        let rest = words.remainder();
        self.pending[..rest.len()].copy_from_slice(rest);
        self.filled = rest.len();
    }

    /// The hash of every piece so far.
    pub fn finish(self) -> u64 {
        let h = self.pending[..self.filled]
            .iter()
            .fold(self.h, |h, &b| (h ^ u64::from(b)).wrapping_mul(FNV_PRIME));
        (h ^ self.len).wrapping_mul(FNV_PRIME)
    }
}

/// SplitMix64 finaliser of a combined key: decorrelates nested (seed, setting, index,
/// attempt) streams, e.g. `splitmix(splitmix(seed, setting), splitmix(index, attempt))`.
pub fn splitmix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A fingerprint of a dataset's content (demands, their WG types and LG names, and the
/// splits), as 16 hex digits: run folders record it, so a rerun on other data is refused.
pub fn dataset_fingerprint(ds: &crate::Dataset) -> String {
    let mut h = FNV_OFFSET;
    for d in ds.demands() {
        h = fnv64_words(h, d.text.as_bytes());
        for t in &d.objects {
            h = fnv64_words(h, t.as_str().as_bytes());
        }
        h = fnv64_words(h, b"|");
        for n in &d.lg {
            h = fnv64_words(h, n.as_bytes());
        }
        h = fnv64_words(h, b"#");
    }
    for split in crate::Split::ALL {
        h = fnv64_words(h, split.name().as_bytes());
        for id in ds.splits().get(split) {
            h = fnv64_words(h, &(id.0 as u64).to_le_bytes());
        }
    }
    format!("{h:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv64_words_in_pieces_is_fnv64_words_of_the_whole() {
        let bytes: Vec<u8> = (0..203u32).map(|i| (i * 37 % 251) as u8).collect();
        for n in [0, 1, 7, 8, 9, 64, 203] {
            let whole = fnv64_words(FNV_OFFSET, &bytes[..n]);
            for cut in [1, 3, 5, 8, 13] {
                let mut s = Fnv64Words::new(FNV_OFFSET);
                for piece in bytes[..n].chunks(cut) {
                    s.update(piece);
                    s.update(&[]);
                }
                assert_eq!(s.finish(), whole, "{n} bytes in pieces of {cut}");
            }
        }
        assert_ne!(
            fnv64_words(1, &bytes),
            fnv64_words(FNV_OFFSET, &bytes),
            "the start matters"
        );
    }

    #[test]
    fn known_values() {
        // FNV-1a test vectors (Fowler/Noll/Vo): "" and "a".
        assert_eq!(fnv1a(FNV_OFFSET, b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(FNV_OFFSET, b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(keyed_seed(0, "a"), fnv1a(FNV_OFFSET, b"a"));
        assert_ne!(
            fnv64_words(FNV_OFFSET, b"ab"),
            fnv64_words(FNV_OFFSET, b"ba")
        );
        assert_ne!(splitmix(1, 2), splitmix(2, 1));
    }
}
