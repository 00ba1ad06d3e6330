//! The training signal (spec 4): classification loss with adaptive temperature on the five
//! supervised logit vectors, plus the essential loss on virtual correspondences and, where
//! asked for, the experts' load-balancing term.

use burn::prelude::*;
use burn::tensor::activation::log_sigmoid;
use corrmoe_model::{Output, episym};

/// Loss hyper-parameters (from `train.*`).
#[derive(Clone, Debug)]
pub struct LossConfig {
    /// Inlier iff the GT epipolar distance is below this (1e-4).
    pub label_threshold: f64,
    /// Weight tau of the essential term (0.5).
    pub ess_weight: f64,
    /// Global step from which the essential term is added (20k).
    pub ess_start: u64,
    /// Per-point clamp of the essential term (0.1).
    pub ess_margin: f64,
    /// Weight of the experts' load-balancing term (0: left out).
    pub balance_weight: f64,
}

/// The loss of one step, every term still on the device.
pub struct Loss {
    pub total: Tensor<1>,
    /// The five classification terms, in the order of [`Output::logits`].
    pub classification: Vec<Tensor<1>>,
    /// The essential term (unweighted); zero before the warm-up ends.
    pub essential: Tensor<1>,
    /// The experts' load-balancing term (unweighted; `Output::balance`).
    pub balance: Tensor<1>,
}

/// CLNet's weighted BCE with adaptive temperature for one logit vector `o: [B, n]` against GT
/// distances `d: [B, n]`: positives are weighted by `max(#neg / #pos, 1)` per sample and their
/// logits scaled by `exp(-|d - th| / th)`.
pub fn classification(o: Tensor<2>, d: Tensor<2>, th: f64) -> Tensor<1> {
    let d = d.detach();
    let pos = d.clone().lower_elem(th).float();
    let neg = pos.clone().neg() + 1.0;
    let n_pos = pos.clone().sum_dim(1).clamp_min(1.0);
    let n_neg = neg.clone().sum_dim(1).clamp_min(1.0);
    let pos_weight = (n_neg / n_pos).clamp_min(1.0); // [B,1]
    let temp = ((d - th).abs().neg() / th).exp() * pos.clone() + neg.clone();
    let z = o * temp;
    let l = pos * pos_weight * log_sigmoid(z.clone()) + neg * log_sigmoid(z.neg());
    l.neg().mean()
}

/// `mean_{b,i} min(episym(virtual pair i; E-hat_b), margin)` over `virt: [B, 400, 4]`.
pub fn essential(e_hat: Tensor<2>, virt: Tensor<3>, margin: f64) -> Tensor<1> {
    let [b, v, _] = virt.dims();
    let d = episym(
        virt.clone().slice([0..b, 0..v, 0..2]),
        virt.slice([0..b, 0..v, 2..4]),
        e_hat,
    );
    d.clamp_max(margin).mean()
}

impl LossConfig {
    pub fn new(t: &corrmoe_config::TrainConfig) -> Self {
        Self {
            label_threshold: t.label_threshold,
            ess_weight: t.ess_weight,
            ess_start: t.ess_start,
            ess_margin: t.ess_margin,
            balance_weight: t.balance_weight,
        }
    }

    /// `L = sum of the 5 classification terms + tau * L_ess` (the latter from `ess_start`),
    /// `+ balance_weight * L_balance` where that weight is not 0.
    pub fn loss(&self, out: &Output, virt: Tensor<3>, step: u64) -> Loss {
        let labels = out.labels.as_ref().expect("training forward needs labels");
        let classification: Vec<Tensor<1>> = out
            .logits
            .iter()
            .zip(labels)
            .map(|(o, d)| classification(o.clone(), d.clone(), self.label_threshold))
            .collect();
        let essential = essential(out.e_hat.clone(), virt, self.ess_margin);
        let cls = classification
            .iter()
            .cloned()
            .reduce(|a, b| a + b)
            .expect("five terms");
        let mut total = if step >= self.ess_start {
            cls + essential.clone() * self.ess_weight
        } else {
            cls
        };
        if self.balance_weight > 0.0 {
            total = total + out.balance.clone() * self.balance_weight;
        }
        Loss {
            total,
            classification,
            essential,
            balance: out.balance.clone(),
        }
    }
}
