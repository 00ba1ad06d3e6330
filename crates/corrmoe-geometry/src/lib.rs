//! Two-view geometry for CorrMoE in plain `f64` (nalgebra): essential matrices, epipolar
//! distances, optimal correction, pose recovery, robust estimation and evaluation metrics.
//!
//! Conventions (spec §1, §7.1): points are calibrated (normalised) image coordinates,
//! `x_cam2 = R x_cam1 + t`, and `E = [t]x R` so that `x̃2ᵀ E x̃1 = 0`. Angles are in degrees.

pub mod correction;
pub mod distance;
mod error;
pub mod essential;
pub mod metrics;
mod poly;
pub mod pose;
mod prosac;
pub mod ransac;
pub mod refine;
pub mod solvers;

pub use correction::{CorrectedPoints, correct_matches, virtual_points};
pub use distance::{sampson_distance, sym_epipolar_distance};
pub use error::GeometryError;
pub use essential::{decompose_essential, essential_from_pose, fundamental, skew};
pub use metrics::{
    EvalReport, INLIER_THRESHOLD, MetricsAccumulator, MetricsSummary, PrecisionRecall,
    SceneSummary, THRESHOLDS_DEG, pose_auc, pose_map, precision_recall, recall_curve,
};
pub use pose::{
    DEFAULT_DISTANCE_THRESHOLD, Pose, PoseError, RecoveredPose, pose_error, recover_pose,
    recover_pose_with_threshold, rotation_error_deg, translation_error_deg, triangulate,
};
pub use ransac::{
    EssentialEstimate, RansacParams, estimate_essential, estimate_essential_weighted,
    estimate_pose, pixel_threshold,
};
pub use refine::refine_essential;
pub use solvers::{essential_eight_point, essential_five_point, project_to_essential};
