//! Exact GELU, `x Φ(x)`, with a fast CPU kernel and the exact derivative on every backend.
//!
//! burn-flex evaluates GELU and its derivative one element at a time on one thread through libm's
//! scalar `erff`. On the flex backend [`gelu`] runs instead a branch-free form that the compiler
//! vectorises, split over rayon's threads (the CPU training step became 13-32 % faster:
//! docs/performance.md). On the cubecl backends it is one fusion operation forward and one
//! backward, with kernels of their own (`cube`): burn's GELU recorded 5 operations of a training
//! step and its backward composed of burn's 11 (burn 0.22's own `gelu_backward` differentiates
//! the tanh approximation, not the erf form it evaluates), and burn-fusion's server takes in
//! every operation one by one. The backward is `g (Φ(x) + x φ(x))`.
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

/// GELU in its exact (erf) form, as PyTorch's default: [`GeluOps`] (the CPU kernel takes f32
/// tensors only; other dtypes there take burn's GELU).
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if x.dtype() != DType::F32 && x.device().without_autodiff() == Device::flex() {
        return burn::tensor::activation::gelu(x);
    }
    Tensor::from_dispatch(<Dispatch as GeluOps>::gelu_exact(x.into_dispatch()))
}

/// The operation, with kernels of its own.
#[backend_extension(
    Flex,
    Cube: cfg(feature = "cube"),
    Fusion: cfg(feature = "cube"),
    Autodiff
)]
pub trait GeluOps: Backend {
    #[fusion(dtype = x, shape = x)]
    fn gelu_exact(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// Its derivative, on the backends under autodiff.
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Fusion: cfg(feature = "cube"))]
pub trait GeluBackward: Backend {
    /// `grad * d/dx gelu(x)`.
    #[fusion(dtype = grad, shape = grad)]
    fn gelu_exact_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;
}

#[cfg(feature = "cube")]
mod cube;

impl GeluOps for Flex {
    fn gelu_exact(x: FlexTensor) -> FlexTensor {
        map_f32(&[x], |out, [xs]| kernel::forward(out, xs))
    }
}

impl GeluBackward for Flex {
    fn gelu_exact_backward(x: FlexTensor, grad: FlexTensor) -> FlexTensor {
        map_f32(&[x, grad], |out, [xs, gs]| kernel::backward(out, xs, gs))
    }
}

