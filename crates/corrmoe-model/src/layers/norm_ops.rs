//! The network's normalisations in training, each one operation with a backward of its own.
//!
//! Composed of burn operations, autodiff differentiates every step of a norm separately: the
//! batch norm of the instance norm records 122 tensor operations per layer in a training step
//! (47 forward, 75 backward, counted by burn-fusion's observer), a batch norm 100, a layer norm
//! 54, and a GPU step's host time is mostly burn-fusion's server handling operations one by one
//! (docs/performance.md, the norms' own backward).
//! In closed form each gradient is two reductions and one element-wise pass over the input:
//!
//! - batch norm, `x̂ = (x - μ) σ⁻¹` over the rows and `y = γ x̂ + β`:
//!   `dβ = Σ dy`, `dγ = Σ dy x̂`, `dx = γ σ⁻¹ (dy - mean dy - x̂ mean(dy x̂))`;
//! - layer norm, the same over each row's channels with `g = γ dy` in place of `γ dy`;
//! - the batch norm of the instance norm, `z = (x - μ) s` per sample and channel (`s = 1 /
//!   sqrt(v + eps)`, `r = v s²` its variance), `σ⁻¹ = 1 / sqrt(mean_b r + bn_eps)` (its mean is zero
//!   by construction), `y = γ σ⁻¹ z + β`: `dβ = Σ dy`, `dγ = σ⁻¹ Σ dy z` and
//!   `dx = s γ σ⁻¹ (dy - m₁ - z (m₂ + k (1 - r)))`, with `m₁`, `m₂` the means of `dy` and `dy z` over
//!   a sample's entries and `k = σ⁻² mean_b m₂`: the batch norm's backward followed by the instance
//!   norm's, their constant terms cancelled.
//!
//! Inputs come with their rows in groups (`crate::rows`), and every sum over rows is taken in two
//! levels. The flex backend runs burn's operations (the default bodies below). On the cubecl
//! backends each norm over rows (a batch norm with the channels last, the batch norm of the
//! instance norm) is one fusion operation forward and one backward ([`RowNormOps`], kernels of
//! their own in [`cube`]), with the activation that follows it and the update of its running
//! estimates inside: composed of burn's operations a batch norm recorded 57 operations of a
//! training step, the batch norm of the instance norm 76, and a GELU after either 16 more. The
//! layer norm is one operation each way there too ([`LayerNormOps`]; 44 composed). The batch norm
//! over axis 1 keeps burn's operations, which fusion merges with their neighbours.

use burn::backend::Dispatch;
use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{
    Autodiff, Backend, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::tensor::{Shape, Tensor};

use super::Activation;

#[cfg(feature = "cube")]
mod cube;

/// Batch norm with batch statistics of `x: [B, C, L]` (the channels on axis 1), with the batch
/// mean and biased variance `[C]`, without gradient: [`NormOps::batch_norm_axis1`].
pub fn batch_norm_axis1(
    x: Tensor<3>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    eps: f64,
) -> (Tensor<3>, Tensor<1>, Tensor<1>) {
    let (y, mean, var) = <Dispatch as NormOps>::batch_norm_axis1(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        eps,
    );
    (
        Tensor::from_dispatch(y),
        Tensor::from_dispatch(mean),
        Tensor::from_dispatch(var),
    )
}

/// Layer norm over the channels of `x: [.., C]`, its rows in `groups` groups:
/// [`NormOps::layer_norm`].
pub fn layer_norm<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    eps: f64,
    groups: usize,
) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as NormOps>::layer_norm(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        eps,
        groups,
    ))
}

/// `norm` of `x: [B, .., C]` (the instance norm's samples first) or `[.., C]` with batch
/// statistics, and the running mean and variance `[C]` updated with them (without gradient):
/// [`NormOps::row_norm`].
pub fn row_norm<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    running: [Tensor<1>; 2],
    norm: RowNorm,
) -> (Tensor<D>, [Tensor<1>; 2]) {
    let [mean, var] = running.map(Tensor::into_dispatch);
    let (y, mean, var) = <Dispatch as NormOps>::row_norm(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        mean,
        var,
        norm,
    );
    let running = [mean, var].map(Tensor::from_dispatch);
    (Tensor::from_dispatch(y), running)
}

