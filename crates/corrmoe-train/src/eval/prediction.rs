//! What a method predicts for one pair, and the point lists the pose paths read.

use corrmoe_data::Batch;
use corrmoe_geometry::sym_epipolar_distance;
use nalgebra::Matrix3;

use crate::error::Result;

use super::pass::points;

/// What a method predicts for one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// Estimated essential matrix, row-major; any scale and sign (pose recovery and the
    /// symmetric epipolar distance are invariant to both).
    pub e_hat: [f64; 9],
    /// Symmetric epipolar distance of every one of the N input correspondences under `e_hat`
    /// (the full-size verification of spec §3.3, not only the pruned survivors).
    pub y_hat: Vec<f32>,
    /// A network's solver weight of every correspondence (0 for those its pruning dropped),
    /// which guide its RANSAC path (`corrmoe_geometry::estimate_essential_weighted`); `None`
    /// for a classical method.
    pub weights: Option<Vec<f32>>,
}

impl Prediction {
    /// `Ê` and the symmetric epipolar distance of all of `batch`'s correspondences under it:
    /// what a network's head produces, and what a classical method is turned into.
    pub fn from_essential(batch: &Batch, e: &Matrix3<f64>) -> Result<Self> {
        let (p1, p2) = points(batch)?;
        Ok(Self::on_points(&p1, &p2, e))
    }

    /// `Ê` and the symmetric epipolar distance of every correspondence `(p1[i], p2[i])` under it.
    pub fn on_points(p1: &[[f64; 2]], p2: &[[f64; 2]], e: &Matrix3<f64>) -> Self {
        let y_hat = p1
            .iter()
            .zip(p2)
            .map(|(a, b)| sym_epipolar_distance(e, *a, *b) as f32)
            .collect();
        let mut e_hat = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                e_hat[3 * i + j] = e[(i, j)];
            }
        }
        Self {
            e_hat,
            y_hat,
            weights: None,
        }
    }

    /// `e_hat` as a matrix.
    pub fn essential(&self) -> Matrix3<f64> {
        Matrix3::from_row_slice(&self.e_hat)
    }

    /// The prediction of a method that found no model: every pose path fails and no
    /// correspondence is predicted to be an inlier (P = R = 0).
    pub fn failure(n: usize) -> Self {
        Self {
            e_hat: [f64::NAN; 9],
            y_hat: vec![f32::INFINITY; n],
            weights: None,
        }
    }
}

/// Point lists in the geometry crate's form.
pub type Points = Vec<[f64; 2]>;

/// `[x1, y1, x2, y2]` rows (flattened) as `(x1, x2)` point lists.
pub fn split_points(xs: &[f32]) -> (Points, Points) {
    xs.chunks_exact(4)
        .map(|c| {
            let c = |k: usize| f64::from(c[k]);
            ([c(0), c(1)], [c(2), c(3)])
        })
        .unzip()
}

/// `ŷ < threshold`: the correspondences a prediction calls inliers.
pub fn predicted_inliers(y_hat: &[f32], threshold: f64) -> Vec<bool> {
    y_hat.iter().map(|&y| f64::from(y) < threshold).collect()
}
