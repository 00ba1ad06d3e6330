//! The `k` largest entries along an axis, found on the tensor's own device.
//!
//! burn-autodiff 0.22.1 does not forward `topk_with_indices` to the backend it wraps: the trait's
//! default sorts every row, and burn-fusion (the GPU backends) sorts by reading the tensor back
//! and sorting on the host. In a training step that was the kNN's `[B, N, N]` distances (128 M
//! values at B = 32, N = 2000) sorted on one CPU thread, and a device sync for every MoE router,
//! while the GPU waited. `argtopk` is forwarded (a device reduction, largest first, ties to the
//! lower index), and a gather gives the values, differentiably.

use burn::prelude::*;

/// The `k` largest entries of `x` along `dim`, largest first, and their indices.
pub fn top_k<const D: usize>(x: Tensor<D>, k: usize, dim: usize) -> (Tensor<D>, Tensor<D, Int>) {
    let indices = top_k_indices(x.clone(), k, dim);
    (x.gather(dim, indices.clone()), indices)
}

/// The indices of [`top_k`] alone.
pub fn top_k_indices<const D: usize>(x: Tensor<D>, k: usize, dim: usize) -> Tensor<D, Int> {
    // burn-tensor's `argtopk` refuses `k` equal to the axis (all of it): a sort of that axis then,
    // which only a model with as many selected experts as experts meets.
    if k == x.dims()[dim] {
        return x.sort_descending_with_indices(dim).1;
    }
    x.argtopk(k, dim)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn largest_first_with_ties_to_the_lower_index_as_the_sort_gives() {
        let device = Device::flex().autodiff();
        let x = Tensor::<2>::from_floats(
            [[0.5, 2.0, -1.0, 2.0, 0.0], [3.0, 1.0, 4.0, 1.0, 5.0]],
            &device,
        );
        for k in [1, 3, 5] {
            let (values, indices) = top_k(x.clone(), k, 1);
            let (sorted, order) = x.clone().sort_descending_with_indices(1);
            let keep = |t: Tensor<2>| t.slice([0..2, 0..k]).into_data();
            values.into_data().assert_eq(&keep(sorted), true);
            indices
                .into_data()
                .assert_eq(&order.slice([0..2, 0..k]).into_data(), true);
        }
    }

    #[test]
    fn the_values_carry_the_gradient_to_the_entries_they_were_taken_from() {
        let device = Device::flex().autodiff();
        let x =
            Tensor::<2>::from_floats([[0.5, 2.0, -1.0], [3.0, 1.0, 4.0]], &device).require_grad();
        let (values, _) = top_k(x.clone(), 2, 1);
        let weights = Tensor::<2>::from_floats([[1.0, 10.0], [100.0, 1000.0]], &device);
        let grads = (values * weights).sum().backward();
        let expected = TensorData::from([[10.0f32, 1.0, 0.0], [1000.0, 0.0, 100.0]]);
        x.grad(&grads)
            .expect("a gradient")
            .into_data()
            .assert_eq(&expected, true);
    }
}
