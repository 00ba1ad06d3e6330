//! What the cubecl kernels of every layer share: the activations, their outputs' allocation and
//! their launch.

use burn::backend::cubecl::dtype_to_storage_type;
use burn::tensor::Shape;
use burn_cubecl::cubecl;
use burn_cubecl::cubecl::prelude::*;
use burn_cubecl::ops::numeric::empty_device_contiguous_dtype;
use burn_cubecl::tensor::CubeTensor;

use crate::layers::Activation;

/// A new contiguous tensor of `shape` with `like`'s dtype on its device: the kernels index their
/// outputs as contiguous, and CUDA's default allocation pads rows whose width is not aligned
/// (cubecl's pitched layout; over wgpu every tensor is contiguous).
pub(crate) fn empty_like(like: &CubeTensor, shape: &[usize]) -> CubeTensor {
    empty_device_contiguous_dtype(
        like.client.clone(),
        like.device.clone(),
        Shape::from(shape.to_vec()),
        like.dtype,
    )
}

/// Launches a kernel with one thread per each of `units` on `like`'s client, with its dtype.
pub(crate) fn launch(
    like: &CubeTensor,
    units: usize,
    kernel: impl FnOnce(&cubecl::client::Client, CubeCount, CubeDim, ElemType),
) {
    let client = &like.client;
    let dim = CubeDim::new(client, units);
    let count = cubecl::calculate_cube_count_elemwise(client, units, dim);
    kernel(client, count, dim, dtype_to_storage_type(like.dtype));
}

/// The kernels over whole rows (the layer norm's, flow attention's sums over a head's channels):
/// `LANES` threads to a row, `ROWS` rows to a cube.
pub(crate) const LANES: usize = 32;
pub(crate) const ROWS: usize = 8;

/// Launches a kernel over `rows` whole rows ([`LANES`] threads each, [`ROWS`] to a cube).
pub(crate) fn launch_rows(
    like: &CubeTensor,
    rows: usize,
    kernel: impl FnOnce(&cubecl::client::Client, CubeCount, CubeDim, ElemType),
) {
    let client = &like.client;
    let dim = CubeDim::new_2d(LANES as u32, ROWS as u32);
    let count = cubecl::calculate_cube_count_elemwise(client, rows * LANES, dim);
    kernel(client, count, dim, dtype_to_storage_type(like.dtype));
}

/// `f(v)`.
#[cube]
pub(crate) fn activate<F: Float>(v: F, #[comptime] f: Activation) -> F {
    if comptime!(f == Activation::Relu) {
        F::max(v, F::new(0.0))
    } else if comptime!(f == Activation::Gelu) {
        v * F::new(0.5) * (F::new(1.0) + F::erf(v * F::new(std::f32::consts::FRAC_1_SQRT_2)))
    } else if comptime!(f == Activation::Sigmoid) {
        F::new(1.0) / (F::new(1.0) + F::exp(F::new(0.0) - v))
    } else {
        v
    }
}

/// `f'(v)`; ReLU's is 0 at 0, as burn's.
#[cube]
pub(crate) fn derivative<F: Float>(v: F, #[comptime] f: Activation) -> F {
    if comptime!(f == Activation::Relu) {
        select(v > F::new(0.0), F::new(1.0), F::new(0.0))
    } else if comptime!(f == Activation::Gelu) {
        let cdf = F::new(0.5) * (F::new(1.0) + F::erf(v * F::new(std::f32::consts::FRAC_1_SQRT_2)));
        let pdf = F::exp(F::new(-0.5) * v * v) * F::new(0.398_942_3);
        cdf + v * pdf
    } else if comptime!(f == Activation::Sigmoid) {
        let s = F::new(1.0) / (F::new(1.0) + F::exp(F::new(0.0) - v));
        s * (F::new(1.0) - s)
    } else {
        F::new(1.0)
    }
}