/// The operations, for every backend the network runs on.
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Autodiff)]
pub trait NormOps: Backend {
    /// Batch norm with batch statistics of `x: [B, C, L]`, `gamma` and `beta: [C]`: the output,
    /// and the batch mean and biased variance `[C]` (for the running estimates; they carry no
    /// gradient).
    fn batch_norm_axis1(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let f = Axis1::<Self>::new(x, gamma, beta, eps);
        (f.y, f.mean, f.var)
    }

    /// Layer norm over the channels of `x: [.., C]` (its rows in `groups` groups), `gamma` and
    /// `beta: [C]`.
    fn layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        groups: usize,
    ) -> FloatTensor<Self> {
        layer_composed::<Self>(x, gamma, beta, eps, groups).0
    }

    /// `norm` of `x` ([`RowNorm`] says how its rows are grouped), `gamma`, `beta` and the
    /// running estimates `[C]`: the output and the updated estimates (no gradient).
    fn row_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        running_mean: FloatTensor<Self>,
        running_var: FloatTensor<Self>,
        norm: RowNorm,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let f = rows_composed::<Self>(x, gamma, beta, running_mean, running_var, norm);
        (f.y, f.running_mean, f.running_var)
    }
}

impl NormOps for Flex {}

#[cfg(feature = "cube")]
impl NormOps for burn::backend::Cube {}

/// A norm over the rows of `x: [B, .., C]` (the instance norm's) or `[.., C]` (the batch norm's),
/// the activation after it, and how its running estimates follow the batch's.
///
/// Inside the operation `x` is seen as `[B, G, M, C]`: each sample's rows in `groups` groups of
/// `M` (`B` is 1 for the batch norm), so that callers record no reshapes around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowNorm {
    /// `Some(eps)`: the instance norm over each sample's rows (no affine parameters) before the
    /// batch norm; `None`: the batch norm alone, over all rows.
    pub instance_eps: Option<f64>,
    /// The groups a sample's rows are summed in (`crate::rows`); they divide its rows.
    pub groups: usize,
    pub eps: f64,
    /// The running estimates' step towards the batch's (unbiased) statistics.
    pub momentum: f64,
    /// Applied to the norm's output: [`Activation::Identity`] on the flex backend, whose GELU has
    /// a kernel of its own (`crate::gelu`).
    pub then: Activation,
}

impl RowNorm {
    /// `[B, G, M, C]`, the shape `x` is seen as (its rows in groups).
    fn grouped_dims(self, shape: &Shape) -> [usize; 4] {
        let dims = shape.num_dims();
        assert!(dims >= 2, "a norm's input of {shape:?}");
        let c = shape[dims - 1];
        let b = match self.instance_eps {
            Some(_) => shape[0],
            None => 1,
        };
        let rows = shape.num_elements() / (b * c);
        let g = self.groups;
        assert!(
            g > 0 && rows.is_multiple_of(g),
            "a norm over {rows} rows in {g} groups"
        );
        [b, g, rows / g, c]
    }

    /// `x` as `[B, G, M, C]`.
    fn grouped<B: Backend>(self, x: FloatTensor<B>) -> FloatTensor<B> {
        let dims = self.grouped_dims(&x.shape());
        B::float_reshape(x, Shape::new(dims))
    }

    /// A statistic per sample and channel, `[B, 1, 1, C]`, as a fusion operation's output.
    #[cfg(feature = "cube")]
    fn statistic_spec(
        self,
        x: &burn::backend::fusion::custom::TensorSpec,
    ) -> burn::backend::fusion::custom::TensorSpec {
        let [b, _, _, c] = self.grouped_dims(&x.shape);
        burn::backend::fusion::custom::TensorSpec::new(Shape::new([b, 1, 1, c]), x.dtype)
    }

