//! Pair ids and two-view geometries in COLMAP's terms (`database.cc`, `two_view_geometry.h`).

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// COLMAP's `kMaxNumImages`: image ids lie below it, and a pair id packs two of them.
const MAX_IMAGES: u64 = 2_147_483_647;

/// COLMAP's id of the pair of images `a` and `b`, in either order: the smaller id first,
/// `pair_id = id1 * 2147483647 + id2`.
pub fn pair_id(a: u32, b: u32) -> u64 {
    let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
    u64::from(lo) * MAX_IMAGES + u64::from(hi)
}

/// The two image ids of a pair id, smaller first.
pub fn image_ids(pair_id: u64) -> (u32, u32) {
    ((pair_id / MAX_IMAGES) as u32, (pair_id % MAX_IMAGES) as u32)
}

/// COLMAP's `TwoViewGeometry::ConfigurationType` codes that corrmoe writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Config {
    /// Too few inliers for a geometry (COLMAP's code when verification fails).
    Degenerate = 1,
    /// An essential matrix: the cameras' intrinsics are known.
    Calibrated = 2,
    /// A fundamental matrix only: the intrinsics are a guess.
    Uncalibrated = 3,
}

/// What COLMAP's geometric verification stores for a pair: the inlier matches (keypoint
/// indices of the first and second image) and the models, all in the first-to-second direction.
/// Matrices are row-major, `qvec` is `(w, x, y, z)`; `qvec, tvec` map the first camera's frame to
/// the second's (`x2 = R x1 + t`).
#[derive(Debug, Clone, PartialEq)]
pub struct TwoViewGeometry {
    pub config: Config,
    pub matches: Vec<[u32; 2]>,
    pub f: [f64; 9],
    pub e: [f64; 9],
    pub h: [f64; 9],
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
}

impl TwoViewGeometry {
    /// A failed verification: no inliers, zero models and pose (COLMAP's "none").
    pub fn degenerate() -> Self {
        Self {
            config: Config::Degenerate,
            matches: Vec::new(),
            f: [0.0; 9],
            e: [0.0; 9],
            h: [0.0; 9],
            qvec: [0.0; 4],
            tvec: [0.0; 3],
        }
    }

    /// The same geometry seen from the second image (COLMAP's `TwoViewGeometry::Invert`): match
    /// columns swapped, F and E transposed, H inverted and the pose inverted (a zero H or pose,
    /// COLMAP's "none", stays zero).
    pub fn inverted(&self) -> Self {
        let m = |v: &[f64; 9]| Matrix3::from_row_slice(v);
        let rows = |m: Matrix3<f64>| -> [f64; 9] { std::array::from_fn(|k| m[(k / 3, k % 3)]) };
        let (qvec, tvec) = if self.qvec == [0.0; 4] {
            (self.qvec, self.tvec)
        } else {
            let [w, x, y, z] = self.qvec;
            let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).inverse();
            let t = -(q * Vector3::from(self.tvec));
            ([q.w, q.i, q.j, q.k], t.into())
        };
        Self {
            config: self.config,
            matches: self.matches.iter().map(|&[a, b]| [b, a]).collect(),
            f: rows(m(&self.f).transpose()),
            e: rows(m(&self.e).transpose()),
            h: m(&self.h).try_inverse().map_or(self.h, rows),
            qvec,
            tvec,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_ids_put_the_smaller_image_first() {
        assert_eq!(pair_id(1, 2), 2_147_483_649);
        assert_eq!(pair_id(2, 1), pair_id(1, 2));
        assert_eq!(pair_id(7, 3), 3 * 2_147_483_647 + 7);
        assert_eq!(image_ids(pair_id(9, 4)), (4, 9));
    }

    #[test]
    fn inverting_twice_gives_the_geometry_back_and_the_pose_inverts() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.3, 0.2);
        let t = Vector3::new(0.3, -0.1, 0.9);
        let g = TwoViewGeometry {
            config: Config::Calibrated,
            matches: vec![[1, 5], [2, 7]],
            f: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0],
            e: [0.0, -1.0, 0.5, 1.0, 0.0, -2.0, -0.5, 2.0, 0.0],
            h: [0.0; 9],
            qvec: [q.w, q.i, q.j, q.k],
            tvec: t.into(),
        };
        let back = g.inverted();
        assert_eq!(back.matches, vec![[5, 1], [7, 2]]);
        assert_eq!((back.f[1], back.f[3]), (4.0, 2.0));
        assert_eq!(back.h, [0.0; 9]);
        let none = TwoViewGeometry::degenerate().inverted();
        assert_eq!((none.qvec, none.tvec), ([0.0; 4], [0.0; 3]));
        // x2 = R x1 + t and x1 = R' x2 + t' for a point x1.
        let x1 = Vector3::new(0.2, 0.4, 3.0);
        let x2 = q * x1 + t;
        let [w, i, j, k] = back.qvec;
        let r = UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k));
        assert!((r * x2 + Vector3::from(back.tvec) - x1).norm() < 1e-12);
        let again = back.inverted();
        assert_eq!(again.matches, g.matches);
        assert_eq!(again.f, g.f);
        assert!((Vector3::from(again.tvec) - t).norm() < 1e-12);
    }
}
