//! Evaluation as the field reports it (spec §6), independent of the model: a predictor maps a
//! pair to `(Ê, ŷ)`; this module turns those into poses, pose errors, AUC / mAP and P/R/F,
//! overall and per scene, in the JSON and terminal table that `corrmoe-launch eval` emits.
//!
//! Two pose paths, as CLNet's `test.py`:
//! * **direct** (headline, spec §6.3a, CLNet `estimate_pose_from_E`): `mask = ŷ < pose_threshold`
//!   over all N, `recover_pose(Ê, all points, mask)`; zero cheirality inliers = failure (∞).
//! * **RANSAC** (spec §6.3b, CLNet `estimate_pose_norm_kpts`): the robust estimator on the masked
//!   points only (fewer than 5 = failure), then `recover_pose` on its inliers. Our estimator is
//!   the geometry crate's LO-MSAC, not OpenCV's plain RANSAC (it is more accurate). Its
//!   threshold is in pixels (turned into normalised coordinates with the pair's intrinsics) or,
//!   under the papers' protocol, in normalised coordinates ([`ransac_params`]); its sampler is
//!   seeded per pair by [`pair_seed`], for a model's RANSAC path and the baseline alike, so a
//!   rerun reproduces the numbers exactly.
//!
//! P/R/F (spec §6.4) are properties of `ŷ`, not of the pose, so both blocks carry the same values.

mod json;
mod pass;
mod pose;
mod prediction;
mod result;
mod table;

pub use pass::evaluate;
pub use pose::{
    BASELINE, baseline_estimator, direct_pose, network_estimator, pair_seed, ransac_baseline,
    ransac_params, ransac_pose, ransac_threshold_label,
};
pub use prediction::{Points, Prediction, predicted_inliers, split_points};
pub use result::{Evaluation, PairPose, PairResult, PathMetrics, SeedRuns};
