//! The network as an evaluation method: pairs in, E-hat, the full-size distances and the solver's
//! per-match weights out. `eval` (one pair at a time) and `prune` (batches of equal-N pairs)
//! share [`predict_pairs`], so they cannot disagree.

use burn::prelude::*;
use corrmoe_config::Refine;
use corrmoe_data::Batch;
use corrmoe_geometry::refine_essential;
use corrmoe_model::eight_point::solver_weights;
use corrmoe_model::{CorrMoe, PmixNoise};

use crate::device::{indices_to_host, to_host};
use crate::error::Result;
use crate::eval::{Prediction, split_points};

/// The Cauchy loss scale's floor of [`Refine::Sampson`], in calibrated coordinates (well below
/// any keypoint's localisation error; it only keeps the scale finite on exact data).
const REFINE_FLOOR: f64 = 1e-7;

/// `xs`: `b` pairs of `n` normalised correspondences each, `[b, n, 4]` flattened. `model` should
/// be a `valid()` copy (batch norm on running statistics, PMix off), so pairs of a batch do not
/// interact.
pub fn predict_pairs(
    model: &CorrMoe,
    xs: Vec<f32>,
    b: usize,
    n: usize,
    device: &Device,
) -> Result<Vec<Prediction>> {
    let host = (model.refine != Refine::None).then(|| xs.clone());
    let xs = Tensor::<3>::from_data(TensorData::new(xs, [b, n, 4]), device);
    let out = model.forward(xs, None, &PmixNoise::off());
    let [idx1, idx2] = out.kept;
    let solver = to_host(solver_weights(out.w2))?;
    let kept = indices_to_host(idx1.gather(1, idx2))?;
    let e = to_host(out.e_hat)?;
    let y = to_host(out.y_hat)?;
    let n2 = kept.len() / b;
    Ok((0..b)
        .map(|i| {
            let mut e_hat = [0.0f64; 9];
            for (d, s) in e_hat.iter_mut().zip(&e[9 * i..9 * i + 9]) {
                *d = f64::from(*s);
            }
            let mut weights = vec![0.0f32; n];
            for (&k, &w) in kept[n2 * i..n2 * (i + 1)]
                .iter()
                .zip(&solver[n2 * i..n2 * (i + 1)])
            {
                weights[k as usize] = w;
            }
            let prediction = Prediction {
                e_hat,
                y_hat: y[n * i..n * (i + 1)].to_vec(),
                weights: Some(weights),
            };
            match &host {
                Some(xs) => refine(prediction, &xs[4 * n * i..4 * n * (i + 1)]),
                None => prediction,
            }
        })
        .collect())
}

/// [`Refine::Sampson`]: E-hat moved by LM on the Sampson residuals of `xs` (`[n, 4]` flattened),
/// each weighted by the prediction's solver weight, and the distances of all `xs` recomputed
/// under it. A failed refinement leaves the prediction as it was.
pub fn refine(prediction: Prediction, xs: &[f32]) -> Prediction {
    let (p1, p2) = split_points(xs);
    let Some(weights) = &prediction.weights else {
        return prediction;
    };
    // the matches the solver weighs (the pruned ones carry weight 0)
    let (pts, w): (Vec<[f64; 4]>, Vec<f64>) = p1
        .iter()
        .zip(&p2)
        .zip(weights)
        .filter(|(_, w)| **w > 0.0)
        .map(|((a, b), w)| ([a[0], a[1], b[0], b[1]], f64::from(*w)))
        .unzip();
    match refine_essential(&prediction.essential(), &pts, &w, REFINE_FLOOR) {
        Some(e) => Prediction {
            weights: prediction.weights,
            ..Prediction::on_points(&p1, &p2, &e)
        },
        None => prediction,
    }
}

/// One pair (a batch of one): what `eval` scores.
pub fn predict(model: &CorrMoe, batch: &Batch, device: &Device) -> Result<Prediction> {
    let mut out = predict_pairs(model, batch.xs.clone(), 1, batch.n, device)?;
    Ok(out.remove(0))
}