    /// The running estimates moved towards the batch mean (`None`: zero) and biased variance
    /// `[C]` over `rows` rows (the variance unbiased, as PyTorch does).
    fn track<B: Backend>(
        self,
        running: [FloatTensor<B>; 2],
        (mean, var): (Option<FloatTensor<B>>, FloatTensor<B>),
        rows: usize,
    ) -> [FloatTensor<B>; 2] {
        let unbias = rows as f64 / (rows.max(2) - 1) as f64;
        let m = self.momentum;
        let [rm, rv] = running.map(|t| B::float_mul_scalar(t, (1.0 - m).into()));
        let rm = match mean {
            Some(mean) => B::float_add(rm, B::float_mul_scalar(mean, m.into())),
            None => rm,
        };
        [
            rm,
            B::float_add(rv, B::float_mul_scalar(var, (m * unbias).into())),
        ]
    }
}

/// The norms over rows in training, forward and backward, on the backends under autodiff. `mean`
/// and `var` are `x`'s mean and biased variance per sample and channel, `[B, 1, 1, C]`, `a` and
/// `b` the factors of `x` before the activation (`a x + b`, `[B, 1, 1, C]`).
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Fusion: cfg(feature = "cube"))]
pub trait RowNormOps: Backend {
    /// `norm` of `x` with `gamma`, `beta` and the running estimates `[C]`: `(y, mean, var, a,
    /// b, running_mean, running_var)`, the statistics and factors `[B, 1, 1, C]`.
    #[fusion(meta = |x, gamma, _beta, _rm, _rv, norm| (
        x.clone(),
        norm.statistic_spec(x),
        norm.statistic_spec(x),
        norm.statistic_spec(x),
        norm.statistic_spec(x),
        gamma.clone(),
        gamma.clone(),
    ))]
    #[allow(clippy::type_complexity)]
    fn row_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        running_mean: FloatTensor<Self>,
        running_var: FloatTensor<Self>,
        norm: RowNorm,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let f = rows_composed::<Self>(x, gamma, beta, running_mean, running_var, norm);
        let s = f.saved;
        (f.y, s.mean, s.var, s.a, s.b, f.running_mean, f.running_var)
    }

    /// The gradients of `x`, `gamma` and `beta` for the output's gradient `dy`.
    #[fusion(meta = |_x, _mean, _var, _a, _b, gamma, dy, _norm| (
        dy.clone(),
        gamma.clone(),
        gamma.clone(),
    ))]
    #[allow(clippy::too_many_arguments)]
    fn row_norm_backward(
        x: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        var: FloatTensor<Self>,
        _a: FloatTensor<Self>,
        _b: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        norm: RowNorm,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        rows_backward_composed::<Self>(x, mean, var, gamma, dy, norm)
    }
}

impl RowNormOps for Flex {}

/// A statistic per row of `x: [.., C]` as a fusion operation's output, `[.., 1]`.
#[cfg(feature = "cube")]
fn row_spec(
    x: &burn::backend::fusion::custom::TensorSpec,
) -> burn::backend::fusion::custom::TensorSpec {
    let mut dims = x.shape.clone();
    *dims.last_mut().expect("a layer norm's input has channels") = 1;
    burn::backend::fusion::custom::TensorSpec::new(dims, x.dtype)
}

/// A norm over rows' forward: its output, what its backward keeps, the updated running estimates.
struct Rows<B: Backend> {
    y: FloatTensor<B>,
    saved: RowsSaved<B>,
    running_mean: FloatTensor<B>,
    running_var: FloatTensor<B>,
}

