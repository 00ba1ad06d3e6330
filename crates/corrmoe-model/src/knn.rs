//! The kNN graph in feature space and its edge features (spec 2.3).

use burn::prelude::*;

/// Indices `[B, N, k]` of the `k` nearest neighbours of every point of `x: [B, N, C]` by squared
/// Euclidean distance, nearest first (the point itself is normally slot 0). No gradient.
pub fn knn_indices(x: Tensor<3>, k: usize) -> Tensor<3, Int> {
    let x = x.detach();
    let inner = x.clone().matmul(x.clone().swap_dims(1, 2)); // [B,N,N]
    let sq = (x.clone() * x).sum_dim(2); // [B,N,1]
    let neg_dist = inner * 2.0 - sq.clone() - sq.swap_dims(1, 2);
    neg_dist.topk_with_indices(k, 2).1
}

/// Edge features `[f_i, f_i - f_j]` for the `k` neighbours `j` of every point `i`:
/// `[B, N, C] -> [B, N, k, 2C]`. Differentiable with respect to the features.
pub fn graph_edges(x: Tensor<3>, k: usize) -> Tensor<4> {
    let [b, n, c] = x.dims();
    let idx = knn_indices(x.clone(), k);
    let offset = Tensor::<1, Int>::arange(0..b as i64, &x.device()).reshape([b, 1, 1]) * n as i64;
    let flat = (idx + offset).reshape([b * n * k]);
    let neighbours: Tensor<4> = x
        .clone()
        .reshape([b * n, c])
        .select(0, flat)
        .reshape([b, n, k, c]);
    let centre: Tensor<4> = x.reshape([b, n, 1, c]).expand([b, n, k, c]);
    Tensor::cat(vec![centre.clone(), centre - neighbours], 3)
}
