//! Channels-last building blocks shared by every part of the network: batch norm, instance norm,
//! the CLNet ResBlock and the PointCN body (spec 2.1).

use burn::module::{Flag, Module, Param, RunningState};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid};

use crate::affine::apply;
use crate::gelu::gelu;
use crate::rows;

mod norm_ops;

/// A per-point linear map (the peers' `Conv2d(1x1)`), PyTorch's default initialisation.
pub fn linear(cin: usize, cout: usize, device: &Device) -> Linear {
    LinearConfig::new(cin, cout).init(device)
}

/// The activation after a batch norm ([`BatchNorm::forward_then`]): inside the norm's own
/// operation on the GPU backends in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    Identity,
    Relu,
    /// Exact GELU ([`gelu`]).
    Gelu,
    Sigmoid,
}

impl Activation {
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Activation::Identity => x,
            Activation::Relu => relu(x),
            Activation::Gelu => gelu(x),
            Activation::Sigmoid => sigmoid(x),
        }
    }
}

/// Batch norm over every axis but the last (channels-last `BatchNorm2d`).
///
/// Batch statistics are used in a training forward (tensors carry autodiff and the `batch_stats`
/// flag is on), the running estimates otherwise: in a model's `valid()` copy, or when the flag is
/// switched off so that the samples of a batch never interact (see `CorrMoe::sample_independent`).
/// The running variance uses the unbiased estimate, as PyTorch does.
#[derive(Module, Debug)]
pub struct BatchNorm {
    pub gamma: Param<Tensor<1>>,
    pub beta: Param<Tensor<1>>,
    pub running_mean: RunningState<Tensor<1>>,
    pub running_var: RunningState<Tensor<1>>,
    pub batch_stats: Param<Flag>,
    pub eps: f64,
    pub momentum: f64,
}

