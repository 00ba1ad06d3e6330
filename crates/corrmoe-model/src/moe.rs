//! The mixture-of-experts layer with per-token top-k routing (spec 2.8) and the Bi-Fusion MoE
//! block that stacks it after flow attention (spec 2.9).

use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::IndexingUpdateOp;
use burn::tensor::activation::softmax;

use crate::affine::apply;
use crate::flow_attention::FlowAttention;
use crate::gelu::gelu;
use crate::layers::{LayerNorm, linear};
use crate::rows;
use crate::top_k::top_k;
use corrmoe_config::{Dispatch, Gate, ModelConfig};

/// Whether `dispatch` runs every expert on every token on `device` (`Auto`: everywhere but on
/// burn's flex CPU backend).
pub fn dense_dispatch(dispatch: Dispatch, device: &Device) -> bool {
    match dispatch {
        Dispatch::Dense => true,
        Dispatch::Sparse => false,
        Dispatch::Auto => device.clone().without_autodiff() != Device::flex(),
    }
}

/// A position-wise FFN `D -> mult*D -> D` with GELU ([CHOICE] 16).
#[derive(Module, Debug)]
pub struct Expert {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Expert {
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        apply(&self.fc2, gelu(apply(&self.fc1, x)))
    }
}

/// Router `Linear(D -> D/div) -> GELU -> Linear(-> E)` and `E` experts.
///
/// `Gate::Paper`: softmax over the selected logits only (the paper's masked softmax; with top-1
/// the weight is exactly 1 and the router gets no gradient). `Gate::Switch`: the selected entries
/// of the softmax over all logits, not renormalised, which trains the router.
#[derive(Module, Debug)]
pub struct Moe {
    pub router1: Linear,
    pub router2: Linear,
    pub experts: Vec<Expert>,
    pub top_k: usize,
    pub switch_gate: bool,
    /// `Dispatch::Dense`: every expert on every token.
    pub dense: bool,
}

/// What the router decided, for the caller's statistics and the load-balancing loss.
pub struct Routing {
    /// Selected experts `[B, N, k]`.
    pub selected: Tensor<3, Int>,
    /// Switch Transformer's load-balancing term `E sum_e f_e P_e`: `f_e` the share of the top-k
    /// assignments that went to expert `e` (no gradient), `P_e` the router's mean softmax
    /// probability of `e` (the gradient to the router). 1 when both are uniform, up to `E`.
    pub balance: Tensor<1>,
}

impl Moe {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Self {
        let d = cfg.width;
        Self {
            router1: linear(d, d / cfg.router_div, device),
            router2: linear(d / cfg.router_div, cfg.experts, device),
            experts: (0..cfg.experts)
                .map(|_| Expert {
                    fc1: linear(d, cfg.expert_mult * d, device),
                    fc2: linear(cfg.expert_mult * d, d, device),
                })
                .collect(),
            top_k: cfg.top_k,
            switch_gate: cfg.gate == Gate::Switch,
            dense: dense_dispatch(cfg.dispatch, device),
        }
    }

    /// Router logits `[B, N, E]`.
    pub fn logits(&self, x: Tensor<3>) -> Tensor<3> {
        apply(&self.router2, gelu(apply(&self.router1, x)))
    }

    /// Per-expert combination weights `[B, N, E]` (zero for unselected experts), from the router's
    /// logits `z`; the experts are the `top_k` best unless `given` names them.
    pub fn weights(&self, z: Tensor<3>, given: Option<Tensor<3, Int>>) -> (Tensor<3>, Routing) {
        let (top, selected) = match given {
            Some(selected) => (z.clone().gather(2, selected.clone()), selected),
            None => top_k(z.clone(), self.top_k, 2),
        };
        let probs = softmax(z.clone(), 2);
        let w = if self.switch_gate {
            probs.clone().gather(2, selected.clone())
        } else {
            softmax(top, 2)
        };
        let full = z
            .zeros_like()
            .scatter(2, selected.clone(), w, IndexingUpdateOp::Add);
        let balance = balance(&selected, probs);
        (full, Routing { selected, balance })
    }

