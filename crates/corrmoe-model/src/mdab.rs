//! The explicit branch's multi-dimensional attention block (VSFormer's GAB, spec 2.5) and the
//! annular convolution that collapses the neighbour axis (spec 2.4).

use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;

use crate::affine::{self, apply};
use crate::knn::gather_neighbours;
use crate::layers::{Activation, BatchNorm, PointCn, linear};
use crate::rows;

/// `Linear -> BN -> GELU -> Linear -> BN`: the gate MLP of the three attentions.
#[derive(Module, Debug)]
pub struct GateMlp {
    pub fc1: Linear,
    pub bn1: BatchNorm,
    pub fc2: Linear,
    pub bn2: BatchNorm,
}

impl GateMlp {
    pub fn new(c: usize, hidden: usize, device: &Device) -> Self {
        Self {
            fc1: linear(c, hidden, device),
            bn1: BatchNorm::new(hidden, device),
            fc2: linear(hidden, c, device),
            bn2: BatchNorm::new(c, device),
        }
    }

    /// The sigmoid gate of a squeezed descriptor (channels last).
    pub fn gate<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let h = self.bn1.forward_then(apply(&self.fc1, x), Activation::Gelu);
        self.bn2
            .forward_then(apply(&self.fc2, h), Activation::Sigmoid)
    }
}

/// Spatial attention over the `k` neighbour slots, then neighbour attention (squeeze the points)
/// and channel attention (squeeze the neighbours), each on a PointCN with the block input as
/// residual (VSFormer's code, [CHOICE] 7).
#[derive(Module, Debug)]
pub struct Mdab {
    pub embed: Linear,
    pub embed_bn: BatchNorm,
    pub spatial: GateMlp,
    pub pcn1: PointCn,
    pub neighbour: GateMlp,
    pub pcn2: PointCn,
    pub channel: GateMlp,
}

impl Mdab {
    pub fn new(c: usize, k: usize, device: &Device) -> Self {
        Self {
            embed: linear(2 * c, c, device),
            embed_bn: BatchNorm::new(c, device),
            spatial: GateMlp::new(k, 3, device),
            pcn1: PointCn::new(c, device),
            neighbour: GateMlp::new(c, c / 4, device),
            pcn2: PointCn::new(c, device),
            channel: GateMlp::new(c, c / 4, device),
        }
    }

    /// The embedding `W [f_i, f_i - f_j] + b` of the edges from each point `i` of `x: [B, N, C]`
    /// to its neighbours `j` in `idx: [B, N, k]`: `[B, N, k, C]`.
    ///
    /// With `W = [W1; W2]` it equals `f_i (W1 + W2) + b - f_j W2`: two GEMMs over the N points
    /// and a gather, instead of building the `[B, N, k, 2C]` edge tensor and a GEMM over `N k`
    /// rows (the explicit branch's largest memory traffic).
    pub fn embed_edges(&self, x: Tensor<3>, idx: Tensor<3, Int>) -> Tensor<4> {
        let c = x.dims()[2];
        let w = self.embed.weight.val(); // [2C, C]
        let w2 = w.clone().slice([c..2 * c, 0..c]);
        let w12 = w.slice([0..c, 0..c]) + w2.clone();
        // The bias on the N points, before the k neighbours: its gradient is then the linear
        // layer's, not a sum over all B N k edges in one reduction (see `crate::rows`).
        let bias = self.embed.bias.as_ref().map(|b| b.val());
        let centre = affine::linear(x.clone(), w12, bias); // [B,N,C]
        let far = gather_neighbours(affine::linear(x, w2, None), idx); // [B,N,k,C]
        centre.unsqueeze_dim(2) - far
    }

    /// `x: [B, N, C]` and its kNN graph `idx: [B, N, k]` -> `[B, N, k, C]`.
    pub fn forward(&self, x: Tensor<3>, idx: Tensor<3, Int>) -> Tensor<4> {
        let [b, n, k] = idx.dims();
        let pcn = |m: &PointCn, g: Tensor<4>| -> Tensor<4> {
            let c = g.dims()[3];
            m.forward(g.reshape([b, n * k, c])).reshape([b, n, k, c])
        };
        let g = self.embed_edges(x, idx);
        let c = g.dims()[3];
        let g: Tensor<4> = self
            .embed_bn
            .forward_instance_normed(g.reshape([b, n * k, c]), 1e-5)
            .reshape([b, n, k, c]);
        // spatial: squeeze channels, MLP across the k slots
        let s = (g.clone().mean_dim(3) + g.clone().max_dim(3)).reshape([b, n, k]);
        let a: Tensor<4> = self.spatial.gate(s).reshape([b, n, k, 1]);
        let g = g.clone() * a + g;
        // neighbour attention: squeeze the points, in groups of them (`crate::rows`), so that
        // the squeeze and the gate's gradient both sum over the points in two levels
        let p = pcn(&self.pcn1, g.clone());
        let groups = rows::groups(n, &g.device());
        let p = p.reshape([b, groups, n / groups, k, c]);
        let squeezed = p.clone().mean_dim(2).mean_dim(1) + p.clone().max_dim(2).max_dim(1);
        let a = self.neighbour.gate(squeezed.reshape([b, 1, k, c]));
        let a = a.reshape([b, 1, 1, k, c]).expand([b, groups, 1, k, c]);
        let g = (p * a).reshape([b, n, k, c]) + g;
        // channel attention: squeeze the neighbours
        let p = pcn(&self.pcn2, g.clone());
        let a = self
            .channel
            .gate(p.clone().mean_dim(2) + p.clone().max_dim(2));
        p * a + g
    }
}

/// Two convolutions along the sorted neighbour axis: kernel 3 stride 3 (rings of three
/// neighbours), then one over the `k/3` rings. As linear maps over concatenated slots.
#[derive(Module, Debug)]
pub struct AnnularConv {
    pub ring: Linear,
    pub ring_bn: BatchNorm,
    pub merge: Linear,
    pub merge_bn: BatchNorm,
}

impl AnnularConv {
    pub fn new(c: usize, k: usize, device: &Device) -> Self {
        assert!(k % 3 == 0, "annular convolution needs k divisible by 3");
        Self {
            ring: linear(3 * c, c, device),
            ring_bn: BatchNorm::new(c, device),
            merge: linear(k / 3 * c, c, device),
            merge_bn: BatchNorm::new(c, device),
        }
    }

    /// `[B, N, k, C] -> [B, N, C]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, n, k, c] = x.dims();
        let rings = self.ring_bn.forward_then(
            apply(&self.ring, x.reshape([b, n, k / 3, 3 * c])),
            Activation::Gelu,
        );
        self.merge_bn.forward_then(
            apply(&self.merge, rings.reshape([b, n, k / 3 * c])),
            Activation::Gelu,
        )
    }
}
