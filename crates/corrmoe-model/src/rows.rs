//! Sums over many rows in two levels, for the GPU backends.
//!
//! Without autotuning, burn-cubecl 0.22 reduces with one thread per output value (cubek's `Unit`
//! routine, in plain and fused reductions alike), and autodiff sums a broadcast's gradient over
//! all its broadcast axes in one reduction. A batch norm's statistics and the gradients of its
//! scale and shift, and a linear layer's bias gradient, then sum `B N` or `B N k` rows (up to
//! 576,000 at B = 32, N = 2000) on as many threads as there are channels, each thread reading its
//! rows one after another; a linear layer's weight gradient is one product with an output of
//! `Cin x Cout` and that many rows inside, on a handful of the GPU's cores.
//!
//! Seen as `[G, M, C]`, the same rows are reduced over `M` first (`G C` threads) and then over `G`;
//! a per-channel vector enters the element-wise operations already spread to `[G, 1, C]`
//! ([`per_group`]), so that each backward reduction runs over one of the two axes. The products
//! become `G` batched products whose weight gradients are summed over `G`. A sample's sums over
//! its `N` points (flow attention's, PMix's and Mdab's) are split the same way, `[B, G, N/G, ..]`.
//! The flex backend keeps one group: its reductions and its own linear kernel handle long rows
//! well.

use burn::prelude::*;

/// The most groups: the weight gradient of a linear layer is `G Cin Cout` floats before its sum.
const MAX_GROUPS: usize = 256;

/// How many equal groups the `rows` of a reduction on `device` are split into: on the GPU
/// backends the largest divisor of `rows` up to `sqrt(rows)` (and [`MAX_GROUPS`]), so that both
/// levels sum about as many rows; 1 on the CPU, or where `rows` has no such divisor.
pub fn groups(rows: usize, device: &Device) -> usize {
    if device.clone().without_autodiff() == Device::flex() {
        return 1;
    }
    split(rows)
}

/// The largest divisor of `rows` that is at most `sqrt(rows)` and [`MAX_GROUPS`].
pub(crate) fn split(rows: usize) -> usize {
    let mut g = rows.isqrt().clamp(1, MAX_GROUPS);
    while rows % g != 0 {
        g -= 1;
    }
    g
}

/// The mean of `x: [.., G, M, C]` over its `G M` rows (axes `D-3` and `D-2`), `[.., 1, 1, C]`.
pub fn mean_rows<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.mean_dim(D - 2).mean_dim(D - 3)
}

/// `t: [.., 1, 1, C]` spread to `[.., G, 1, C]`, to enter an operation with `[.., G, M, C]`: its
/// gradient is then summed over `M` by that operation and over `G` by the spread.
pub fn per_group<const D: usize>(t: Tensor<D>, g: usize) -> Tensor<D> {
    let mut dims = t.dims();
    dims[D - 3] = g;
    t.expand(dims)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_the_largest_divisor_up_to_the_square_root() {
        // B N and B N k at B = 32, N = 2000, k = 9; a prime; the cap.
        assert_eq!(split(64_000), 250);
        assert_eq!(split(576_000), 256);
        assert_eq!(split(1_000), 25);
        assert_eq!(split(7_919), 1);
        assert_eq!(split(1), 1);
        assert_eq!(split(10_000_000), 250);
    }

    #[test]
    fn the_cpu_keeps_one_group() {
        assert_eq!(groups(64_000, &Device::flex()), 1);
    }
}