/// The forward in burn's operations, without an activation (the flex backend's: [`RowNorm`]).
fn rows_composed<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    beta: FloatTensor<B>,
    running_mean: FloatTensor<B>,
    running_var: FloatTensor<B>,
    norm: RowNorm,
) -> Rows<B> {
    assert_eq!(
        norm.then,
        Activation::Identity,
        "a norm's burn operations take no activation"
    );
    let shape = x.shape();
    let x = norm.grouped::<B>(x);
    let [b, g, m, c] = dims::<B, 4>(&x);
    let per_channel = Shape::new([1, 1, 1, c]);
    let channels = Shape::new([c]);
    let mean = mean_rows::<B>(x.clone());
    let centred = B::float_sub(x.clone(), mean.clone());
    let var = mean_rows::<B>(B::float_mul(centred.clone(), centred));
    // `a`, and the batch statistics the running estimates follow
    let (a, batch) = match norm.instance_eps {
        None => {
            assert_eq!(b, 1, "batch norm over rows: {b} samples, not 1");
            let a = B::float_mul(
                B::float_reshape(gamma.clone(), per_channel.clone()),
                inverse_sqrt::<B>(var.clone(), norm.eps),
            );
            let [mean, var] = [&mean, &var].map(|t| B::float_reshape(t.clone(), channels.clone()));
            (a, (Some(mean), var))
        }
        Some(eps) => {
            // after the instance norm each sample and channel has mean 0 and variance r = v s²
            // (s = 1 / sqrt(v + eps)): r = 1 - eps s²
            let s = inverse_sqrt::<B>(var.clone(), eps);
            let one_minus_r = B::float_mul_scalar(B::float_mul(s.clone(), s.clone()), eps.into());
            let r = B::float_add_scalar(B::float_neg(one_minus_r), 1.0.into());
            let batch_var = B::float_mean_dim(r, 0); // [1,1,1,C]
            let gain = B::float_mul(
                B::float_reshape(gamma.clone(), per_channel.clone()),
                inverse_sqrt::<B>(batch_var.clone(), norm.eps),
            );
            (
                B::float_mul(s, gain),
                (None, B::float_reshape(batch_var, channels)),
            )
        }
    };
    let shift = B::float_sub(
        B::float_reshape(beta, per_channel),
        B::float_mul(mean.clone(), a.clone()),
    );
    let y = B::float_add(B::float_mul(x.clone(), a.clone()), shift.clone());
    let [running_mean, running_var] =
        norm.track::<B>([running_mean, running_var], batch, b * g * m);
    Rows {
        y: B::float_reshape(y, shape),
        saved: RowsSaved {
            x,
            mean,
            var,
            a,
            b: shift,
            gamma,
            norm,
        },
        running_mean,
        running_var,
    }
}

/// The backward in burn's operations: with `x̂` the batch norm's normalised input (or the instance
/// norm `z`), `dβ = Σ dy`, `dγ = σ⁻¹ Σ dy z` (`Σ dy x̂`) and `dx` as the module's doc says.
fn rows_backward_composed<B: Backend>(
    x: FloatTensor<B>,
    mean: FloatTensor<B>,
    var: FloatTensor<B>,
    gamma: FloatTensor<B>,
    dy: FloatTensor<B>,
    norm: RowNorm,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    assert_eq!(
        norm.then,
        Activation::Identity,
        "a norm's burn operations take no activation"
    );
    let shape = x.shape();
    let [x, dy] = [x, dy].map(|t| norm.grouped::<B>(t));
    let [b, g, m, c] = dims::<B, 4>(&x);
    let entries = (g * m) as f64;
    let gamma = B::float_reshape(gamma, Shape::new([1, 1, 1, c]));
    let centred = B::float_sub(x, mean);
    let mean_entries = |t| B::float_div_scalar(t, entries.into());
    let (dx, d_gamma, d_beta) = match norm.instance_eps {
        None => {
            let inv_std = inverse_sqrt::<B>(var, norm.eps);
            let normed = B::float_mul(centred, inv_std.clone());
            let d_gamma = sum_rows::<B>(B::float_mul(dy.clone(), normed.clone()));
            let d_beta = sum_rows::<B>(dy.clone());
            let m1 = mean_entries(d_beta.clone());
            let m2 = mean_entries(d_gamma.clone());
            let inner = B::float_sub(B::float_sub(dy, m1), B::float_mul(normed, m2));
            (
                B::float_mul(inner, B::float_mul(gamma, inv_std)),
                d_gamma,
                d_beta,
            )
        }
        Some(eps) => {
            let s = inverse_sqrt::<B>(var, eps);
            let one_minus_r = B::float_mul_scalar(B::float_mul(s.clone(), s.clone()), eps.into());
            let r = B::float_add_scalar(B::float_neg(one_minus_r.clone()), 1.0.into());
            let sigma_inv = inverse_sqrt::<B>(B::float_mean_dim(r, 0), norm.eps);
            let z = B::float_mul(centred, s.clone());
            let s1 = sum_rows::<B>(dy.clone()); // entries m₁, [B,1,1,C]
            let s2 = sum_rows::<B>(B::float_mul(dy.clone(), z.clone())); // entries m₂
            let d_beta = B::float_sum_dim(s1.clone(), 0);
            let d_gamma = B::float_sum_dim(B::float_mul(s2.clone(), sigma_inv.clone()), 0);
            // k = σ⁻² mean_b m₂ = σ⁻¹ dγ / (B entries)
            let k = B::float_mul_scalar(
                B::float_mul(d_gamma.clone(), sigma_inv.clone()),
                (1.0 / (b as f64 * entries)).into(),
            );
            let q = B::float_add(mean_entries(s2), B::float_mul(k, one_minus_r));
            let scale = B::float_mul(s, B::float_mul(gamma, sigma_inv));
            let inner = B::float_sub(B::float_sub(dy, mean_entries(s1)), B::float_mul(z, q));
            (B::float_mul(inner, scale), d_gamma, d_beta)
        }
    };
    let per_channel = Shape::new([c]);
    (
        B::float_reshape(dx, shape),
        B::float_reshape(d_gamma, per_channel.clone()),
        B::float_reshape(d_beta, per_channel),
    )
}

