//! Pixels to the normalised coordinates the network reads, with the lens distortion removed
//! first: a distorted keypoint normalised by `K^-1` alone lies off its epipolar line, and the
//! labels computed from it would be wrong without any error.

use opencv::core::{Mat, Point2d, TermCriteria, TermCriteria_Type, Vector};

use crate::error::{Result, cv};

/// Lens distortion in OpenCV's terms (COLMAP's OPENCV model; RADIAL is `k1, k2`, SIMPLE_RADIAL
/// `k1`): radial `k1, k2`, tangential `p1, p2`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
}

impl Distortion {
    pub fn is_none(&self) -> bool {
        *self == Self::default()
    }
}

/// Normalised coordinates of pixels `points` of a camera with intrinsics `k` (row-major 3x3) and
/// distortion `d`: `K^-1 [u v 1]` without distortion; with it, OpenCV's iterative inversion of
/// the distortion model (run to convergence, not its default 5 steps), which needs `k` without
/// skew, as every COLMAP camera is.
pub fn undistort_points(
    points: &[[f64; 2]],
    k: &[[f64; 3]; 3],
    d: &Distortion,
) -> Result<Vec<[f64; 2]>> {
    if d.is_none() {
        return Ok(points.iter().map(|&p| pinhole(p, k)).collect());
    }
    let at = || "undistorting keypoints".to_string();
    let src: Vector<Point2d> = points.iter().map(|p| Point2d::new(p[0], p[1])).collect();
    let camera = Mat::from_slice_2d(&[k[0], k[1], k[2]]).map_err(cv(at))?;
    let values = [d.k1, d.k2, d.p1, d.p2];
    let coeffs = Mat::from_slice(&values).map_err(cv(at))?;
    let mut dst: Vector<Point2d> = Vector::new();
    let criteria = TermCriteria::new(
        TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
        100,
        1e-12,
    )
    .map_err(cv(at))?;
    opencv::calib3d::undistort_points_iter(
        &src,
        &mut dst,
        &camera,
        &coeffs,
        &opencv::core::no_array(),
        &opencv::core::no_array(),
        criteria,
    )
    .map_err(cv(at))?;
    Ok(dst.iter().map(|p| [p.x, p.y]).collect())
}

/// `K^-1 [u v 1]` for an upper-triangular `K` (skew allowed).
fn pinhole([u, v]: [f64; 2], k: &[[f64; 3]; 3]) -> [f64; 2] {
    let y = (v - k[1][2]) / k[1][1];
    let x = (u - k[0][2] - k[0][1] * y) / k[0][0];
    [x, y]
}
