//! The linear map on cubecl's tensors: cubek's product ([`crate::kernels::product`]) and
//! burn-cubecl's kernels, launched from inside one fusion operation each.

use burn::backend::TensorMetadata;
use burn::backend::ops::FloatTensorOps;
use burn::tensor::Shape;
use burn_cubecl::CubeBackend;
use burn_cubecl::tensor::CubeTensor;

use super::{AffineBackward, AffineOps, with_last};
use crate::kernels::product::ProductOps;
use crate::rows;

type B = CubeBackend;

impl AffineOps for CubeBackend {
    fn affine(x: CubeTensor, weight: CubeTensor, bias: CubeTensor) -> CubeTensor {
        let [cin, cout] = dims2(&weight);
        let shape = x.shape();
        let rows = B::float_reshape(x, Shape::new([shape.num_elements() / cin, cin]));
        let y = B::float_add(
            B::product(rows, weight),
            B::float_reshape(bias, Shape::new([1, cout])),
        );
        B::float_reshape(y, with_last(&shape, cout))
    }
}

impl AffineBackward for CubeBackend {
    fn affine_backward_x(weight: CubeTensor, grad: CubeTensor) -> CubeTensor {
        let [cin, cout] = dims2(&weight);
        let shape = grad.shape();
        let rows = B::float_reshape(grad, Shape::new([shape.num_elements() / cout, cout]));
        let dx = B::product(rows, B::float_swap_dims(weight, 0, 1));
        B::float_reshape(dx, with_last(&shape, cin))
    }

    /// `G` products of the groups' rows, summed over the groups.
    fn affine_backward_weight(x: CubeTensor, grad: CubeTensor) -> CubeTensor {
        let [x, grad] = [x, grad].map(in_groups);
        let (cin, cout) = (x.shape()[2], grad.shape()[2]);
        let partial = B::product(B::float_swap_dims(x, 1, 2), grad);
        B::float_reshape(B::float_sum_dim(partial, 0), Shape::new([cin, cout]))
    }

    /// Over the rows of each group, then over the groups.
    fn affine_backward_bias(grad: CubeTensor) -> CubeTensor {
        let grad = in_groups(grad);
        let cout = grad.shape()[2];
        let sums = B::float_sum_dim(B::float_sum_dim(grad, 1), 0);
        B::float_reshape(sums, Shape::new([cout]))
    }
}

fn dims2(t: &CubeTensor) -> [usize; 2] {
    let shape = t.shape();
    assert_eq!(shape.num_dims(), 2, "linear: a weight of shape {shape:?}");
    [shape[0], shape[1]]
}

/// `t: [.., C]` as `[G, M, C]`, its rows in [`rows::split`] groups.
fn in_groups(t: CubeTensor) -> CubeTensor {
    let shape = t.shape();
    let c = shape[shape.num_dims() - 1];
    let rows = shape.num_elements() / c;
    let g = rows::split(rows);
    B::float_reshape(t, Shape::new([g, rows / g, c]))
}