/// What a norm over rows keeps for its backward: its input (its normalised form is recomputed
/// inside the backward's passes), the statistics, the factors before the activation and `γ`.
#[derive(Debug, Clone)]
struct RowsSaved<B: Backend> {
    x: FloatTensor<B>,
    mean: FloatTensor<B>,
    var: FloatTensor<B>,
    a: FloatTensor<B>,
    b: FloatTensor<B>,
    gamma: FloatTensor<B>,
    norm: RowNorm,
}

impl<B: RowNormOps> Gradient<B> for RowsSaved<B> {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3] {
        let s = self;
        let (dx, d_gamma, d_beta) =
            B::row_norm_backward(s.x, s.mean, s.var, s.a, s.b, s.gamma, dy, s.norm);
        [dx, d_gamma, d_beta]
    }
}

/// The batch norm over axis 1's forward: its output, statistics `[C]`, and what its backward
/// needs.
struct Axis1<B: Backend> {
    y: FloatTensor<B>,
    mean: FloatTensor<B>,
    var: FloatTensor<B>,
    saved: Axis1Saved<B>,
}

/// `x̂`, the variance and `γ`.
///
/// What is kept comes out of a reduction (or is a parameter): `σ⁻¹` is recomputed from the
/// variance inside each element-wise pass. A small tensor kept from a pass over the rows is
/// written there from every thread to the same few addresses (burn-cubecl-fusion 0.22 fuses its
/// operations into the pass and writes a fused block's outputs at every element of the block), as
/// are a pass's small outputs: a parameter's gradient comes out of a reduction too.
#[derive(Debug, Clone)]
struct Axis1Saved<B: Backend> {
    normed: FloatTensor<B>,
    var: FloatTensor<B>,
    gamma: FloatTensor<B>,
    eps: f64,
}

/// `[1, C, 1]`, a per-channel tensor against `x: [B, C, L]`.
fn axis1(c: usize) -> Shape {
    Shape::new([1, c, 1])
}

