//! The kNN graph in feature space and its edge features (spec 2.3).

use burn::prelude::*;

/// Indices `[B, N, k]` of the `k` nearest neighbours of every point of `x: [B, N, C]` by squared
/// Euclidean distance, nearest first (the point itself is normally slot 0). No gradient.
pub fn knn_indices(x: Tensor<3>, k: usize) -> Tensor<3, Int> {
    let x = x.detach();
    let [b, n, _] = x.dims();
    let inner = x.clone().matmul(x.clone().swap_dims(1, 2)); // [B,N,N]
    let sq = (x.clone() * x).sum_dim(2); // [B,N,1]
    // `reshape`, not `swap_dims`: burn-cubecl's fusion (0.22.1) computes `a - s - s.swap_dims(1, 2)`
    // wrongly when `s` enters one fused kernel both plain and transposed (the GPU's kNN graphs
    // were wrong; `corrmoe-launch check --device cuda` compares with the CPU).
    let neg_dist = inner * 2.0 - sq.clone() - sq.reshape([b, 1, n]);
    if neg_dist.device().without_autodiff() == Device::flex() {
        return top_k_by_selection(neg_dist, k);
    }
    crate::top_k::top_k_indices(neg_dist, k, 2)
}

/// Indices of the `k` largest entries of each row of `scores: [B, N, M]`, largest first (by
/// `total_cmp`; ties: lower index first), on the host: one pass over each row that keeps the
/// `k` best so far. burn-flex's top-k sorts every whole row, three quarters of the kNN's time
/// on the CPU, where the rows are in host memory anyway; the cubecl backends have a top-k
/// reduction of their own.
fn top_k_by_selection(scores: Tensor<3>, k: usize) -> Tensor<3, Int> {
    use std::cmp::Ordering::{Greater, Less};
    let [b, n, m] = scores.dims();
    assert!(0 < k && k <= m, "kNN with k = {k} of {m} points");
    let device = scores.device();
    let values: Vec<f32> = scores
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .expect("distances are floats");
    let mut picked = Vec::with_capacity(b * n * k);
    let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
    for row in values.chunks_exact(m) {
        best.clear();
        for (j, &v) in row.iter().enumerate() {
            if best.len() == k && v.total_cmp(&best[k - 1].0) != Greater {
                continue;
            }
            let at = best.partition_point(|(u, _)| u.total_cmp(&v) != Less);
            best.insert(at, (v, j));
            best.truncate(k);
        }
        picked.extend(best.iter().map(|&(_, j)| j as i64));
    }
    Tensor::from_data(TensorData::new(picked, [b, n, k]), &device)
}

/// Rows of `x: [B, N, C]` at `idx: [B, N, k]` (indices within each sample): `[B, N, k, C]`.
/// Differentiable with respect to `x` (the backward is a scatter-add).
///
/// On the cubecl backends a `gather` along the points with the indices broadcast over the
/// channels: autodiff's backward of a `select` is a `select_assign`, which burn-cubecl 0.22 runs
/// with one thread per channel, each looping over all `B N k` rows (two launches of 109 ms in a
/// 491 ms training step on an H100 at B=32, N=2000), while that of `gather` is a `scatter`, one
/// atomic add per element. The flex backend keeps the `select` of the flattened rows: with the
/// gather its training step was about 6 % slower.
pub fn gather_neighbours(x: Tensor<3>, idx: Tensor<3, Int>) -> Tensor<4> {
    let [b, n, c] = x.dims();
    let k = idx.dims()[2];
    if x.device().without_autodiff() == Device::flex() {
        let offset =
            Tensor::<1, Int>::arange(0..b as i64, &x.device()).reshape([b, 1, 1]) * n as i64;
        let flat = (idx + offset).reshape([b * n * k]);
        return x.reshape([b * n, c]).select(0, flat).reshape([b, n, k, c]);
    }
    let idx = idx.reshape([b, n * k, 1]).expand([b, n * k, c]);
    x.gather(1, idx).reshape([b, n, k, c])
}
