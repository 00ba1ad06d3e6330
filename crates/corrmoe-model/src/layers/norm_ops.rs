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
//! levels. Every backend runs the same burn operations (the default bodies below), so fusion still
//! merges them with their neighbours.

use burn::backend::Dispatch;
use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{
    Autodiff, Backend, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::tensor::{Shape, Tensor};

/// Batch norm with batch statistics of `x: [G, M, C]` (rows in groups; `channel_axis` 2) or
/// `[B, C, L]` (1), with the batch mean and biased variance `[C]`, without gradient:
/// [`NormOps::batch_norm`].
pub fn batch_norm(
    x: Tensor<3>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    eps: f64,
    channel_axis: usize,
) -> (Tensor<3>, Tensor<1>, Tensor<1>) {
    let (y, mean, var) = <Dispatch as NormOps>::batch_norm(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        eps,
        channel_axis,
    );
    (
        Tensor::from_dispatch(y),
        Tensor::from_dispatch(mean),
        Tensor::from_dispatch(var),
    )
}

/// Layer norm over the channels of `x: [G, M, C]` (rows in groups): [`NormOps::layer_norm`].
pub fn layer_norm(x: Tensor<3>, gamma: Tensor<1>, beta: Tensor<1>, eps: f64) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as NormOps>::layer_norm(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        eps,
    ))
}

/// The batch norm (batch statistics) of the instance norm of `x: [B, G, M, C]`, with the batch
/// variance `[C]` of the instance norm, without gradient: [`NormOps::instance_batch_norm`].
pub fn instance_batch_norm(
    x: Tensor<4>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    eps: f64,
    bn_eps: f64,
) -> (Tensor<4>, Tensor<1>) {
    let (y, batch_var) = <Dispatch as NormOps>::instance_batch_norm(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        eps,
        bn_eps,
    );
    (Tensor::from_dispatch(y), Tensor::from_dispatch(batch_var))
}

/// The operations, for every backend the network runs on.
#[backend_extension(Flex, Cube: cfg(any(feature = "cuda", feature = "wgpu")), Autodiff)]
pub trait NormOps: Backend {
    /// Batch norm with batch statistics of `x`, `[G, M, C]` (its rows in `G` groups) or `[B, C,
    /// L]` (`channel_axis` 2 or 1), `gamma` and `beta: [C]`: the output, and the batch mean and
    /// biased variance `[C]` (for the running estimates; they carry no gradient).
    fn batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        channel_axis: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let f = Standard::<Self>::batch(x, gamma, beta, eps, channel_axis);
        (f.y, f.mean, f.var)
    }

    /// Layer norm over the channels of `x: [G, M, C]` (its rows in `G` groups), `gamma` and
    /// `beta: [C]`.
    fn layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> FloatTensor<Self> {
        Standard::<Self>::layer(x, gamma, beta, eps).y
    }

    /// `x: [B, G, M, C]` (each sample's entries in `G` groups of `M`), `gamma` and `beta: [C]`:
    /// the batch norm (batch statistics) of the instance norm, and the batch variance `[C]` of the
    /// instance norm (for the running estimate; it carries no gradient).
    fn instance_batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        bn_eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let f = InstanceBatch::<Self>::new(x, gamma, beta, eps, bn_eps);
        (f.y, f.batch_var)
    }
}

impl NormOps for Flex {}

#[cfg(any(feature = "cuda", feature = "wgpu"))]
impl NormOps for burn::backend::Cube {}

/// Which axes a [`Standard`] norm normalises over, of `x: [G, M, C]` or `[B, C, L]`.
#[derive(Debug, Clone, Copy)]
enum Over {
    /// The rows `G M` of `[G, M, C]`, per channel (batch norm, channels last).
    Rows,
    /// Axes 0 and 2 of `[B, C, L]`, per channel of axis 1 (batch norm).
    Axis1,
    /// The channels of `[G, M, C]`, per row (layer norm).
    Channels,
}

