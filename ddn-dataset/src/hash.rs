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

/// SplitMix64 finaliser of a combined key: decorrelates nested (seed, setting, index,
/// attempt) streams, e.g. `splitmix(splitmix(seed, setting), splitmix(index, attempt))`.
pub fn splitmix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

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
