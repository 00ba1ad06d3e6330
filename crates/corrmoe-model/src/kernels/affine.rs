//! Linear layers, `x W + b`, as one operation of their own forward and one per gradient.
//!
//! burn-flex builds every product's output twice: a zeroed byte vector, then an aligned copy of it
//! (cubecl's `Bytes::from_bytes_vec` copies whatever its controller reports as byte-aligned), both
//! on fresh pages. For the edge layers (`[B N k, 128]`, 9 MB at B = 2, N = 1000) that made one
//! product 13-16 ms where the `gemm` call itself takes 4-6 ms. On flex f32 tensors [`linear`] calls
//! the `gemm` crate (the one burn-flex uses) into a `Vec<f32>` of its own, forward and backward.
//!
//! On the cubecl backends (`cube`) each is one fusion operation that launches
//! [`crate::kernels::product`] and burn-cubecl's kernels itself, the gradients' sums over the rows
//! in two levels (`crate::rows`). Composed of burn's operations ([`in_groups`]), a linear layer
//! recorded 6 operations more forward and 8 more backward (reshapes into groups, the bias spread
//! to them, their gradients), and burn-fusion's server takes in every recorded operation one by
//! one: most of a GPU step's host time (docs/performance.md).

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension, tensor::FloatTensor};
use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::{DType, Shape, Tensor, TensorData};
use rayon::prelude::*;

use crate::kernels::product;
use crate::rows;

#[cfg(feature = "cube")]
mod cube;

/// `layer.forward(x)`, through [`linear`].
pub fn apply<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    linear(x, layer.weight.val(), layer.bias.as_ref().map(Param::val))
}

/// `x W + b` over the last axis of `x: [.., Cin]`, `W: [Cin, Cout]`, `b: [Cout]`: the map's own
/// operations on f32 tensors, [`in_groups`] otherwise.
pub fn linear<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<D> {
    if x.dtype() != DType::F32 {
        let rows = x.shape().num_elements() / weight.dims()[0];
        let g = rows::groups(rows, &x.device());
        return in_groups(x, weight, bias, g);
    }
    // No bias is a zero one (constant: it gets no gradient).
    let bias = bias.unwrap_or_else(|| Tensor::zeros([weight.dims()[1]], &weight.device()));
    Tensor::from_dispatch(<Dispatch as AffineOps>::affine(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
    ))
}

/// `x W + b` in burn's operations, with the rows of `x` in `g` groups ([`rows::groups`] on the GPU
/// backends): a batched product, so that the weight gradient is `g` products summed over the
/// groups and the bias gradient a sum in two levels (burn's `linear` computes both over all rows at
/// once, which the GPU backends run on a few threads).
pub fn in_groups<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
    g: usize,
) -> Tensor<D> {
    let mut dims = x.dims();
    let [cin, cout] = weight.dims();
    let rows = x.shape().num_elements() / cin;
    let y = product::product(x.reshape([g, rows / g, cin]), weight.unsqueeze::<3>());
    let y = match bias {
        Some(b) => y + rows::per_group(b.reshape([1, 1, cout]), g),
        None => y,
    };
    dims[D - 1] = cout;
    y.reshape(dims)
}

/// The map.
#[backend_extension(
    Flex,
    Cube: cfg(feature = "cube"),
    Fusion: cfg(feature = "cube"),
    Autodiff
)]
pub trait AffineOps: Backend {
    #[fusion(dtype = x, shape = with_last(x, weight[1]))]
    fn affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// Its gradients, on the backends under autodiff.
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Fusion: cfg(feature = "cube"))]
pub trait AffineBackward: Backend {
    /// `grad Wᵀ`, the gradient of `x`.
    #[fusion(dtype = grad, shape = with_last(grad, weight[0]))]
    fn affine_backward_x(weight: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `xᵀ grad` over all rows, the gradient of `W`.
    #[fusion(dtype = grad, shape = Shape::new([x[x.num_dims() - 1], grad[grad.num_dims() - 1]]))]
    fn affine_backward_weight(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The sum of `grad`'s rows, the gradient of `b`.
    #[fusion(dtype = grad, shape = Shape::new([grad[grad.num_dims() - 1]]))]
    fn affine_backward_bias(grad: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl AffineOps for Flex {
    fn affine(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        let (x, bias) = (x.to_contiguous(), bias.to_contiguous());
        let (a, w) = (View::rows(&x), View::of(&weight));
        let b = bias.as_slice::<f32>().expect("linear: an f32 bias");
        assert_eq!(
            b.len(),
            w.cols,
            "linear: bias of {} for {} outputs",
            b.len(),
            w.cols
        );
        let mut out = b.repeat(a.rows);
        product(a, w, &mut out, true);
        tensor(out, with_last(x.layout().shape(), w.cols))
    }
}

impl AffineBackward for Flex {
    fn affine_backward_x(weight: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let grad = grad.to_contiguous();
        let (g, w) = (View::rows(&grad), View::of(&weight));
        let mut out = vec![0.0; g.rows * w.rows];
        product(g, w.transposed(), &mut out, false);
        tensor(out, with_last(grad.layout().shape(), w.rows))
    }

    fn affine_backward_weight(x: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (x, grad) = (x.to_contiguous(), grad.to_contiguous());
        let (a, g) = (View::rows(&x), View::rows(&grad));
        let mut out = vec![0.0; a.cols * g.cols];
        product(a.transposed(), g, &mut out, false);
        tensor(out, Shape::new([a.cols, g.cols]))
    }

    fn affine_backward_bias(grad: FlexTensor) -> FlexTensor {
        const ROWS: usize = 256;
        let grad = grad.to_contiguous();
        let cols = View::rows(&grad).cols;
        let g = grad.as_slice::<f32>().expect("linear: an f32 gradient");
        // Partial sums over fixed chunks, added in order: the same result on any thread count.
        let partials: Vec<Vec<f32>> = g
            .par_chunks(cols * ROWS)
            .map(|rows| column_sums(rows, cols))
            .collect();
        let mut sum = vec![0.0f32; cols];
        for p in &partials {
            sum.iter_mut().zip(p).for_each(|(s, &v)| *s += v);
        }
        tensor(sum, Shape::new([cols]))
    }
}

impl<B: Backend + AffineOps + AffineBackward, C: CheckpointStrategy> AffineOps for Autodiff<B, C> {
    fn affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Affine;

        impl<B: Backend + AffineBackward> Backward<B, 3> for Affine {
            type State = (FloatTensor<B>, FloatTensor<B>);

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                _: &mut Checkpointer,
            ) {
                let grad = grads.consume::<B>(&ops.node);
                let (x, weight) = ops.state;
                let [node_x, node_weight, node_bias] = ops.parents;
                if let Some(node) = node_x {
                    grads.register::<B>(node.id, B::affine_backward_x(weight, grad.clone()));
                }
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, B::affine_backward_weight(x, grad.clone()));
                }
                if let Some(node) = node_bias {
                    grads.register::<B>(node.id, B::affine_backward_bias(grad));
                }
            }
        }

        let prep = Affine.prepare::<C>([x.node(), weight.node(), bias.node()]);
        let (x, weight, bias) = (
            x.into_primitive(),
            weight.into_primitive(),
            bias.into_primitive(),
        );
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                prep.finish((x.clone(), weight.clone()), B::affine(x, weight, bias))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::affine(x, weight, bias)),
        }
    }
}

