//! The implicit branch: OANet's differentiable pooling onto `M` clusters, order-aware filtering
//! across clusters, and unpooling back to the points (spec 2.2).

use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::{relu, softmax};

use crate::layers::{BatchNorm, PreActLinear, linear};

/// Soft assignment of points to clusters, softmax over the points: `[B,N,C] -> [B,M,C]`.
#[derive(Module, Debug)]
pub struct DiffPool {
    pub assign: PreActLinear,
}

impl DiffPool {
    pub fn new(c: usize, m: usize, device: &Device) -> Self {
        Self {
            assign: PreActLinear::new(c, m, device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let s = softmax(self.assign.forward(x.clone()), 1); // [B,N,M]
        s.swap_dims(1, 2).matmul(x)
    }
}

/// Order-aware filter: point-wise projection, then a linear map across the clusters (clusters
/// as channels), then another projection, with a residual.
#[derive(Module, Debug)]
pub struct OaFilter {
    pub conv1: PreActLinear,
    pub bn_m: BatchNorm,
    pub conv_m: Linear,
    pub conv3: PreActLinear,
}

impl OaFilter {
    pub fn new(c: usize, m: usize, device: &Device) -> Self {
        Self {
            conv1: PreActLinear::new(c, c, device),
            bn_m: BatchNorm::new(m, device),
            conv_m: linear(m, m, device),
            conv3: PreActLinear::new(c, c, device),
        }
    }

    /// `x: [B, M, C]`. `bn_m` and `conv_m` act on the cluster axis in place (no transposed copy:
    /// see `BatchNorm::forward_axis1`): `conv_m(z)[b, j, c] = sum_i W[i, j] z[b, i, c] + bias[j]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let m = x.dims()[1];
        let a = self.conv1.forward(x.clone());
        let z = relu(self.bn_m.forward_axis1(a.clone()));
        let mixed = self
            .conv_m
            .weight
            .val()
            .transpose()
            .unsqueeze::<3>()
            .matmul(z);
        let mixed = match &self.conv_m.bias {
            Some(bias) => mixed + bias.val().reshape([1, m, 1]),
            None => mixed,
        };
        self.conv3.forward(a + mixed) + x
    }
}

/// Soft assignment computed from the un-pooled features, softmax over the clusters:
/// `([B,N,C], [B,M,C]) -> [B,N,C]`.
#[derive(Module, Debug)]
pub struct DiffUnpool {
    pub assign: PreActLinear,
}

impl DiffUnpool {
    pub fn new(c: usize, m: usize, device: &Device) -> Self {
        Self {
            assign: PreActLinear::new(c, m, device),
        }
    }

    pub fn forward(&self, x_up: Tensor<3>, x_down: Tensor<3>) -> Tensor<3> {
        softmax(self.assign.forward(x_up), 2).matmul(x_down)
    }
}

/// Pool, filter `n` times, unpool.
#[derive(Module, Debug)]
pub struct OrderAware {
    pub pool: DiffPool,
    pub filters: Vec<OaFilter>,
    pub unpool: DiffUnpool,
}

impl OrderAware {
    pub fn new(c: usize, m: usize, n_filters: usize, device: &Device) -> Self {
        Self {
            pool: DiffPool::new(c, m, device),
            filters: (0..n_filters)
                .map(|_| OaFilter::new(c, m, device))
                .collect(),
            unpool: DiffUnpool::new(c, m, device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let pooled = self
            .filters
            .iter()
            .fold(self.pool.forward(x.clone()), |g, f| f.forward(g));
        self.unpool.forward(x, pooled)
    }
}