impl<B: Backend> Axis1<B> {
    /// A batch norm of `x: [B, C, L]` with the channels on axis 1.
    fn new(x: FloatTensor<B>, gamma: FloatTensor<B>, beta: FloatTensor<B>, eps: f64) -> Self {
        let c = dims::<B, 3>(&x)[1];
        let mean_over = |t| B::float_mean_dim(B::float_mean_dim(t, 2), 0);
        let mean = mean_over(x.clone());
        let centred = B::float_sub(x, mean.clone());
        let var = mean_over(B::float_mul(centred.clone(), centred.clone()));
        let normed = B::float_mul(centred, inverse_sqrt::<B>(var.clone(), eps));
        let y = B::float_add(
            B::float_mul(normed.clone(), B::float_reshape(gamma.clone(), axis1(c))),
            B::float_reshape(beta, axis1(c)),
        );
        let per_channel = |t| B::float_reshape(t, Shape::new([c]));
        Self {
            y,
            mean: per_channel(mean),
            var: per_channel(var.clone()),
            saved: Axis1Saved {
                normed,
                var,
                gamma,
                eps,
            },
        }
    }
}

impl<B: Backend> Gradient<B> for Axis1Saved<B> {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3] {
        let [b, c, l] = dims::<B, 3>(&dy);
        let shared = (b * l) as f64;
        let sum_shared = |t| B::float_sum_dim(B::float_sum_dim(t, 2), 0);
        let d_gamma = sum_shared(B::float_mul(dy.clone(), self.normed.clone()));
        let d_beta = sum_shared(dy.clone());
        let scale = B::float_mul(
            B::float_reshape(self.gamma, axis1(c)),
            inverse_sqrt::<B>(self.var, self.eps),
        );
        let m1 = B::float_div_scalar(d_beta.clone(), shared.into());
        let m2 = B::float_div_scalar(d_gamma.clone(), shared.into());
        let inner = B::float_sub(B::float_sub(dy, m1), B::float_mul(self.normed, m2));
        let per_channel = Shape::new([c]);
        [
            B::float_mul(inner, scale),
            B::float_reshape(d_gamma, per_channel.clone()),
            B::float_reshape(d_beta, per_channel),
        ]
    }
}

/// The layer norm in training, forward and backward, on the backends under autodiff: `x: [.., C]`
/// with its rows in `groups` groups (for the parameters' gradients), `mean` and `rstd` (`1 /
/// sqrt(var + eps)`) per row, `[.., 1]`.
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Fusion: cfg(feature = "cube"))]
pub trait LayerNormOps: Backend {
    /// `(y, mean, rstd)`.
    #[fusion(meta = |x, _gamma, _beta, _eps, _groups| (x.clone(), row_spec(x), row_spec(x)))]
    fn layer_norm_rows(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        groups: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        layer_composed::<Self>(x, gamma, beta, eps, groups)
    }

    /// The gradients of `x`, `gamma` and `beta` for the output's gradient `dy`: with `g = γ dy`,
    /// `dx = rstd (g - mean g - x̂ mean(g x̂))` over each row's channels.
    #[fusion(meta = |_x, _mean, _rstd, gamma, dy, _groups| (
        dy.clone(),
        gamma.clone(),
        gamma.clone(),
    ))]
    fn layer_norm_backward(
        x: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        rstd: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        groups: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        layer_backward_composed::<Self>(x, mean, rstd, gamma, dy, groups)
    }
}

impl LayerNormOps for Flex {}

/// `x: [.., C]` as `[G, M, C]`, its rows in `groups` groups.
fn in_row_groups<B: Backend>(x: FloatTensor<B>, groups: usize) -> FloatTensor<B> {
    let shape = x.shape();
    let c = shape[shape.num_dims() - 1];
    let rows = shape.num_elements() / c;
    assert!(
        groups > 0 && rows.is_multiple_of(groups),
        "a layer norm over {rows} rows in {groups} groups"
    );
    B::float_reshape(x, Shape::new([groups, rows / groups, c]))
}

