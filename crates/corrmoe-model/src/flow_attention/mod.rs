//! Flowformer's linear-complexity flow attention (spec 2.7): sigmoid kernels, flow conservation,
//! source competition and sink allocation; no `N x N` matrix.

pub mod cpu;

use burn::backend::Dispatch;
use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::sigmoid;

use crate::kernels::affine::apply;
use crate::layers::linear;
use crate::rows;
use cpu::FlowOps;

#[derive(Module, Debug)]
pub struct FlowAttention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub heads: usize,
    pub eps: f64,
}

impl FlowAttention {
    pub fn new(d: usize, heads: usize, eps: f64, device: &Device) -> Self {
        assert!(d % heads == 0, "width must be divisible by heads");
        Self {
            q: linear(d, d, device),
            k: linear(d, d, device),
            v: linear(d, d, device),
            o: linear(d, d, device),
            heads,
            eps,
        }
    }

    /// Self-attention over the tokens of each sample: `[B, N, D] -> [B, N, D]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let q = apply(&self.q, x.clone());
        let k = apply(&self.k, x.clone());
        let v = apply(&self.v, x);
        apply(&self.o, attend(q, k, v, self.heads, self.eps))
    }
}

/// The attention between the projections `q, k, v: [B, N, D]` split into `heads` heads:
/// `[B, N, D]`, before the output projection. On flex f32 tensors one CPU kernel ([`cpu`]),
/// elsewhere [`attend_in_ops`].
pub fn attend(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize, eps: f64) -> Tensor<3> {
    if q.dtype() != DType::F32 || q.device().without_autodiff() != Device::flex() {
        return attend_in_ops(q, k, v, heads, eps);
    }
    Tensor::from_dispatch(<Dispatch as FlowOps>::flow_attend(
        q.into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        heads,
        eps as f32,
    ))
}

/// [`attend`] in burn's operations: what the cubecl backends run (their fusion merges the
/// element-wise passes), and the CPU kernel's reference. The sums over the tokens are taken in
/// [`rows::groups`] of them ([`attend_in_groups`]).
pub fn attend_in_ops(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    eps: f64,
) -> Tensor<3> {
    let g = rows::groups(q.dims()[1], &q.device());
    attend_in_groups(q, k, v, heads, eps, g)
}

/// [`attend_in_ops`] with each sample's `N` tokens in `g` groups: every sum over the tokens is
/// taken over a group's tokens and then over the groups, forward and backward (see
/// [`crate::rows`]); a sum over all `N` tokens in one reduction runs on as many GPU threads as
/// there are `B D` outputs (8,192 at B = 32, D = 256), each reading its `N` tokens in turn.
pub fn attend_in_groups(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    eps: f64,
    g: usize,
) -> Tensor<3> {
    let [b, n, d] = q.dims();
    let (h, dh) = (heads, d / heads);
    // [B, N, D] -> [B, H, G, N/G, dh]
    let split =
        |t: Tensor<3>| -> Tensor<5> { t.reshape([b, g, n / g, h, dh]).permute([0, 3, 1, 2, 4]) };
    // [B, H, G, N/G, X] -> [B, H, N, X], for the products over the tokens
    let tokens = |t: Tensor<5>| -> Tensor<4> {
        let x = t.dims()[4];
        t.reshape([b, h, n, x])
    };
    // the sum over the tokens, [B, H, 1, 1, X], spread to the groups: [B, H, G, 1, X]
    let total = |t: Tensor<5>| rows::per_group(t.sum_dim(3).sum_dim(2), g);
    let q = sigmoid(split(q));
    let k = sigmoid(split(k));
    let v = split(v);
    // <a_i + eps, s + eps> over the head dimension, for every token i: [B,H,G,N/G,1]
    let dot = |a: &Tensor<5>, s: Tensor<5>| ((a.clone() + eps) * (s + eps)).sum_dim(4);
    let sink_in = dot(&q, total(k.clone())).recip();
    let src_out = dot(&k, total(q.clone())).recip();
    let cons_sink = dot(&q, total(k.clone() * src_out));
    let cons_src = dot(&k, total(q.clone() * sink_in.clone())).clamp(-1.0, 1.0);
    let alloc = sigmoid(cons_sink);
    // the softmax over the tokens; cons_src lies in [-1, 1], so its exponential needs no shift
    let e = cons_src.exp();
    let comp = e.clone() / total(e) * n as f64;
    let kv = tokens(k).swap_dims(2, 3).matmul(tokens(v * comp)); // [B,H,dh,dh]
    let y = tokens(q * sink_in).matmul(kv) * tokens(alloc); // [B,H,N,dh]
    y.swap_dims(1, 2).reshape([b, n, d])
}
