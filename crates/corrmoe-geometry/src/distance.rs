//! Epipolar distances between a correspondence and an essential matrix.

use nalgebra::{Matrix3, Vector3};

fn homog(p: [f64; 2]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], 1.0)
}

/// Symmetric epipolar distance (spec §3.3, OANet/CLNet `batch_episym`): the squared residual
/// `(x̃2ᵀ E x̃1)²` times the inverse squared norms of both epipolar lines, each guarded by 1e-15.
/// Invariant to the scale of `E`; the labels and the `ŷ < θ` tests use this value.
pub fn sym_epipolar_distance(e: &Matrix3<f64>, x1: [f64; 2], x2: [f64; 2]) -> f64 {
    let (p1, p2) = (homog(x1), homog(x2));
    let ex1 = e * p1;
    let etx2 = e.transpose() * p2;
    let r = p2.dot(&ex1);
    r * r
        * (1.0 / (ex1.x * ex1.x + ex1.y * ex1.y + 1e-15)
            + 1.0 / (etx2.x * etx2.x + etx2.y * etx2.y + 1e-15))
}

/// Squared Sampson distance `(x̃2ᵀ E x̃1)² / ((E x̃1)_1² + (E x̃1)_2² + (Eᵀ x̃2)_1² + (Eᵀ x̃2)_2²)`:
/// the first-order squared geometric error OpenCV's `findEssentialMat` compares to `threshold²`.
pub fn sampson_distance(e: &Matrix3<f64>, x1: [f64; 2], x2: [f64; 2]) -> f64 {
    let (p1, p2) = (homog(x1), homog(x2));
    let ex1 = e * p1;
    let etx2 = e.transpose() * p2;
    let r = p2.dot(&ex1);
    let den = ex1.x * ex1.x + ex1.y * ex1.y + etx2.x * etx2.x + etx2.y * etx2.y;
    if den > 0.0 {
        r * r / den
    } else {
        f64::INFINITY
    }
}