impl Over {
    /// The axis of `gamma` and `beta`.
    fn channel_axis(self) -> usize {
        match self {
            Over::Axis1 => 1,
            Over::Rows | Over::Channels => 2,
        }
    }

    /// The other two axes, inner first: the sums of the parameters' gradients run over them.
    fn shared_axes(self) -> [usize; 2] {
        match self {
            Over::Axis1 => [2, 0],
            Over::Rows | Over::Channels => [1, 0],
        }
    }

    /// The shape of a per-channel tensor (`gamma`, a batch statistic) against `x`.
    fn per_channel(self, c: usize) -> Shape {
        let mut dims = [1; 3];
        dims[self.channel_axis()] = c;
        Shape::new(dims)
    }

    /// The mean over the normalised axes: the shared ones in two levels, or the channels.
    fn mean<B: Backend>(self, t: FloatTensor<B>) -> FloatTensor<B> {
        match self {
            Over::Rows | Over::Axis1 => {
                let [inner, outer] = self.shared_axes();
                B::float_mean_dim(B::float_mean_dim(t, inner), outer)
            }
            Over::Channels => B::float_mean_dim(t, 2),
        }
    }

    /// The sum over the shared axes, in two levels.
    fn sum_shared<B: Backend>(self, t: FloatTensor<B>) -> FloatTensor<B> {
        let [inner, outer] = self.shared_axes();
        B::float_sum_dim(B::float_sum_dim(t, inner), outer)
    }
}

/// A batch or layer norm's forward: its output, statistics (per channel, or `[G, M, 1]` per row),
/// and what its backward needs.
struct Standard<B: Backend> {
    y: FloatTensor<B>,
    mean: FloatTensor<B>,
    var: FloatTensor<B>,
    saved: StandardSaved<B>,
}

/// `x̂`, the variance (`σ⁻¹` is recomputed from it: [`InstanceBatchSaved`] says why) and `γ`.
#[derive(Debug, Clone)]
struct StandardSaved<B: Backend> {
    over: Over,
    normed: FloatTensor<B>,
    var: FloatTensor<B>,
    gamma: FloatTensor<B>,
    eps: f64,
}

impl<B: Backend> Standard<B> {
    /// A batch norm with the channels on `channel_axis` (1 or 2); its statistics `[C]`.
    fn batch(
        x: FloatTensor<B>,
        gamma: FloatTensor<B>,
        beta: FloatTensor<B>,
        eps: f64,
        channel_axis: usize,
    ) -> Self {
        let over = match channel_axis {
            1 => Over::Axis1,
            2 => Over::Rows,
            _ => panic!("batch_norm: channels on axis {channel_axis}, not 1 or 2"),
        };
        let c = dims::<B, 3>(&x)[channel_axis];
        let f = Self::new(over, x, gamma, beta, eps);
        let per_channel = |t| B::float_reshape(t, Shape::new([c]));
        Self {
            mean: per_channel(f.mean),
            var: per_channel(f.var),
            ..f
        }
    }

    fn layer(x: FloatTensor<B>, gamma: FloatTensor<B>, beta: FloatTensor<B>, eps: f64) -> Self {
        Self::new(Over::Channels, x, gamma, beta, eps)
    }

    fn new(
        over: Over,
        x: FloatTensor<B>,
        gamma: FloatTensor<B>,
        beta: FloatTensor<B>,
        eps: f64,
    ) -> Self {
        let c = dims::<B, 3>(&x)[over.channel_axis()];
        let mean = over.mean::<B>(x.clone());
        let centred = B::float_sub(x, mean.clone());
        let var = over.mean::<B>(B::float_mul(centred.clone(), centred.clone()));
        let normed = B::float_mul(centred, inverse_sqrt::<B>(var.clone(), eps));
        let y = B::float_add(
            B::float_mul(
                normed.clone(),
                B::float_reshape(gamma.clone(), over.per_channel(c)),
            ),
            B::float_reshape(beta, over.per_channel(c)),
        );
        Self {
            y,
            mean,
            var: var.clone(),
            saved: StandardSaved {
                over,
                normed,
                var,
                gamma,
                eps,
            },
        }
    }
}

