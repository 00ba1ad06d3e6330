//! One pruning module ("stage", spec 2.0): stem, PMix, implicit and explicit branches,
//! Bi-Fusion MoE stack and the prediction layer.

use burn::module::Module;
use burn::nn::Linear;
use burn::prelude::*;

use crate::affine::apply;
use crate::knn::knn_indices;
use crate::layers::{Activation, BatchNorm, ResBlock, linear};
use crate::mdab::{AnnularConv, Mdab};
use crate::moe::BiFusion;
use crate::order_aware::OrderAware;
use crate::pmix::{PmixDraw, SITES_PER_STAGE, mix};
use corrmoe_config::ModelConfig;

/// Stage 2's extra head on the kept points: `ResBlock(C) -> Linear(C -> 2)` (inlier logit and
/// solver log-weight).
#[derive(Module, Debug)]
pub struct SolverHead {
    pub block: ResBlock,
    pub out: Linear,
}

#[derive(Module, Debug)]
pub struct PruningStage {
    pub stem: Linear,
    pub stem_bn: BatchNorm,
    pub stem_blocks: Vec<ResBlock>,
    pub implicit: OrderAware,
    pub mdab: Mdab,
    pub annular: AnnularConv,
    /// Only where the Bi-Fusion width differs from 2C (the compact variant).
    pub reduce: Option<ResBlock>,
    pub linear0: Linear,
    pub fusion: Vec<BiFusion>,
    pub pred: ResBlock,
    pub linear1: Linear,
    pub head: Option<SolverHead>,
    pub k: usize,
    pub pmix_eps: f64,
}

/// What a stage computes for its `N` input points.
pub struct StageFeatures {
    /// Auxiliary logits `[B, N]`.
    pub w0: Tensor<2>,
    /// Main logits `[B, N]`, which drive pruning.
    pub w1: Tensor<2>,
    /// Prediction features `[B, N, C]`.
    pub h: Tensor<3>,
    /// The kNN graph `[B, N, k]` of the edge features.
    pub graph: Tensor<3, Int>,
    /// Selected experts `[B, N, top_k]` of every Bi-Fusion layer.
    pub routing: Vec<Tensor<3, Int>>,
    /// The load-balancing term of every Bi-Fusion layer (`moe::Routing::balance`).
    pub balance: Vec<Tensor<1>>,
}

impl PruningStage {
    pub fn new(cfg: &ModelConfig, cin: usize, k: usize, head: bool, device: &Device) -> Self {
        let (c, d) = (cfg.channels, cfg.width);
        Self {
            stem: linear(cin, c, device),
            stem_bn: BatchNorm::new(c, device),
            stem_blocks: (0..cfg.stem_resblocks)
                .map(|_| ResBlock::new(c, c, device))
                .collect(),
            implicit: OrderAware::new(c, cfg.clusters, cfg.oa_filters, device),
            mdab: Mdab::new(c, k, device),
            annular: AnnularConv::new(c, k, device),
            reduce: (d != 2 * c).then(|| ResBlock::new(2 * c, d, device)),
            linear0: linear(d, 1, device),
            fusion: (0..cfg.stack_depth)
                .map(|_| BiFusion::new(cfg, device))
                .collect(),
            pred: ResBlock::new(d, c, device),
            linear1: linear(c, 1, device),
            head: head.then(|| SolverHead {
                block: ResBlock::new(c, c, device),
                out: linear(c, 2, device),
            }),
            k,
            pmix_eps: cfg.pmix.eps,
        }
    }

    /// `x: [B, N, Cin]`; `pmix`: this stage's three PMix draws; `given`: the kNN graph and each
    /// Bi-Fusion layer's experts chosen beforehand (by another run: [`crate::network::Choices`]),
    /// else the stage chooses them.
    pub fn forward(
        &self,
        x: Tensor<3>,
        pmix: &[Option<PmixDraw>],
        given: Option<(Tensor<3, Int>, &[Tensor<3, Int>])>,
    ) -> StageFeatures {
        assert_eq!(pmix.len(), SITES_PER_STAGE);
        let [b, n, _] = x.dims();
        let eps = self.pmix_eps;
        let f = self
            .stem_bn
            .forward_then(apply(&self.stem, x), Activation::Relu);
        let f = self.stem_blocks.iter().fold(f, |f, blk| blk.forward(f));
        let fm = mix(f, pmix[0].as_ref(), eps);
        let fi = mix(self.implicit.forward(fm.clone()), pmix[1].as_ref(), eps);
        let (graph, routes) = match given {
            Some((graph, routes)) => (graph, Some(routes)),
            None => (knn_indices(fm.clone(), self.k), None),
        };
        let ge = self.annular.forward(self.mdab.forward(fm, graph.clone()));
        let ge = mix(ge, pmix[2].as_ref(), eps);
        let mut t = Tensor::cat(vec![fi, ge], 2); // [B,N,2C]
        if let Some(reduce) = &self.reduce {
            t = reduce.forward(t);
        }
        let w0 = apply(&self.linear0, t.clone()).reshape([b, n]);
        let (mut routing, mut balance) = (Vec::new(), Vec::new());
        for (i, layer) in self.fusion.iter().enumerate() {
            let (next, r) = layer.forward(t, routes.map(|r| r[i].clone()));
            t = next;
            routing.push(r.selected);
            balance.push(r.balance);
        }
        let h = self.pred.forward(t);
        let w1 = apply(&self.linear1, h.clone()).reshape([b, n]);
        StageFeatures {
            w0,
            w1,
            h,
            graph,
            routing,
            balance,
        }
    }

    /// Stage 2's head on gathered features `[B, n, C] -> [B, n, 2]`.
    pub fn solver_logits(&self, h: Tensor<3>) -> Tensor<3> {
        let head = self
            .head
            .as_ref()
            .expect("only the last stage has a solver head");
        apply(&head.out, head.block.forward(h))
    }
}
