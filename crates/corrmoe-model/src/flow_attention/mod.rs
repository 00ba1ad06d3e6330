//! Flowformer's linear-complexity flow attention (spec 2.7): sigmoid kernels, flow conservation,
//! source competition and sink allocation; no `N x N` matrix.
//!
//! Its core (after the projections) is one operation forward and one backward with kernels of its
//! own: on the CPU ([`cpu`]) and on the cubecl backends (`cube`), where composed of burn's
//! operations ([`attend_in_ops`]) a Bi-Fusion layer's attention core recorded 243 operations of a
//! training step, which burn-fusion's server takes in one by one (docs/performance.md).

pub mod cpu;
#[cfg(feature = "cube")]
mod cube;

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Autodiff, Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::activation::sigmoid;

use crate::kernels::affine::apply;
use crate::layers::linear;
use crate::rows;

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
/// `[B, N, D]`, before the output projection: [`FlowOps`] (the CPU kernel takes f32 tensors only;
/// other dtypes there take [`attend_in_ops`]).
pub fn attend(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize, eps: f64) -> Tensor<3> {
    if q.dtype() != DType::F32 && q.device().without_autodiff() == Device::flex() {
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

/// [`attend`] in burn's operations: the kernels' reference. The sums over the tokens are taken in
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

/// The core of flow attention on `q, k, v: [B, N, D]` (the projections, before the sigmoid
/// kernels) with `heads` heads: `[B, N, D]`, before the output projection.
#[backend_extension(
    Flex,
    Cube: cfg(feature = "cube"),
    Fusion: cfg(feature = "cube"),
    Autodiff
)]
pub trait FlowOps: Backend {
    #[fusion(dtype = q, shape = q)]
    fn flow_attend(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        heads: usize,
        eps: f32,
    ) -> FloatTensor<Self>;
}

/// The backward, on the backends under autodiff.
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Fusion: cfg(feature = "cube"))]
pub trait FlowBackward: Backend {
    /// The gradients of `q`, `k` and `v` for the output gradient `grad`.
    #[fusion(meta = |q, k, v, _grad, _heads, _eps| (q.clone(), k.clone(), v.clone()))]
    fn flow_attend_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        heads: usize,
        eps: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

impl<B: Backend + FlowOps + FlowBackward, C: CheckpointStrategy> FlowOps for Autodiff<B, C> {
    fn flow_attend(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        heads: usize,
        eps: f32,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Attend;

        impl<B: Backend + FlowBackward> Backward<B, 3> for Attend {
            type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, usize, f32);

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                _: &mut Checkpointer,
            ) {
                let grad = grads.consume::<B>(&ops.node);
                let (q, k, v, heads, eps) = ops.state;
                let (dq, dk, dv) = B::flow_attend_backward(q, k, v, grad, heads, eps);
                for (node, d) in ops.parents.into_iter().zip([dq, dk, dv]) {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, d);
                    }
                }
            }
        }

        let prep = Attend.prepare::<C>([q.node(), k.node(), v.node()]);
        let (q, k, v) = (q.into_primitive(), k.into_primitive(), v.into_primitive());
        match prep.compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(
                (q.clone(), k.clone(), v.clone(), heads, eps),
                B::flow_attend(q, k, v, heads, eps),
            ),
            OpsKind::UnTracked(prep) => prep.finish(B::flow_attend(q, k, v, heads, eps)),
        }
    }
}
