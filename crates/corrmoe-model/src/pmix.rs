//! Progressive MixStyle (spec 2.6): mixes per-instance channel statistics between the samples
//! of a mini-batch. The model holds no randomness: a [`PmixSampler`] owned by the trainer draws
//! the decisions for all six PMix sites of a step, so a run is reproducible from its RNG state.

use burn::prelude::*;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_distr::{Beta, Distribution};

use crate::rows;

/// PMix sites per stage: after the stem, at the end of the implicit and the explicit branch.
pub const SITES_PER_STAGE: usize = 3;
/// Both stages.
pub const SITES: usize = 2 * SITES_PER_STAGE;

/// One site's draw: the mixing weight per sample and the partner permutation.
#[derive(Clone, Debug, PartialEq)]
pub struct PmixDraw {
    pub lambda: Vec<f32>,
    pub perm: Vec<usize>,
}

impl PmixDraw {
    /// Each sample mixed with itself: the identity, up to rounding, through the same operations
    /// as a real draw.
    pub fn identity(batch: usize) -> Self {
        Self {
            lambda: vec![1.0; batch],
            perm: (0..batch).collect(),
        }
    }
}

/// The draws of one training step; `None` at a site means "not applied this step".
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PmixNoise {
    pub sites: [Option<PmixDraw>; SITES],
}

impl PmixNoise {
    /// No mixing anywhere (evaluation, or a deterministic comparison run).
    pub fn off() -> Self {
        Self::default()
    }
}

/// Draws PMix decisions: one Bernoulli(p) per site, `lambda ~ Beta(alpha, alpha)` per sample,
/// a uniform random permutation of the batch.
///
/// A site that is off this step gets [`PmixDraw::identity`], not `None`: every training step
/// then runs the same operations, so a GPU fuses, compiles and tunes them once rather than for
/// each combination of sites met. (`PmixNoise::off()` still skips PMix entirely.)
#[derive(Clone, Debug)]
pub struct PmixSampler {
    pub p: f64,
    pub alpha: f64,
}

impl PmixSampler {
    pub fn sample<R: Rng>(&self, batch: usize, rng: &mut R) -> PmixNoise {
        let beta = Beta::new(self.alpha, self.alpha).expect("PMix alpha must be positive");
        let mut noise = PmixNoise::off();
        for site in noise.sites.iter_mut() {
            if rng.random::<f64>() <= self.p {
                let lambda = (0..batch).map(|_| beta.sample(rng) as f32).collect();
                let mut perm: Vec<usize> = (0..batch).collect();
                perm.shuffle(rng);
                *site = Some(PmixDraw { lambda, perm });
            } else {
                *site = Some(PmixDraw::identity(batch));
            }
        }
        noise
    }
}

/// Apply one draw to `x: [B, N, C]` during training (the identity on a device without autodiff):
/// normalise each (sample, channel) by its detached mean and unbiased standard deviation over the
/// points, then re-style with the mixed statistics.
pub fn mix(x: Tensor<3>, draw: Option<&PmixDraw>, eps: f64) -> Tensor<3> {
    let Some(draw) = draw else { return x };
    if !x.device().is_autodiff() {
        return x; // evaluation: PMix is the identity
    }
    let [b, n, _] = x.dims();
    let device = x.device();
    let (var, mu) = statistics(x.clone().detach());
    let sigma = (var * (n as f64 / (n.max(2) - 1) as f64) + eps).sqrt();
    let lambda = Tensor::<1>::from_data(TensorData::new(draw.lambda.clone(), [b]), &device)
        .reshape([b, 1, 1]);
    let perm_idx: Vec<i64> = draw.perm.iter().map(|&i| i as i64).collect();
    let perm = Tensor::<1, Int>::from_data(TensorData::new(perm_idx, [b]), &device);
    let mixed = |s: Tensor<3>| {
        lambda.clone() * s.clone() + (lambda.clone().neg() + 1.0) * s.select(0, perm.clone())
    };
    let normed = (x - mu.clone()) / sigma.clone();
    normed * mixed(sigma) + mixed(mu)
}

/// The biased variance and the mean over the points of `x: [B, N, C]`, `[B, 1, C]` each, summed
/// in [`rows::groups`] of points.
fn statistics(x: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
    let [b, n, c] = x.dims();
    let g = rows::groups(n, &x.device());
    let x = x.reshape([b, g, n / g, c]);
    let mu = rows::mean_rows(x.clone()); // [B,1,1,C]
    let centred = x - mu.clone();
    let var = rows::mean_rows(centred.square());
    (var.reshape([b, 1, c]), mu.reshape([b, 1, c]))
}
