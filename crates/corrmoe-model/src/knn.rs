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
    neg_dist.topk_with_indices(k, 2).1
}

/// Rows of `x: [B, N, C]` at `idx: [B, N, k]` (indices within each sample): `[B, N, k, C]`.
/// Differentiable with respect to `x` (the backward is a scatter-add).
pub fn gather_neighbours(x: Tensor<3>, idx: Tensor<3, Int>) -> Tensor<4> {
    let [b, n, c] = x.dims();
    let k = idx.dims()[2];
    let offset = Tensor::<1, Int>::arange(0..b as i64, &x.device()).reshape([b, 1, 1]) * n as i64;
    let flat = (idx + offset).reshape([b * n * k]);
    x.reshape([b * n, c]).select(0, flat).reshape([b, n, k, c])
}
