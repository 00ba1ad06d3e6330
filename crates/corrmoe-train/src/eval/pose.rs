//! The two pose paths (spec §6.3a and b), the robust estimator's settings, seeds and names, and
//! the classical baseline on all matches.

use corrmoe_config::{EightPoint, EvalConfig, ModelConfig, RansacProtocol, Refine};
use corrmoe_data::EvalItem;
use corrmoe_geometry::{
    Pose, RansacParams, estimate_essential, estimate_essential_weighted, pixel_threshold,
    recover_pose,
};
use nalgebra::Matrix3;

use crate::error::{Context, Result};

use super::Points;
use super::Prediction;
use super::pass::points;

/// The classical pipeline on all matches, no network: the robust estimator's `Ê` (threshold,
/// confidence and iterations from `cfg`, sampler seeded by [`pair_seed`] from `seed` and the
/// pair's index, as a model's RANSAC path) and `ŷ` = symmetric epipolar distance under it.
/// `evaluate(pairs, cfg, None, |item| ransac_baseline(item, cfg, seed))` then scores it exactly
/// as a network is scored.
///
/// The baseline's pose is therefore the direct path's: `recover_pose` under the RANSAC `Ê` on
/// the points with `ŷ < pose_threshold`, not on the estimator's Sampson inliers. Both masks are
/// consistent with the same `Ê`, so they only decide which of its four decompositions wins the
/// cheirality vote and agree on practically every pair (a test checks this on the real
/// fixture); doing it this way keeps one scoring path for every method. A pair where the
/// estimator finds no model gives [`Prediction::failure`]; only a malformed batch, or a
/// threshold in pixels for a pair without intrinsics, is an error.
pub fn ransac_baseline(item: &EvalItem, cfg: &EvalConfig, seed: u64) -> Result<Prediction> {
    let batch = &item.batch;
    let (p1, p2) = points(batch)?;
    let index = *batch
        .indices
        .first()
        .context("an evaluation batch names its pair")?;
    let params = ransac_params(cfg, item.intrinsics.as_ref(), pair_seed(seed, index))?;
    match estimate_essential(&p1, &p2, &params) {
        Ok(est) => Prediction::from_essential(batch, &est.e),
        Err(_) => Ok(Prediction::failure(batch.n)),
    }
}

/// The robust estimator's settings from `cfg` for a pair with intrinsics `cameras` (`(K1, K2)`),
/// its sampler seeded with `seed` (see [`pair_seed`]). Under `eval.ransac_protocol = "pixels"`
/// the threshold is `ransac_threshold_px` converted with the pair's focal lengths
/// ([`pixel_threshold`]), an error for a pair without them; under `"normalised"` it is
/// `ransac_threshold` as given.
pub fn ransac_params(
    cfg: &EvalConfig,
    cameras: Option<&(Matrix3<f64>, Matrix3<f64>)>,
    seed: u64,
) -> Result<RansacParams> {
    let threshold = match cfg.ransac_protocol {
        RansacProtocol::Normalised => cfg.ransac_threshold,
        RansacProtocol::Pixels => {
            let (k1, k2) = cameras.context(
                "eval.ransac_protocol = \"pixels\" needs the pair's intrinsics (K1s/K2s in a \
                 dump, --k1/--k2 or --cameras for pixel matches); for a threshold in normalised \
                 coordinates set eval.ransac_protocol = \"normalised\"",
            )?;
            pixel_threshold(cfg.ransac_threshold_px, k1, k2)
        }
    };
    Ok(RansacParams {
        threshold,
        confidence: cfg.ransac_confidence,
        max_iterations: cfg.ransac_max_iters,
        seed,
        ..RansacParams::default()
    })
}

/// The method name of [`ransac_baseline`]'s results.
pub const BASELINE: &str = "ransac-baseline";

/// What [`ransac_baseline`]'s Ê is, for [`Evaluation::estimated_by`].
pub fn baseline_estimator(cfg: &EvalConfig) -> String {
    format!(
        "corrmoe's RANSAC on all matches, {}",
        ransac_threshold_label(cfg)
    )
}

/// What a network's Ê is (its weighted eight-point in the configured frames, then the
/// configured refinement), for [`Evaluation::estimated_by`].
pub fn network_estimator(model: &ModelConfig) -> String {
    let frames = match model.eight_point {
        EightPoint::Plain => "normalised coordinates as given",
        EightPoint::Hartley => "Hartley's frames",
    };
    let refined = match model.refine {
        Refine::None => "unrefined",
        Refine::Sampson => "refined by LM on the weighted Sampson residuals",
    };
    format!("the network's weighted eight-point in {frames}, {refined}")
}

/// The RANSAC threshold as `cfg` gives it, with its unit (for tables and messages).
pub fn ransac_threshold_label(cfg: &EvalConfig) -> String {
    match cfg.ransac_protocol {
        RansacProtocol::Pixels => format!("{} px", cfg.ransac_threshold_px),
        RansacProtocol::Normalised => format!("{:e} normalised", cfg.ransac_threshold),
    }
}

/// The sampler seed of the pair at `index` of a pass under the user's `seed`: distinct for every
/// pair and seed, so a rerun reproduces the numbers and another `seed` draws other samples
/// (the RANSAC AUC of a few dozen pairs moves by points between seeds). Seed 0 gives `index`.
pub fn pair_seed(seed: u64, index: usize) -> u64 {
    (seed << 32).wrapping_add(index as u64)
}

/// CLNet `estimate_pose_from_E`: the decomposition of `Ê` with most masked points in front of
/// both cameras; `None` when `Ê` is unusable or no masked point passes.
pub fn direct_pose(
    e: &Matrix3<f64>,
    p1: &[[f64; 2]],
    p2: &[[f64; 2]],
    mask: &[bool],
) -> Option<Pose> {
    if !(e.iter().all(|v| v.is_finite()) && e.norm() > 0.0) {
        return None;
    }
    let rp = recover_pose(e, p1, p2, Some(mask)).ok()?;
    (rp.num_inliers > 0).then_some(rp.pose)
}

/// CLNet `estimate_pose_norm_kpts` on the masked points, guided by the network's `weights`
/// where given (PROSAC in their order, the local optimisation weighted by them:
/// [`estimate_essential_weighted`]); `None` when fewer than five are masked or no model is found.
pub fn ransac_pose(
    p1: &[[f64; 2]],
    p2: &[[f64; 2]],
    mask: &[bool],
    weights: Option<&[f32]>,
    params: &RansacParams,
) -> Option<Pose> {
    let kept: Vec<usize> = (0..p1.len()).filter(|&i| mask[i]).collect();
    if kept.len() < 5 {
        return None;
    }
    let q1: Points = kept.iter().map(|&i| p1[i]).collect();
    let q2: Points = kept.iter().map(|&i| p2[i]).collect();
    let est = match weights {
        Some(w) => {
            let w: Vec<f64> = kept.iter().map(|&i| f64::from(w[i])).collect();
            estimate_essential_weighted(&q1, &q2, &w, params)
        }
        None => estimate_essential(&q1, &q2, params),
    }
    .ok()?;
    let rp = recover_pose(&est.e, &q1, &q2, Some(&est.inliers)).ok()?;
    (rp.num_inliers > 0).then_some(rp.pose)
}
