//! Flowformer's linear-complexity flow attention (spec 2.7): sigmoid kernels, flow conservation,
//! source competition and sink allocation; no `N x N` matrix.

use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::{sigmoid, softmax};

use crate::affine::apply;
use crate::layers::linear;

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
        let [b, n, d] = x.dims();
        let (h, eps) = (self.heads, self.eps);
        let split = |t: Tensor<3>| -> Tensor<4> { t.reshape([b, n, h, d / h]).swap_dims(1, 2) };
        let q = sigmoid(split(apply(&self.q, x.clone()))); // [B,H,N,dh]
        let k = sigmoid(split(apply(&self.k, x.clone())));
        let v = split(apply(&self.v, x));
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
        apply(&self.o, y.swap_dims(1, 2).reshape([b, n, d]))
    }
}
