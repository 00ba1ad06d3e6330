#![allow(dead_code)]

use std::path::{Path, PathBuf};

use corrmoe_data::{Pair, SyntheticParams, synthetic};

pub fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/realpairs/temple_ring-sift-2000-test.hdf5")
}

/// A writable copy of the fixture in a fresh temporary directory.
pub fn fixture_copy() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("copy.hdf5");
    std::fs::copy(fixture(), &path).unwrap();
    (dir, path)
}

/// `len` small synthetic pairs whose N varies (64..=127), as real dumps' N does.
pub fn varied_pairs(len: usize, seed: u64) -> Vec<Pair> {
    let params = SyntheticParams {
        pairs: len,
        n: 128,
        outlier_ratio: [0.5, 0.5],
        focal_ratio: corrmoe_data::synthetic::FOCAL_RATIO,
        noise_px: 1.0,
        seed,
    };
    synthetic::generate(&params)
        .unwrap()
        .into_iter()
        .enumerate()
        .map(|(i, mut p)| {
            let n = 64 + (i * 37) % 64;
            p.xs.truncate(n);
            p.ys.truncate(n);
            p
        })
        .collect()
}