impl<B: Backend + GeluOps + GeluBackward, C: CheckpointStrategy> GeluOps for Autodiff<B, C> {
    fn gelu_exact(x: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct GeluExact;

        impl<B: Backend + GeluBackward> Backward<B, 1> for GeluExact {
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

/// The element loops. A release build targets baseline x86-64 (SSE2, no fused multiply-add), so
/// on x86-64 they are compiled a second time for AVX2 + FMA and taken where the CPU has both
/// (2.3 M elements on one thread: forward 12 -> 4.5 ms, backward 19 -> 5-7 ms).
mod kernel {
    /// `out = x Φ(x)`.
    pub fn forward(out: &mut [f32], xs: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if avx2_fma() {
            // SAFETY: the CPU has the features `forward_avx2` is compiled for.
            return unsafe { forward_avx2(out, xs) };
        }
        forward_in::<NATIVE_FMA>(out, xs)
    }

    /// `out = g (Φ(x) + x φ(x))`, the derivative's product with the output gradient.
    pub fn backward(out: &mut [f32], xs: &[f32], gs: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if avx2_fma() {
            // SAFETY: as in `forward`.
            return unsafe { backward_avx2(out, xs, gs) };
        }
        backward_in::<NATIVE_FMA>(out, xs, gs)
    }

    /// Whether the build's own target fuses multiply-adds (aarch64 always does).
    const NATIVE_FMA: bool = cfg!(any(target_arch = "aarch64", target_feature = "fma"));

    #[cfg(target_arch = "x86_64")]
    fn avx2_fma() -> bool {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn forward_avx2(out: &mut [f32], xs: &[f32]) {
        forward_in::<true>(out, xs)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn backward_avx2(out: &mut [f32], xs: &[f32], gs: &[f32]) {
        backward_in::<true>(out, xs, gs)
    }

    /// The loops, with multiply-adds fused (`FMA`) or not: inlined into their callers, so that
    /// they are compiled with the callers' target features.
    #[inline(always)]
    pub(super) fn forward_in<const FMA: bool>(out: &mut [f32], xs: &[f32]) {
        for (y, &x) in out.iter_mut().zip(xs) {
            *y = x * cdf::<FMA>(x);
        }
    }

    #[inline(always)]
    pub(super) fn backward_in<const FMA: bool>(out: &mut [f32], xs: &[f32], gs: &[f32]) {
        const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;
        for ((y, &x), &g) in out.iter_mut().zip(xs).zip(gs) {
            let density = FRAC_1_SQRT_2PI * exp::<FMA>(-0.5 * x * x);
            *y = g * madd::<FMA>(x, density, cdf::<FMA>(x));
        }
    }

    /// `Φ(x)` in f32, branch-free but for one select, so that loops over it vectorise.
    #[inline(always)]
    fn cdf<const FMA: bool>(x: f32) -> f32 {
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
        let p = P.iter().rev().fold(0.0, |acc, &c| madd::<FMA>(acc, t, c));
        let tail = 0.5 * t * exp::<FMA>(p - z * z);
        if x >= 0.0 { 1.0 - tail } else { tail }
    }

    /// `e^y` for `y < 88` (flushed to 0 below -87): `2^n e^r` with `|r| ≤ ln 2 / 2` and a degree-7
    /// Taylor polynomial (error below 6e-9 relative), built from the bits so that it vectorises.
    #[inline(always)]
    fn exp<const FMA: bool>(y: f32) -> f32 {
        const LN2_HI: f32 = 0.693_145_75;
        const LN2_LO: f32 = 1.428_606_8e-6;
        const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer.
        let y = y.max(-87.0);
        // `big`'s low mantissa bits hold n: integer arithmetic on them vectorises where the
        // saturating `n as i32` took a scalar conversion per element
        let big = madd::<FMA>(y, std::f32::consts::LOG2_E, ROUND);
        let n = big - ROUND;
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
        let taylor = INV_FACTORIAL
            .iter()
            .rev()
            .fold(0.0, |acc, &c| madd::<FMA>(acc, r, c));
        // wrapping: an overflow check (debug builds) would keep the loop from vectorising
        let biased = big
            .to_bits()
            .wrapping_sub(ROUND.to_bits())
            .wrapping_add(127);
        taylor * f32::from_bits(biased << 23)
    }

    /// `a b + c`, in one rounding where `FMA` (`mul_add` without the instruction is a libm call).
    #[inline(always)]
    fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
        if FMA { a.mul_add(b, c) } else { a * b + c }
    }
}

#[cfg(test)]
mod tests {
    use super::kernel::{backward_in, forward_in};

    /// The variant a CPU does not take is tested here: both against each other (the integration
    /// test holds the one taken against f64).
    #[test]
    fn fused_and_unfused_loops_agree() {
        let xs: Vec<f32> = (0..24_001).map(|i| -12.0 + i as f32 * 1e-3).collect();
        let gs: Vec<f32> = xs.iter().map(|x| 0.3 - 0.1 * x).collect();
        let run = |fma: bool| {
            let (mut y, mut dx) = (vec![0f32; xs.len()], vec![0f32; xs.len()]);
            if fma {
                forward_in::<true>(&mut y, &xs);
                backward_in::<true>(&mut dx, &xs, &gs);
            } else {
                forward_in::<false>(&mut y, &xs);
                backward_in::<false>(&mut dx, &xs, &gs);
            }
            (y, dx)
        };
        let (fused, plain) = (run(true), run(false));
        for (i, &x) in xs.iter().enumerate() {
            let tol = 1e-6 * (1.0 + x * x);
            let y = (fused.0[i], plain.0[i]);
            assert!(
                (y.0 - y.1).abs() <= tol * y.1.abs().max(1e-30),
                "gelu({x}): {y:?}"
            );
            let dx = (fused.1[i], plain.1[i]);
            assert!((dx.0 - dx.1).abs() <= 1e-6, "gelu'({x}): {dx:?}");
        }
    }
}