impl<B: Backend> Gradient<B> for StandardSaved<B> {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3] {
        let over = self.over;
        let shape = dy.shape();
        let c = shape[over.channel_axis()];
        let shared = (shape.num_elements() / c) as f64;
        let d_gamma = over.sum_shared::<B>(B::float_mul(dy.clone(), self.normed.clone()));
        let d_beta = over.sum_shared::<B>(dy.clone());
        let gamma = B::float_reshape(self.gamma, over.per_channel(c));
        let inv_std = inverse_sqrt::<B>(self.var, self.eps);
        let (g_out, m1, m2, scale) = match over {
            Over::Rows | Over::Axis1 => {
                let scale = B::float_mul(gamma, inv_std);
                let m1 = B::float_div_scalar(d_beta.clone(), shared.into());
                let m2 = B::float_div_scalar(d_gamma.clone(), shared.into());
                (dy, m1, m2, scale)
            }
            Over::Channels => {
                let g_out = B::float_mul(dy, gamma);
                let m1 = B::float_mean_dim(g_out.clone(), 2);
                let m2 = B::float_mean_dim(B::float_mul(g_out.clone(), self.normed.clone()), 2);
                (g_out, m1, m2, inv_std)
            }
        };
        let inner = B::float_sub(B::float_sub(g_out, m1), B::float_mul(self.normed, m2));
        let per_channel = Shape::new([c]);
        [
            B::float_mul(inner, scale),
            B::float_reshape(d_gamma, per_channel.clone()),
            B::float_reshape(d_beta, per_channel),
        ]
    }
}

/// The batch norm of the instance norm's forward, and what its backward needs.
struct InstanceBatch<B: Backend> {
    y: FloatTensor<B>,
    batch_var: FloatTensor<B>,
    saved: InstanceBatchSaved<B>,
}

/// The instance norm `z [B, G, M, C]`, the instance variances `v` (`[B, 1, 1, C]`), the batch
/// variance (`[1, 1, 1, C]`) and `γ`.
///
/// What is kept comes out of a reduction (or is a parameter): `s`, `σ⁻¹` and the other
/// per-sample and per-channel factors are recomputed from it inside each element-wise pass. A
/// small tensor kept from a pass over the rows is written there from every thread to the same
/// few addresses (burn-cubecl-fusion 0.22 fuses its operations into the pass and writes a fused
/// block's outputs at every element of the block), as are a pass's small outputs: a parameter's
/// gradient comes out of a reduction too.
#[derive(Debug, Clone)]
struct InstanceBatchSaved<B: Backend> {
    z: FloatTensor<B>,
    v: FloatTensor<B>,
    batch_var: FloatTensor<B>,
    gamma: FloatTensor<B>,
    eps: f64,
    bn_eps: f64,
}