    /// `[B, N, D] -> [B, N, D]`: a token's output is the weighted sum, in expert order, of its
    /// selected experts' outputs. Sparse dispatch runs each expert on its own tokens only
    /// (top-k/E of the dense FLOPs; the routing is read back once per layer to size the
    /// groups); dense dispatch runs every expert on every token and lets the zero weights select.
    /// `given`: the experts chosen beforehand ([`Self::weights`]).
    pub fn forward(&self, x: Tensor<3>, given: Option<Tensor<3, Int>>) -> (Tensor<3>, Routing) {
        let (w, routing) = self.weights(self.logits(x.clone()), given);
        if self.dense {
            let [b, n, _] = w.dims();
            let y = self
                .experts
                .iter()
                .enumerate()
                .map(|(i, ex)| ex.forward(x.clone()) * w.clone().slice([0..b, 0..n, i..i + 1]))
                .reduce(|a, c| a + c)
                .expect("at least one expert");
            return (y, routing);
        }
        let [b, n, d] = x.dims();
        let e = self.experts.len();
        let (x, w) = (x.reshape([b * n, d]), w.reshape([b * n, e]));
        let chosen: Vec<i64> = routing
            .selected
            .clone()
            .into_data()
            .convert::<i64>()
            .try_into_vec()
            .expect("routing indices are integers");
        let mut y = x.zeros_like();
        for (i, expert) in self.experts.iter().enumerate() {
            let rows: Vec<i64> = chosen
                .chunks_exact(self.top_k)
                .zip(0i64..)
                .filter(|(picks, _)| picks.contains(&(i as i64)))
                .map(|(_, t)| t)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let m = rows.len();
            let idx = Tensor::<1, Int>::from_data(TensorData::new(rows, [m]), &y.device());
            let weight = w.clone().select(0, idx.clone()).slice([0..m, i..i + 1]);
            let out = expert.forward(x.clone().select(0, idx.clone())) * weight;
            y = y.select_assign(0, idx, out, IndexingUpdateOp::Add);
        }
        (y.reshape([b, n, d]), routing)
    }
}

/// [`Routing::balance`] of the choices `selected: [B, N, k]` and the router's softmax `probs:
/// [B, N, E]`.
fn balance(selected: &Tensor<3, Int>, probs: Tensor<3>) -> Tensor<1> {
    let [b, n, e] = probs.dims();
    let k = selected.dims()[2];
    let device = probs.device();
    let picks = Tensor::ones([b, n, k], &device) / k as f64;
    let assigned = Tensor::zeros([b, n, e], &device).scatter(
        2,
        selected.clone(),
        picks,
        IndexingUpdateOp::Add,
    );
    let g = rows::groups(b * n, &device);
    let mean = |t: Tensor<3>| rows::mean_rows(t.reshape([g, b * n / g, e])).reshape([e]);
    (mean(assigned) * mean(probs)).sum() * e as f64
}

/// `T = LN(T + FlowAttn(T)); T = LN(T + MoE(T))` (post-norm, [CHOICE] 14).
#[derive(Module, Debug)]
pub struct BiFusion {
    pub attn: FlowAttention,
    pub norm1: LayerNorm,
    pub moe: Moe,
    pub norm2: LayerNorm,
}

impl BiFusion {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Self {
        let ln = || LayerNorm::new(cfg.width, cfg.ln_eps, device);
        Self {
            attn: FlowAttention::new(cfg.width, cfg.heads, cfg.flow_eps, device),
            norm1: ln(),
            moe: Moe::new(cfg, device),
            norm2: ln(),
        }
    }

    /// `given`: the experts chosen beforehand ([`Moe::weights`]).
    pub fn forward(&self, t: Tensor<3>, given: Option<Tensor<3, Int>>) -> (Tensor<3>, Routing) {
        let t = self.norm1.forward(t.clone() + self.attn.forward(t));
        let (m, routing) = self.moe.forward(t.clone(), given);
        (self.norm2.forward(t + m), routing)
    }
}
