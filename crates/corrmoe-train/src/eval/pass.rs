//! The evaluation pass: every pair predicted, its poses recovered and scored, the metrics
//! accumulated overall and per scene.

use corrmoe_config::EvalConfig;
use corrmoe_data::{Batch, EvalItem};
use corrmoe_geometry::{
    MetricsAccumulator, Pose, PrecisionRecall, THRESHOLDS_DEG, pose_error, precision_recall,
};
use nalgebra::{Matrix3, Vector3};

use crate::error::{Context, Result, ensure};

use super::{
    Evaluation, PairPose, PairResult, PathMetrics, Points, Prediction, direct_pose, pair_seed,
    predicted_inliers, ransac_params, ransac_pose, split_points,
};

/// Runs `predict` on every pair and scores it (see the module docs). Data and prediction errors
/// stop the pass and name the pair; a pair whose pose cannot be recovered is a failure (∞ error),
/// not an error. `method`, `data` and `direct_estimator` of the result are empty: set them with
/// [`Evaluation::labelled`] and [`Evaluation::estimated_by`]. `ransac: Some(seed)` adds the RANSAC pose path, its sampler seeded
/// per pair by [`pair_seed`].
pub fn evaluate(
    pairs: impl Iterator<Item = corrmoe_data::Result<EvalItem>>,
    cfg: &EvalConfig,
    ransac: Option<u64>,
    mut predict: impl FnMut(&EvalItem) -> Result<Prediction>,
) -> Result<Evaluation> {
    let mut acc_direct = MetricsAccumulator::new();
    let mut acc_ransac = MetricsAccumulator::new();
    let mut per_pair = Vec::new();
    for (index, item) in pairs.enumerate() {
        let item = item.with_context(|| format!("reading evaluation pair {index}"))?;
        let label = pair_label(index, &item);
        let pred = predict(&item).with_context(|| format!("predicting {label}"))?;
        let result = score_pair(index, &item, &pred, cfg, ransac)
            .with_context(|| format!("scoring {label}"))?;
        let pr = Some(PrecisionRecall {
            precision: result.precision,
            recall: result.recall,
        });
        let scene = item.scene.as_deref();
        acc_direct.push(scene, result.direct.max(), pr);
        if let Some(r) = result.ransac {
            acc_ransac.push(scene, r.max(), pr);
        }
        per_pair.push(result);
    }
    let block = |acc: &MetricsAccumulator| {
        let report = acc.report();
        PathMetrics {
            overall: report.overall,
            scenes: report.scenes,
        }
    };
    Ok(Evaluation {
        method: String::new(),
        data: String::new(),
        direct_estimator: String::new(),
        direct: block(&acc_direct),
        ransac: ransac.map(|_| block(&acc_ransac)),
        thresholds_deg: THRESHOLDS_DEG,
        eval: cfg.clone(),
        per_pair,
        seed_runs: None,
    })
}

fn pair_label(index: usize, item: &EvalItem) -> String {
    match &item.name {
        Some(name) => format!("evaluation pair {index} ({name})"),
        None => format!("evaluation pair {index}"),
    }
}

/// The correspondences of a batch of one as `(x1, x2)` point lists.
pub(super) fn points(batch: &Batch) -> Result<(Points, Points)> {
    ensure!(
        batch.b == 1,
        "evaluation expects batches of one pair, got {}",
        batch.b
    );
    ensure!(
        batch.xs.len() == 4 * batch.n,
        "xs holds {} values, expected 4 x {} correspondences",
        batch.xs.len(),
        batch.n
    );
    Ok(split_points(&batch.xs))
}

fn gt_pose(batch: &Batch) -> Result<Pose> {
    ensure!(
        batch.rs.len() == 9 && batch.ts.len() == 3,
        "GT pose has {} rotation and {} translation values, expected 9 and 3",
        batch.rs.len(),
        batch.ts.len()
    );
    Ok(Pose {
        r: Matrix3::from_fn(|i, j| f64::from(batch.rs[3 * i + j])),
        t: Vector3::from_fn(|i, _| f64::from(batch.ts[i])),
    })
}

fn pair_pose(est: Option<Pose>, gt: &Pose) -> PairPose {
    match est {
        Some(p) => {
            let e = pose_error(&p, gt);
            PairPose {
                rotation_deg: e.rotation,
                translation_deg: e.translation,
            }
        }
        None => PairPose::FAILURE,
    }
}

fn score_pair(
    index: usize,
    item: &EvalItem,
    pred: &Prediction,
    cfg: &EvalConfig,
    ransac: Option<u64>,
) -> Result<PairResult> {
    let batch = &item.batch;
    let (p1, p2) = points(batch)?;
    let n = p1.len();
    ensure!(
        pred.y_hat.len() == n,
        "the prediction has {} distances for {n} correspondences",
        pred.y_hat.len()
    );
    ensure!(
        batch.ys.len() == n,
        "the pair has {} labels for {n} correspondences",
        batch.ys.len()
    );
    let gt = gt_pose(batch)?;
    let mask = predicted_inliers(&pred.y_hat, cfg.pose_threshold);
    let e = pred.essential();
    let direct = pair_pose(direct_pose(&e, &p1, &p2, &mask), &gt);
    let ransac = match ransac {
        Some(seed) => {
            let params = ransac_params(cfg, item.intrinsics.as_ref(), pair_seed(seed, index))?;
            let weights = pred.weights.as_deref().filter(|_| cfg.ransac_guided);
            let pose = ransac_pose(&p1, &p2, &mask, weights, &params);
            Some(pair_pose(pose, &gt))
        }
        None => None,
    };
    let pr = precision_recall(&pred.y_hat, &batch.ys, cfg.inlier_threshold);
    Ok(PairResult {
        index,
        scene: item.scene.clone(),
        name: item.name.clone(),
        n,
        pose_mask: mask.iter().filter(|&&m| m).count(),
        direct,
        ransac,
        precision: pr.precision,
        recall: pr.recall,
    })
}
