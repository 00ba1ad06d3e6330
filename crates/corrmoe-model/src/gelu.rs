//! Exact GELU, `x Φ(x)`, with a fast CPU kernel.
//!
//! burn-flex evaluates GELU and its derivative one element at a time on one thread through libm's
//! scalar `erff`. On the flex backend [`gelu`] runs instead a branch-free form that the compiler
//! vectorises, split over rayon's threads (the CPU training step became 13-32 % faster:
//! docs/performance.md); the cubecl backends keep burn's own GELU, which their fusion merges with
//! its neighbours.
//!
//! `Φ` comes from `erfc` (Numerical Recipes' Chebyshev fit, relative error below 1.2e-7 at every
//! argument), so the left tail keeps its relative precision where `1 + erf` cancels to zero.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension, tensor::FloatTensor};
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// GELU in its exact (erf) form, as PyTorch's default: the flex kernel below on the CPU, burn's
/// `gelu` elsewhere.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if x.dtype() == DType::F32 && x.device().without_autodiff() == Device::flex() {
        Tensor::from_dispatch(<Dispatch as GeluOps>::gelu_exact(x.into_dispatch()))
    } else {
        burn::tensor::activation::gelu(x)
    }
}

/// The operation and its derivative, for the backends that have a kernel of their own.
#[backend_extension(Flex, Autodiff)]
pub trait GeluOps: Backend {
    fn gelu_exact(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `grad * d/dx gelu(x)` (by default burn's, which Autodiff differentiates again).
    fn gelu_exact_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu_backward(x, grad)
    }
}

impl GeluOps for Flex {
    fn gelu_exact(x: FlexTensor) -> FlexTensor {
        map_f32(&[x], |out, [xs]| {
            for (y, &x) in out.iter_mut().zip(xs) {
                *y = x * cdf(x);
            }
        })
    }

    fn gelu_exact_backward(x: FlexTensor, grad: FlexTensor) -> FlexTensor {
        map_f32(&[x, grad], |out, [xs, gs]| {
            for ((y, &x), &g) in out.iter_mut().zip(xs).zip(gs) {
                let density = FRAC_1_SQRT_2PI * exp(-0.5 * x * x);
                *y = g * (cdf(x) + x * density);
            }
        })
    }
}

impl<B: Backend + GeluOps, C: CheckpointStrategy> GeluOps for Autodiff<B, C> {
    fn gelu_exact(x: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct GeluExact;

        impl<B: Backend + GeluOps> Backward<B, 1> for GeluExact {
            type State = FloatTensor<B>;

            fn backward(
                self,
                ops: Ops<Self::State, 1>,
                grads: &mut Gradients,
                _: &mut Checkpointer,
            ) {
                let x = ops.state;
                unary::<B, _>(ops.parents, ops.node, grads, |grad| {
                    B::gelu_exact_backward(x, grad)
                });
            }
        }

        let node = x.node();
        let x = x.into_primitive();
        match GeluExact.prepare::<C>([node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(x.clone(), B::gelu_exact(x)),
            OpsKind::UnTracked(prep) => prep.finish(B::gelu_exact(x)),
        }
    }
}

const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

/// A fresh contiguous f32 tensor shaped as the inputs, written by `f` one chunk of 16 Ki
/// elements at a time (the same range of every input beside it) on rayon's threads.
fn map_f32<const N: usize>(
    inputs: &[FlexTensor; N],
    f: impl Fn(&mut [f32], [&[f32]; N]) + Sync,
) -> FlexTensor {
    const CHUNK: usize = 1 << 14;
    let shape = inputs[0].layout().shape().clone();
    let contiguous = inputs.each_ref().map(FlexTensor::to_contiguous);
    let slices = contiguous
        .each_ref()
        .map(|t| t.as_slice::<f32>().expect("gelu: a contiguous f32 tensor"));
    let mut out = vec![0f32; shape.num_elements()];
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(i, chunk)| {
            let start = i * CHUNK;
            f(chunk, slices.map(|s| &s[start..start + chunk.len()]));
        });
    FlexTensor::from_data(TensorData::new(out, shape))
}

/// `Φ(x)` in f32, branch-free but for one select, so that loops over it vectorise.
#[inline(always)]
fn cdf(x: f32) -> f32 {
    // Φ(x) = erfc(-x/√2)/2; erfc(z) = t exp(-z² + P(t)), t = 1/(1 + z/2) for z ≥ 0.
    const P: [f32; 10] = [
        -1.265_512_2,
        1.000_023_7,
        0.374_091_96,
        0.096_784_18,
        -0.186_288_06,
        0.278_868_07,
        -1.135_204,
        1.488_515_9,
        -0.822_152_2,
        0.170_872_77,
    ];
    let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = P.iter().rev().fold(0.0, |acc, &c| acc * t + c);
    let tail = 0.5 * t * exp(p - z * z);
    if x >= 0.0 { 1.0 - tail } else { tail }
}

/// `e^y` for `y < 88` (flushed to 0 below -87): `2^n e^r` with `|r| ≤ ln 2 / 2` and a degree-7
/// Taylor polynomial (error below 6e-9 relative), built from the bits so that it vectorises.
#[inline(always)]
fn exp(y: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer.
    let y = y.max(-87.0);
    let n = (y * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (y - n * LN2_HI) - n * LN2_LO;
    const INV_FACTORIAL: [f32; 8] = [
        1.0,
        1.0,
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
    ];
    let taylor = INV_FACTORIAL.iter().rev().fold(0.0, |acc, &c| acc * r + c);
    // wrapping: an overflow check (debug builds) would keep the loop from vectorising
    taylor * f32::from_bits(((n as i32).wrapping_add(127) as u32) << 23)
}