impl BatchNorm {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            gamma: Param::from_tensor(Tensor::ones([channels], device)),
            beta: Param::from_tensor(Tensor::zeros([channels], device)),
            running_mean: RunningState::new(Tensor::zeros([channels], device)),
            running_var: RunningState::new(Tensor::ones([channels], device)),
            batch_stats: Param::from_bool(true),
            eps: 1e-5,
            momentum: 0.1,
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.forward_then(x, Activation::Identity)
    }

    /// `then` of [`Self::forward`]: on the GPU backends one operation in training.
    pub fn forward_then<const D: usize>(&self, x: Tensor<D>, then: Activation) -> Tensor<D> {
        let rows = x.shape().num_elements() / x.dims()[D - 1];
        let g = rows::groups(rows, &x.device());
        self.over_rows(x, None, then, g)
    }

    /// [`Self::forward`] of `x: [G, M, C]`, the rows in `G` groups (`crate::rows`).
    pub fn forward_in_groups(&self, x: Tensor<3>) -> Tensor<3> {
        let g = x.dims()[0];
        self.over_rows(x, None, Activation::Identity, g)
    }

    /// The same over the channels of axis 1 of `[B, C, L]`, without a transposed copy: burn-cubecl
    /// 0.22.1's fusion got the backward of the transposed form wrong (the order-aware filter's
    /// gradients on the GPU were off by 10^4, then NaN).
    pub fn forward_axis1(&self, x: Tensor<3>) -> Tensor<3> {
        let c = x.dims()[1];
        if self.uses_batch_stats(&x) {
            let rows = x.shape().num_elements() / c;
            let (gamma, beta) = (self.gamma.val(), self.beta.val());
            let (y, mean, var) = norm_ops::batch_norm_axis1(x, gamma, beta, self.eps);
            let unbiased = var * (rows as f64 / (rows.max(2) - 1) as f64);
            let m = self.momentum;
            let (rm, rv) = self.running(&unbiased.device());
            self.commit([rm * (1.0 - m) + mean * m, rv * (1.0 - m) + unbiased * m]);
            return y;
        }
        let (mean, var) = self.running(&x.device());
        let per_channel = |t: Tensor<1>| t.reshape([1, c, 1]);
        (x - per_channel(mean)) / per_channel((var + self.eps).sqrt())
            * per_channel(self.gamma.val())
            + per_channel(self.beta.val())
    }

    /// The batch norm of the instance norm (no affine parameters, as `InstanceNorm2d`: each
    /// sample and channel normalised over the `L` entries of `x: [B, L, C]` with the biased
    /// variance and `eps`), as one affine map of `x`. After the instance norm each (sample,
    /// channel) has mean 0 and biased variance `v / (v + eps)`, so the batch statistics follow
    /// from the instance statistics: one reduction over `x` instead of two and half the
    /// element-wise passes, forward and backward. Every instance norm of the network is
    /// followed by a batch norm.
    pub fn forward_instance_normed(&self, x: Tensor<3>, eps: f64) -> Tensor<3> {
        self.forward_instance_normed_then(x, eps, Activation::Identity)
    }

    /// `then` of [`Self::forward_instance_normed`]: on the GPU backends one operation in training.
    pub fn forward_instance_normed_then(
        &self,
        x: Tensor<3>,
        eps: f64,
        then: Activation,
    ) -> Tensor<3> {
        let g = rows::groups(x.dims()[1], &x.device());
        self.over_rows(x, Some(eps), then, g)
    }

    /// [`Self::forward_instance_normed`] of `x: [B, G, M, C]`, each sample's `L` entries in `G`
    /// groups (`crate::rows`).
    pub fn instance_normed_in_groups(&self, x: Tensor<4>, eps: f64) -> Tensor<4> {
        let g = x.dims()[1];
        self.over_rows(x, Some(eps), Activation::Identity, g)
    }

    /// `then` of the batch norm (`instance_eps: None`) or the batch norm of the instance norm
    /// (each sample's rows, `x: [B, .., C]`), the rows (a sample's) in `groups` groups.
    fn over_rows<const D: usize>(
        &self,
        x: Tensor<D>,
        instance_eps: Option<f64>,
        then: Activation,
        groups: usize,
    ) -> Tensor<D> {
        if self.uses_batch_stats(&x) {
            // the flex backend's GELU is a kernel of its own (crate::gelu): applied apart there
            let (inside, after) = match x.device().without_autodiff() == Device::flex() {
                true => (Activation::Identity, then),
                false => (then, Activation::Identity),
            };
            let norm = norm_ops::RowNorm {
                instance_eps,
                groups,
                eps: self.eps,
                momentum: self.momentum,
                then: inside,
            };
            let (gamma, beta) = (self.gamma.val(), self.beta.val());
            let (mean, var) = self.running(&x.device());
            let (y, running) = norm_ops::row_norm(x, gamma, beta, [mean, var], norm);
            self.commit(running);
            return after.apply(y);
        }
        let dims = x.dims();
        let c = dims[D - 1];
        let b = instance_eps.map_or(1, |_| dims[0]);
        let (g, rows) = (groups, x.shape().num_elements() / (b * c));
        let x = x.reshape([b, g, rows / g, c]);
        let (bn_mean, bn_var) = self.running(&x.device());
        let gain = self.gamma.val() / (bn_var + self.eps).sqrt(); // [C]
        let shift = self.beta.val() - bn_mean * gain.clone();
        let y = match instance_eps {
            None => x * gain.reshape([1, 1, 1, c]) + shift.reshape([1, 1, 1, c]),
            Some(eps) => {
                let mean = rows::mean_rows(x.clone()); // [B,1,1,C]
                let centred = x - rows::per_group(mean, g);
                let inv_std = (rows::mean_rows(centred.clone().square()) + eps)
                    .sqrt()
                    .recip();
                let scale = rows::per_group(inv_std * gain.reshape([1, 1, 1, c]), g); // [B,G,1,C]
                let shift = shift.reshape([1, 1, 1, c]).expand([b, g, 1, c]); // summed axis by axis
                centred * scale + shift
            }
        };
        then.apply(y).reshape(dims)
    }

    fn uses_batch_stats<const D: usize>(&self, x: &Tensor<D>) -> bool {
        x.device().is_autodiff() && self.batch_stats.is_enabled()
    }

    /// Stores new running estimates `[mean, var]`, and commits them now (burn keeps an update
    /// pending per thread until the next read): a module visitor then sees this step's estimates,
    /// which the training step averages over ranks.
    fn commit(&self, [mean, var]: [Tensor<1>; 2]) {
        self.running_mean.update(mean.detach());
        self.running_var.update(var.detach());
        self.running_mean.value_sync();
        self.running_var.value_sync();
    }

    fn running(&self, device: &Device) -> (Tensor<1>, Tensor<1>) {
        (
            self.running_mean.value_sync().to_device(device),
            self.running_var.value_sync().to_device(device),
        )
    }
}