/// A strided f32 matrix within a slice (a flex tensor's storage, or a kernel's own rows).
#[derive(Clone, Copy)]
pub(crate) struct View<'a> {
    data: &'a [f32],
    offset: usize,
    rows: usize,
    cols: usize,
    row_stride: isize,
    col_stride: isize,
}

impl<'a> View<'a> {
    /// A 2-D tensor as it lies in memory (a slice or a transposed view needs no copy).
    fn of(t: &'a FlexTensor) -> Self {
        let layout = t.layout();
        let (rows, cols, row_stride, col_stride) =
            layout.as_2d_strides().expect("linear: a 2-D weight");
        let data = t.storage::<f32>();
        Self::checked(
            data,
            layout.start_offset(),
            rows,
            cols,
            row_stride,
            col_stride,
        )
    }

    /// `rows × cols` values, row after row.
    pub(crate) fn dense(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(
            data.len(),
            rows * cols,
            "a {rows} × {cols} matrix of {}",
            data.len()
        );
        Self::checked(data, 0, rows, cols, cols as isize, 1)
    }

    /// A contiguous tensor `[.., C]` as the matrix of its rows.
    fn rows(t: &'a FlexTensor) -> Self {
        let layout = t.layout();
        assert!(layout.is_contiguous(), "linear: rows of a strided tensor");
        let dims = layout.shape();
        let cols = dims[dims.num_dims() - 1];
        let rows = layout.num_elements() / cols.max(1);
        Self::checked(
            t.storage(),
            layout.start_offset(),
            rows,
            cols,
            cols as isize,
            1,
        )
    }

    /// Within bounds by construction: `gemm` reads through raw pointers.
    fn checked(
        data: &'a [f32],
        offset: usize,
        rows: usize,
        cols: usize,
        row_stride: isize,
        col_stride: isize,
    ) -> Self {
        assert!(
            row_stride >= 0 && col_stride >= 0,
            "a view with negative strides"
        );
        let last = (rows.saturating_sub(1)) * row_stride as usize
            + (cols.saturating_sub(1)) * col_stride as usize;
        assert!(
            rows * cols == 0 || offset + last < data.len(),
            "a view beyond its storage"
        );
        Self {
            data,
            offset,
            rows,
            cols,
            row_stride,
            col_stride,
        }
    }

    pub(crate) fn transposed(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }
}

/// `out = a b`, or `out += a b` with `accumulate`; `out` is row-major `[a.rows, b.cols]`. Large
/// products run on rayon's threads (each output element by one thread: deterministic).
pub(crate) fn product(a: View, b: View, out: &mut [f32], accumulate: bool) {
    const PARALLEL_FROM: usize = 192 * 192 * 192; // burn-flex's threshold
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(k, b.rows, "a product of [{m}, {k}] and [{}, {n}]", b.rows);
    assert_eq!(
        out.len(),
        m * n,
        "an output of {} for [{m}, {n}]",
        out.len()
    );
    if m * n * k == 0 {
        return;
    }
    let parallelism = match m * n * k >= PARALLEL_FROM {
        true => gemm::Parallelism::Rayon(0),
        false => gemm::Parallelism::None,
    };
    // SAFETY: `View::checked` keeps every element of `a` and `b` inside its storage and `out`
    // holds m × n elements at unit column stride and row stride n.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr().add(a.offset),
            a.col_stride,
            a.row_stride,
            b.data.as_ptr().add(b.offset),
            b.col_stride,
            b.row_stride,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// The sums of the columns of rows of `width`.
pub(crate) fn column_sums(rows: &[f32], width: usize) -> Vec<f32> {
    let mut sum = vec![0f32; width];
    for row in rows.chunks_exact(width) {
        sum.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
    }
    sum
}

/// `shape` with its last dimension `last`.
fn with_last(shape: &Shape, last: usize) -> Shape {
    let mut dims = shape.to_vec();
    *dims.last_mut().expect("linear: a tensor of rank 0") = last;
    Shape::from(dims)
}

fn tensor(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}
