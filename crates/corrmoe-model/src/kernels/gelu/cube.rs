//! GELU on cubecl's tensors: one element-wise kernel forward and one backward.

use burn::backend::TensorMetadata;
use burn_cubecl::CubeBackend;
use burn_cubecl::cubecl;
use burn_cubecl::cubecl::prelude::*;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;

use super::{GeluBackward, GeluOps};
use crate::kernels::cube::{activate, derivative, empty_like, launch};
use crate::layers::Activation;

/// `out = f(x)`.
#[cube(launch)]
fn forward<F: Float>(
    x: &Tensor<F>,
    out: &mut Tensor<F>,
    #[comptime] f: Activation,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    out[ABSOLUTE_POS] = activate::<F>(x[ABSOLUTE_POS], f);
}

/// `out = f'(x) grad`.
#[cube(launch)]
fn backward<F: Float>(
    x: &Tensor<F>,
    grad: &Tensor<F>,
    out: &mut Tensor<F>,
    #[comptime] f: Activation,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    out[ABSOLUTE_POS] = derivative::<F>(x[ABSOLUTE_POS], f) * grad[ABSOLUTE_POS];
}

impl GeluOps for CubeBackend {
    fn gelu_exact(x: CubeTensor) -> CubeTensor {
        let x = into_contiguous(x);
        let out = empty_like(&x, &x.shape());
        launch(
            &x,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                forward::launch(
                    client,
                    count,
                    dim,
                    x.clone().into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    Activation::Gelu,
                    dtype,
                )
            },
        );
        out
    }
}

impl GeluBackward for CubeBackend {
    fn gelu_exact_backward(x: CubeTensor, grad: CubeTensor) -> CubeTensor {
        let [x, grad] = [x, grad].map(into_contiguous);
        assert_eq!(
            x.shape(),
            grad.shape(),
            "gelu backward: a gradient of {:?} for an input of {:?}",
            grad.shape(),
            x.shape()
        );
        let out = empty_like(&x, &x.shape());
        launch(
            &x,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                backward::launch(
                    client,
                    count,
                    dim,
                    x.clone().into_tensor_arg(),
                    grad.clone().into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    Activation::Gelu,
                    dtype,
                )
            },
        );
        out
    }
}
