//! Global batching and its split over data-parallel ranks.
//!
//! The batch size is global: epoch `e` has one permutation of the dataset keyed by
//! `(seed, e)`; global batch `j` is `perm[j*B .. (j+1)*B]` (the incomplete tail is dropped);
//! rank `r` of `w` takes the contiguous slice `[r*B/w .. (r+1)*B/w]` of it. So `w` ranks with
//! `B/w` each see exactly what one rank with `B` sees, in the same order.

use rand::seq::SliceRandom;

use crate::error::{DataError, Result};
use crate::rng::{Purpose, keyed};

/// The permutation of `0..len` used in `epoch`.
pub fn epoch_permutation(seed: u64, epoch: u64, len: usize) -> Vec<usize> {
    let mut perm: Vec<usize> = (0..len).collect();
    perm.shuffle(&mut keyed(Purpose::EpochPermutation, seed, epoch, 0));
    perm
}

/// Number of complete global batches of `batch_size` in a dataset of `len` pairs.
pub fn batches_per_epoch(len: usize, batch_size: usize) -> u64 {
    len.checked_div(batch_size).unwrap_or(0) as u64
}

/// Global batch `j` of an epoch permutation. Panics if `j >= batches_per_epoch`.
pub fn global_batch(perm: &[usize], batch_size: usize, j: u64) -> &[usize] {
    let start = j as usize * batch_size;
    &perm[start..start + batch_size]
}

/// The part of a global batch that `rank` of `world` takes: contiguous, sizes differing by at
/// most one when the batch does not split evenly.
pub fn rank_slice(global: &[usize], rank: usize, world: usize) -> &[usize] {
    let b = global.len();
    &global[rank * b / world..(rank + 1) * b / world]
}

/// Checks that a global batch of `batch_size` gives every one of `world` ranks at least one pair
/// and that `rank` is one of them.
pub fn check_sharding(batch_size: usize, rank: usize, world: usize) -> Result<()> {
    if world == 0 || batch_size == 0 {
        return Err(DataError::Config(format!(
            "batch size ({batch_size}) and world size ({world}) must be positive"
        )));
    }
    if batch_size < world {
        return Err(DataError::Config(format!(
            "the global batch size {batch_size} is smaller than the world size {world}: some \
             ranks would get no pair"
        )));
    }
    if rank >= world {
        return Err(DataError::Config(format!(
            "rank {rank} is out of range for world size {world}"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permutation_is_a_permutation_keyed_by_seed_and_epoch() {
        let p = epoch_permutation(5, 0, 1000);
        let mut sorted = p.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..1000).collect::<Vec<_>>());
        assert_eq!(p, epoch_permutation(5, 0, 1000));
        assert_ne!(p, epoch_permutation(5, 1, 1000));
        assert_ne!(p, epoch_permutation(6, 0, 1000));
    }

    #[test]
    fn rank_slices_tile_the_global_batch() {
        let global: Vec<usize> = (100..132).collect();
        for world in [1, 2, 4, 8] {
            check_sharding(32, 0, world).unwrap();
            let joined: Vec<usize> = (0..world)
                .flat_map(|r| rank_slice(&global, r, world).to_vec())
                .collect();
            assert_eq!(joined, global);
        }
        let uneven: Vec<usize> = (0..3).map(|r| rank_slice(&global, r, 3).len()).collect();
        assert_eq!(uneven, [10, 11, 11]);
        check_sharding(32, 0, 3).unwrap();
        assert!(check_sharding(2, 0, 3).is_err());
        assert!(check_sharding(32, 4, 4).is_err());
        assert_eq!(batches_per_epoch(53, 8), 6);
        assert_eq!(global_batch(&global, 8, 3), &global[24..32]);
    }
}
