//! The linear layers' matrix products on cubek's simple cyclic mma routine with multi rows.
//!
//! burn-cubecl 0.22 runs every product on cubek's default routine (simple cyclic cmma) unless
//! built with `autotune`, which tunes a dozen candidates for every distinct product at start-up
//! (docs/performance.md, Autotuning). On an H100 the mma routine with multi rows took 10-29 % less
//! time on the network's six largest products (`bench --products`). [`product`] launches it on the
//! cubecl backends, forward and in both gradients, and cubek's default where it declines (a GPU
//! without tensor cores, a shape it does not tile); the CPU keeps burn's product. Under fusion it
//! is an operation of its own, as burn's products were in this network's step (the same kernel
//! launches). On an H200 the step's products took 63.6 instead of 84.7 ms (docs/performance.md).

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{
    Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::tensor::{Shape, Tensor};

/// `lhs.matmul(rhs)` for `[.., m, k]` and `[.., k, n]` (batch dimensions of 1 broadcast), with
/// the routine above on the cubecl backends.
pub fn product<const D: usize>(lhs: Tensor<D>, rhs: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as ProductOps>::product(
        lhs.into_dispatch(),
        rhs.into_dispatch(),
    ))
}

/// The product, for the backends that launch a routine of their own.
#[backend_extension(
    Flex,
    Cube: cfg(feature = "cube"),
    Fusion: cfg(feature = "cube"),
    Autodiff
)]
pub trait ProductOps: Backend {
    #[fusion(dtype = lhs, shape = product_shape(lhs, rhs))]
    fn product(lhs: FloatTensor<Self>, rhs: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::float_matmul(lhs, rhs)
    }
}

/// The shape of `lhs.matmul(rhs)`: the batch dimensions broadcast, `[m, n]` last (what fusion
/// records for the product's output).
#[cfg(feature = "cube")]
fn product_shape(lhs: &Shape, rhs: &Shape) -> Shape {
    let rank = lhs.num_dims();
    assert_eq!(rank, rhs.num_dims(), "product: {lhs:?} x {rhs:?}");
    assert_eq!(lhs[rank - 1], rhs[rank - 2], "product: {lhs:?} x {rhs:?}");
    let mut dims: Vec<usize> = (0..rank - 2).map(|i| lhs[i].max(rhs[i])).collect();
    dims.extend([lhs[rank - 2], rhs[rank - 1]]);
    Shape::from(dims)
}

impl ProductOps for Flex {}

#[cfg(feature = "cube")]
mod cube;
#[cfg(feature = "cube")]
pub use cube::launch;

impl<B: Backend + ProductOps, C: CheckpointStrategy> ProductOps for Autodiff<B, C> {
    fn product(lhs: FloatTensor<Self>, rhs: FloatTensor<Self>) -> FloatTensor<Self> {
        /// `d lhs = grad rhsᵀ`, `d rhs = lhsᵀ grad`, each summed over the batch dimensions its
        /// operand broadcast along: burn's matmul backward, with the product above.
        #[derive(Debug)]
        struct Product;

        impl<B: Backend + ProductOps> Backward<B, 2> for Product {
            type State = (FloatTensor<B>, FloatTensor<B>);

            fn backward(
                self,
                ops: Ops<Self::State, 2>,
                grads: &mut Gradients,
                _: &mut Checkpointer,
            ) {
                let grad = grads.consume::<B>(&ops.node);
                let (lhs, rhs) = ops.state;
                let (lhs_shape, rhs_shape) = (lhs.shape(), rhs.shape());
                let [node_lhs, node_rhs] = ops.parents;
                if let Some(node) = node_lhs {
                    let d = B::product(grad.clone(), transposed::<B>(rhs));
                    grads.register::<B>(node.id, summed_to::<B>(d, &lhs_shape));
                }
                if let Some(node) = node_rhs {
                    let d = B::product(transposed::<B>(lhs), grad);
                    grads.register::<B>(node.id, summed_to::<B>(d, &rhs_shape));
                }
            }
        }

        let prep = Product.prepare::<C>([lhs.node(), rhs.node()]);
        let (lhs, rhs) = (lhs.into_primitive(), rhs.into_primitive());
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((lhs.clone(), rhs.clone()), B::product(lhs, rhs)),
            OpsKind::UnTracked(prep) => prep.finish(B::product(lhs, rhs)),
        }
    }
}

/// The last two dimensions swapped (a view on every backend).
fn transposed<B: Backend>(t: FloatTensor<B>) -> FloatTensor<B> {
    let rank = t.shape().num_dims();
    B::float_swap_dims(t, rank - 2, rank - 1)
}

/// `grad` summed over the batch dimensions where `shape` has 1 and `grad` more.
fn summed_to<B: Backend>(mut grad: FloatTensor<B>, shape: &Shape) -> FloatTensor<B> {
    for i in 0..shape.num_dims() - 2 {
        if shape[i] == 1 && grad.shape()[i] > 1 {
            grad = B::float_sum_dim(grad, i);
        }
    }
    grad
}
