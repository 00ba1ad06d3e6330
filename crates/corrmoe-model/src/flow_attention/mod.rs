//! Flowformer's linear-complexity flow attention (spec 2.7): sigmoid kernels, flow conservation,
//! source competition and sink allocation; no `N x N` matrix.

pub mod cpu;

use burn::backend::Dispatch;
use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::{sigmoid, softmax};

use crate::kernels::affine::apply;
use crate::layers::linear;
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
/// element-wise passes), and the CPU kernel's reference.
pub fn attend_in_ops(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    eps: f64,
) -> Tensor<3> {
    let [b, n, d] = q.dims();
    let h = heads;
    let split = |t: Tensor<3>| -> Tensor<4> { t.reshape([b, n, h, d / h]).swap_dims(1, 2) };
    let q = sigmoid(split(q)); // [B,H,N,dh]
    let k = sigmoid(split(k));
    let v = split(v);
    // <a_i + eps, s + eps> over the head dimension, for every token i: [B,H,N,1]
    let dot = |a: &Tensor<4>, s: Tensor<4>| ((a.clone() + eps) * (s + eps)).sum_dim(3);
    let sink_in = dot(&q, k.clone().sum_dim(2)).recip();
    let src_out = dot(&k, q.clone().sum_dim(2)).recip();
    let cons_sink = dot(&q, (k.clone() * src_out).sum_dim(2));
    let cons_src = dot(&k, (q.clone() * sink_in.clone()).sum_dim(2)).clamp(-1.0, 1.0);
    let alloc = sigmoid(cons_sink);
    let comp = softmax(cons_src, 2) * n as f64;
    let kv = k.swap_dims(2, 3).matmul(v * comp); // [B,H,dh,dh]
    let y = (q * sink_in).matmul(kv) * alloc; // [B,H,N,dh]
    y.swap_dims(1, 2).reshape([b, n, d])
}