/// The layer norm's forward in burn's operations (the flex backend's).
fn layer_composed<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    beta: FloatTensor<B>,
    eps: f64,
    groups: usize,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let shape = x.shape();
    let x = in_row_groups::<B>(x, groups);
    let c = dims::<B, 3>(&x)[2];
    let mean = B::float_mean_dim(x.clone(), 2);
    let centred = B::float_sub(x, mean.clone());
    let rstd = inverse_sqrt::<B>(
        B::float_mean_dim(B::float_mul(centred.clone(), centred.clone()), 2),
        eps,
    );
    let channels = Shape::new([1, 1, c]);
    let y = B::float_add(
        B::float_mul(
            B::float_mul(centred, rstd.clone()),
            B::float_reshape(gamma, channels.clone()),
        ),
        B::float_reshape(beta, channels),
    );
    let mut stats: Vec<usize> = (0..shape.num_dims()).map(|i| shape[i]).collect();
    stats[shape.num_dims() - 1] = 1;
    let stats = Shape::from(stats);
    (
        B::float_reshape(y, shape),
        B::float_reshape(mean, stats.clone()),
        B::float_reshape(rstd, stats),
    )
}

/// The layer norm's backward in burn's operations: `dβ = Σ dy`, `dγ = Σ dy x̂` over all rows (a
/// group's, then the groups'), `dx` as [`LayerNormOps::layer_norm_backward`] says.
fn layer_backward_composed<B: Backend>(
    x: FloatTensor<B>,
    mean: FloatTensor<B>,
    rstd: FloatTensor<B>,
    gamma: FloatTensor<B>,
    dy: FloatTensor<B>,
    groups: usize,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let shape = x.shape();
    let [x, mean, rstd, dy] = [x, mean, rstd, dy].map(|t| in_row_groups::<B>(t, groups));
    let c = dims::<B, 3>(&x)[2];
    let normed = B::float_mul(B::float_sub(x, mean), rstd.clone());
    let sum_rows =
        |t| B::float_reshape(B::float_sum_dim(B::float_sum_dim(t, 1), 0), Shape::new([c]));
    let d_gamma = sum_rows(B::float_mul(dy.clone(), normed.clone()));
    let d_beta = sum_rows(dy.clone());
    let g = B::float_mul(dy, B::float_reshape(gamma, Shape::new([1, 1, c])));
    let m1 = B::float_mean_dim(g.clone(), 2);
    let m2 = B::float_mean_dim(B::float_mul(g.clone(), normed.clone()), 2);
    let inner = B::float_sub(B::float_sub(g, m1), B::float_mul(normed, m2));
    (
        B::float_reshape(B::float_mul(inner, rstd), shape),
        d_gamma,
        d_beta,
    )
}

/// What the layer norm keeps for its backward: its input, its statistics per row, `γ` and the
/// groups of its rows.
#[derive(Debug, Clone)]
struct LayerSaved<B: Backend> {
    x: FloatTensor<B>,
    mean: FloatTensor<B>,
    rstd: FloatTensor<B>,
    gamma: FloatTensor<B>,
    groups: usize,
}

impl<B: LayerNormOps> Gradient<B> for LayerSaved<B> {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3] {
        let s = self;
        let (dx, d_gamma, d_beta) =
            B::layer_norm_backward(s.x, s.mean, s.rstd, s.gamma, dy, s.groups);
        [dx, d_gamma, d_beta]
    }
}

/// How a saved forward gives the gradients of the operation's three inputs (`x`, `gamma`,
/// `beta`) for the output's gradient `dy`.
trait Gradient<B: Backend>: Clone + Send + std::fmt::Debug + 'static {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3];
}

/// The autodiff step of a norm: its saved forward's [`Gradient`] to the three inputs.
#[derive(Debug)]
struct Step<S>(std::marker::PhantomData<S>);