/// Layer norm over the last axis with learned `gamma` and `beta` (burn's `LayerNorm`, and its
/// record), through [`norm_ops::layer_norm`]: a backward of its own in training.
#[derive(Module, Debug)]
pub struct LayerNorm {
    pub gamma: Param<Tensor<1>>,
    pub beta: Param<Tensor<1>>,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(channels: usize, eps: f64, device: &Device) -> Self {
        Self {
            gamma: Param::from_tensor(Tensor::ones([channels], device)),
            beta: Param::from_tensor(Tensor::zeros([channels], device)),
            eps,
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let rows = x.shape().num_elements() / x.dims()[D - 1];
        let g = rows::groups(rows, &x.device());
        norm_ops::layer_norm(x, self.gamma.val(), self.beta.val(), self.eps, g)
    }
}

/// CLNet's post-activation residual unit: `relu(left(x) + short(x))`, left = Linear, IN(1e-5),
/// BN, ReLU, Linear, IN, BN; the projection shortcut exists only where the width changes.
#[derive(Module, Debug)]
pub struct ResBlock {
    pub fc1: Linear,
    pub bn1: BatchNorm,
    pub fc2: Linear,
    pub bn2: BatchNorm,
    pub shortcut: Option<Linear>,
}

impl ResBlock {
    pub fn new(cin: usize, cout: usize, device: &Device) -> Self {
        Self {
            fc1: linear(cin, cout, device),
            bn1: BatchNorm::new(cout, device),
            fc2: linear(cout, cout, device),
            bn2: BatchNorm::new(cout, device),
            shortcut: (cin != cout).then(|| linear(cin, cout, device)),
        }
    }

    /// `x: [B, L, Cin]` -> `[B, L, Cout]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.bn1.forward_instance_normed_then(
            apply(&self.fc1, x.clone()),
            1e-5,
            Activation::Relu,
        );
        let h = self.bn2.forward_instance_normed(apply(&self.fc2, h), 1e-5);
        let short = match &self.shortcut {
            Some(fc) => apply(fc, x),
            None => x,
        };
        relu(h + short)
    }
}

/// The PointCN body of the attention block (OANet pre-activation pattern with GELU, IN 1e-3),
/// without shortcut: the attention block adds its own residual.
#[derive(Module, Debug)]
pub struct PointCn {
    pub bn1: BatchNorm,
    pub fc1: Linear,
    pub bn2: BatchNorm,
    pub fc2: Linear,
}

impl PointCn {
    pub fn new(c: usize, device: &Device) -> Self {
        Self {
            bn1: BatchNorm::new(c, device),
            fc1: linear(c, c, device),
            bn2: BatchNorm::new(c, device),
            fc2: linear(c, c, device),
        }
    }

    /// `x: [B, L, C]` with the instance norm over all `L` entries.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let gelu = Activation::Gelu;
        let h = apply(
            &self.fc1,
            self.bn1.forward_instance_normed_then(x, 1e-3, gelu),
        );
        apply(
            &self.fc2,
            self.bn2.forward_instance_normed_then(h, 1e-3, gelu),
        )
    }
}

/// `IN(1e-3) -> BN -> ReLU -> Linear`: the pre-activation projection of the order-aware blocks.
#[derive(Module, Debug)]
pub struct PreActLinear {
    pub bn: BatchNorm,
    pub fc: Linear,
}

impl PreActLinear {
    pub fn new(cin: usize, cout: usize, device: &Device) -> Self {
        Self {
            bn: BatchNorm::new(cin, device),
            fc: linear(cin, cout, device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self
            .bn
            .forward_instance_normed_then(x, 1e-3, Activation::Relu);
        apply(&self.fc, h)
    }
}
