//! Keyed random streams: every random choice in the crate comes from a ChaCha stream whose seed
//! is the tuple of what it may depend on, so content never depends on call order, threads or
//! sharding.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What a stream is for; part of the key so that streams of different purposes never coincide.
#[derive(Clone, Copy)]
pub(crate) enum Purpose {
    EpochPermutation = 1,
    Subsample = 2,
    Synthetic = 3,
    Pairs = 4,
}

/// A stream keyed by `(purpose, a, b, c)`.
pub(crate) fn keyed(purpose: Purpose, a: u64, b: u64, c: u64) -> ChaCha8Rng {
    let mut seed = [0u8; 32];
    for (chunk, v) in seed.chunks_exact_mut(8).zip([purpose as u64, a, b, c]) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    ChaCha8Rng::from_seed(seed)
}