impl<B: Backend, S: Gradient<B>> Backward<B, 3> for Step<S> {
    type State = S;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<B>(&ops.node);
        for (parent, grad) in ops.parents.into_iter().zip(ops.state.backward(dy)) {
            if let Some(node) = parent {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

/// Runs `forward` on the inner backend's `x`, `gamma` and `beta`, and records its output `y` with
/// the saved state for the backward; `forward` returns `(y, saved, statistics)`.
fn tracked<B: Backend, C: CheckpointStrategy, S: Gradient<B>, T>(
    inputs: [FloatTensor<Autodiff<B, C>>; 3],
    forward: impl FnOnce([FloatTensor<B>; 3]) -> (FloatTensor<B>, S, T),
) -> (FloatTensor<Autodiff<B, C>>, T) {
    let prep =
        Step::<S>(std::marker::PhantomData).prepare::<C>(inputs.each_ref().map(|t| t.node()));
    let (y, saved, stats) = forward(inputs.map(|t| t.into_primitive()));
    let y = match prep.compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(saved, y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    (y, stats)
}

impl<B: RowNormOps + LayerNormOps, C: CheckpointStrategy> NormOps for Autodiff<B, C> {
    fn batch_norm_axis1(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (y, (mean, var)) = tracked::<B, C, _, _>([x, gamma, beta], |[x, gamma, beta]| {
            let f = Axis1::<B>::new(x, gamma, beta, eps);
            (f.y, Saved::Axis1(f.saved), (f.mean, f.var))
        });
        (y, constant::<B, C>(mean), constant::<B, C>(var))
    }

    fn layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        groups: usize,
    ) -> FloatTensor<Self> {
        tracked::<B, C, _, _>([x, gamma, beta], |[x, gamma, beta]| {
            let (y, mean, rstd) = B::layer_norm_rows(x.clone(), gamma.clone(), beta, eps, groups);
            let saved = LayerSaved {
                x,
                mean,
                rstd,
                gamma,
                groups,
            };
            (y, Saved::Layer(saved), ())
        })
        .0
    }

    fn row_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        running_mean: FloatTensor<Self>,
        running_var: FloatTensor<Self>,
        norm: RowNorm,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let running = [running_mean, running_var].map(|t| t.into_primitive());
        let (y, [mean, var]) = tracked::<B, C, _, _>([x, gamma, beta], |[x, gamma, beta]| {
            let [rm, rv] = running;
            let (y, mean, var, a, b, rm, rv) =
                B::row_norm(x.clone(), gamma.clone(), beta, rm, rv, norm);
            let saved = RowsSaved {
                x,
                mean,
                var,
                a,
                b,
                gamma,
                norm,
            };
            (y, Saved::Rows(saved), [rm, rv])
        });
        (y, constant::<B, C>(mean), constant::<B, C>(var))
    }
}

/// A norm's saved forward, of either kind.
#[derive(Debug, Clone)]
enum Saved<B: Backend> {
    Axis1(Axis1Saved<B>),
    Layer(LayerSaved<B>),
    Rows(RowsSaved<B>),
}

impl<B: RowNormOps + LayerNormOps> Gradient<B> for Saved<B> {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3] {
        match self {
            Saved::Axis1(s) => s.backward(dy),
            Saved::Layer(s) => s.backward(dy),
            Saved::Rows(s) => s.backward(dy),
        }
    }
}

/// A statistic as an autodiff tensor without gradient.
fn constant<B: Backend, C: CheckpointStrategy>(t: FloatTensor<B>) -> FloatTensor<Autodiff<B, C>> {
    FloatTensor::<Autodiff<B, C>>::new(t)
}

/// The mean of `x: [.., G, M, C]` over its `G M` rows (the two axes before the last), in two
/// levels: `[.., 1, 1, C]`.
fn mean_rows<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let d = x.shape().num_dims();
    B::float_mean_dim(B::float_mean_dim(x, d - 2), d - 3)
}

/// The sum of `x: [.., G, M, C]` over its `G M` rows, in two levels: `[.., 1, 1, C]`.
fn sum_rows<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let d = x.shape().num_dims();
    B::float_sum_dim(B::float_sum_dim(x, d - 2), d - 3)
}

/// `1 / sqrt(v + eps)`.
fn inverse_sqrt<B: Backend>(v: FloatTensor<B>, eps: f64) -> FloatTensor<B> {
    B::float_powf_scalar(B::float_add_scalar(v, eps.into()), (-0.5).into())
}

fn dims<B: Backend, const D: usize>(x: &FloatTensor<B>) -> [usize; D] {
    let shape = x.shape();
    assert_eq!(
        shape.num_dims(),
        D,
        "a norm's input of {shape:?}, not of rank {D}"
    );
    std::array::from_fn(|i| shape[i])
}