impl<B: Backend> InstanceBatch<B> {
    fn new(
        x: FloatTensor<B>,
        gamma: FloatTensor<B>,
        beta: FloatTensor<B>,
        eps: f64,
        bn_eps: f64,
    ) -> Self {
        let [_, _, _, c] = dims::<B, 4>(&x);
        let per_channel = Shape::new([1, 1, 1, c]);
        let mean = mean_rows::<B>(x.clone());
        let centred = B::float_sub(x, mean);
        let v = mean_rows::<B>(B::float_mul(centred.clone(), centred.clone()));
        // s = 1 / sqrt(v + eps), computed apart in each pass that reads it (InstanceBatchSaved)
        let s = || inverse_sqrt::<B>(v.clone(), eps);
        // r = v / (v + eps) = 1 - eps s²
        let one_minus_r = {
            let s = s();
            B::float_mul_scalar(B::float_mul(s.clone(), s), eps.into())
        };
        let r = B::float_add_scalar(B::float_neg(one_minus_r), 1.0.into());
        let batch_var = B::float_mean_dim(r, 0); // [1,1,1,C]
        let z = B::float_mul(centred, s());
        let gain = B::float_mul(
            B::float_reshape(gamma.clone(), per_channel.clone()),
            inverse_sqrt::<B>(batch_var.clone(), bn_eps),
        );
        let y = B::float_add(
            B::float_mul(z.clone(), gain),
            B::float_reshape(beta, per_channel),
        );
        Self {
            y,
            batch_var: B::float_reshape(batch_var.clone(), Shape::new([c])),
            saved: InstanceBatchSaved {
                z,
                v,
                batch_var,
                gamma,
                eps,
                bn_eps,
            },
        }
    }
}

impl<B: Backend> Gradient<B> for InstanceBatchSaved<B> {
    fn backward(self, dy: FloatTensor<B>) -> [FloatTensor<B>; 3] {
        let [b, g, m, c] = dims::<B, 4>(&dy);
        let entries = (g * m) as f64;
        let s1 = sum_rows::<B>(dy.clone()); // entries m₁, [B,1,1,C]
        let s2 = sum_rows::<B>(B::float_mul(dy.clone(), self.z.clone())); // entries m₂
        let sigma_inv = inverse_sqrt::<B>(self.batch_var, self.bn_eps);
        let d_beta = B::float_sum_dim(s1.clone(), 0);
        let d_gamma = B::float_sum_dim(B::float_mul(s2.clone(), sigma_inv.clone()), 0);
        // k = σ⁻² mean_b m₂ = σ⁻¹ dγ / (B entries)
        let k = B::float_mul_scalar(
            B::float_mul(d_gamma.clone(), sigma_inv.clone()),
            (1.0 / (b as f64 * entries)).into(),
        );
        let s = inverse_sqrt::<B>(self.v, self.eps);
        let one_minus_r = B::float_mul_scalar(B::float_mul(s.clone(), s.clone()), self.eps.into());
        let mean = |t| B::float_div_scalar(t, entries.into());
        let q = B::float_add(mean(s2), B::float_mul(k, one_minus_r));
        let gamma = B::float_reshape(self.gamma, Shape::new([1, 1, 1, c]));
        let scale = B::float_mul(s, B::float_mul(gamma, sigma_inv));
        let inner = B::float_sub(B::float_sub(dy, mean(s1)), B::float_mul(self.z, q));
        let per_channel = Shape::new([c]);
        [
            B::float_mul(inner, scale),
            B::float_reshape(d_gamma, per_channel.clone()),
            B::float_reshape(d_beta, per_channel),
        ]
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

impl<B: Backend, C: CheckpointStrategy> NormOps for Autodiff<B, C> {
    fn batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        channel_axis: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (y, (mean, var)) = tracked::<B, C, _, _>([x, gamma, beta], |[x, gamma, beta]| {
            let f = Standard::<B>::batch(x, gamma, beta, eps, channel_axis);
            (f.y, f.saved, (f.mean, f.var))
        });
        (y, constant::<B, C>(mean), constant::<B, C>(var))
    }

    fn layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
    ) -> FloatTensor<Self> {
        tracked::<B, C, _, _>([x, gamma, beta], |[x, gamma, beta]| {
            let f = Standard::<B>::layer(x, gamma, beta, eps);
            (f.y, f.saved, ())
        })
        .0
    }

    fn instance_batch_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        eps: f64,
        bn_eps: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (y, batch_var) = tracked::<B, C, _, _>([x, gamma, beta], |[x, gamma, beta]| {
            let f = InstanceBatch::<B>::new(x, gamma, beta, eps, bn_eps);
            (f.y, f.saved, f.batch_var)
        });
        (y, constant::<B, C>(batch_var))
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
