//! Pruning pairs with a trained model, as `prune`, `match` and the COLMAP commands run it: the
//! network on batches of equal-size pairs, the kept correspondences, and `eval`'s two pose paths
//! on each pair.

use std::collections::BTreeMap;

use burn::prelude::*;
use corrmoe_config::EvalConfig;
use corrmoe_geometry::Pose;
use corrmoe_model::CorrMoe;
use nalgebra::Matrix3;

use crate::error::{Context, Result};
use crate::eval;
use crate::predict::predict_pairs;

/// One pair to prune: its normalised correspondences and what names it.
pub struct Input {
    /// Position in the input file.
    pub index: usize,
    pub name: Option<String>,
    pub scene: Option<String>,
    /// `[x1, y1, x2, y2]` rows, flattened, normalised by K^-1.
    pub xs: Vec<f32>,
    /// `(K1, K2)` where known: what a RANSAC threshold in pixels needs.
    pub intrinsics: Option<(Matrix3<f64>, Matrix3<f64>)>,
}

impl Input {
    pub fn n(&self) -> usize {
        self.xs.len() / 4
    }

    /// `pair INDEX (NAME)`, for messages.
    pub fn label(&self) -> String {
        match &self.name {
            Some(name) => format!("pair {} ({name})", self.index),
            None => format!("pair {}", self.index),
        }
    }
}

/// What the network decided about one pair.
pub struct Pruned {
    /// `ŷ < eval.inlier_threshold` (the decision `eval`'s precision/recall score).
    pub mask: Vec<bool>,
    pub weights: Vec<f32>,
    pub y_hat: Vec<f32>,
    pub e_hat: [f64; 9],
    /// `eval`'s direct pose: `recover_pose(Ê)` on `ŷ < eval.pose_threshold`; `None` = failure.
    pub pose: Option<Pose>,
    /// `eval`'s RANSAC pose on the same points, when asked for; inner `None` = failure.
    pub ransac: Option<Option<Pose>>,
}

/// The network and `eval`'s pose paths on `pairs`, in their order; equal-N pairs share a pass of
/// at most `batch` pairs. The RANSAC sampler of a pair is seeded with its index, as `eval` does.
pub fn prune(
    model: &CorrMoe,
    pairs: &[Input],
    cfg: &EvalConfig,
    ransac: bool,
    batch: usize,
    device: &Device,
) -> Result<Vec<Pruned>> {
    let mut by_n: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, p) in pairs.iter().enumerate() {
        by_n.entry(p.n()).or_default().push(i);
    }
    let mut out: Vec<Option<Pruned>> = pairs.iter().map(|_| None).collect();
    for (n, members) in by_n {
        for group in members.chunks(batch) {
            let xs = group
                .iter()
                .flat_map(|&i| pairs[i].xs.iter().copied())
                .collect();
            let preds = predict_pairs(model, xs, group.len(), n, device).with_context(|| {
                let labels: Vec<String> = group.iter().map(|&i| pairs[i].label()).collect();
                format!("running the network on {}", labels.join(", "))
            })?;
            for (&i, pred) in group.iter().zip(preds) {
                let p = &pairs[i];
                let (p1, p2) = eval::split_points(&p.xs);
                let e = pred.essential();
                let weights = pred.weights.unwrap_or_default();
                let y_hat = pred.y_hat;
                let pose_mask = eval::predicted_inliers(&y_hat, cfg.pose_threshold);
                let pose = eval::direct_pose(&e, &p1, &p2, &pose_mask);
                let ransac = match ransac {
                    true => {
                        // eval's default seed: the same pose as `eval --ransac`
                        let seed = eval::pair_seed(0, p.index);
                        let params = eval::ransac_params(cfg, p.intrinsics.as_ref(), seed)
                            .with_context(|| p.label())?;
                        let guide = cfg.ransac_guided.then_some(weights.as_slice());
                        Some(eval::ransac_pose(&p1, &p2, &pose_mask, guide, &params))
                    }
                    false => None,
                };
                out[i] = Some(Pruned {
                    mask: eval::predicted_inliers(&y_hat, cfg.inlier_threshold),
                    weights,
                    y_hat,
                    e_hat: pred.e_hat,
                    pose,
                    ransac,
                });
            }
        }
    }
    Ok(out
        .into_iter()
        .map(|p| p.expect("every pair ran"))
        .collect())
}
