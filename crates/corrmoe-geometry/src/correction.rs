//! Hartley–Sturm optimal triangulation correction (OpenCV `correctMatches`) and the OANet virtual
//! correspondences built with it.

use nalgebra::{Matrix3, Vector3};

use crate::GeometryError;
use crate::poly;

/// Corrected image-1 and image-2 points, in input order.
pub type CorrectedPoints = (Vec<[f64; 2]>, Vec<[f64; 2]>);

/// Moves each correspondence `(x1, x2)` by the smallest total squared image displacement such that
/// `x̃2ᵀ F x̃1 = 0` exactly (Hartley & Zisserman, Algorithm 12.1; OpenCV `correctMatches`).
///
/// `F` may be any fundamental or essential matrix (scale is irrelevant). It is first replaced by
/// its nearest rank-2 matrix so that the output satisfies the constraint even for estimated,
/// not exactly singular matrices (a no-op for a true essential matrix). Pairs for which the
/// correction is undefined (a point at the epipole) are returned unchanged.
pub fn correct_matches(
    f: &Matrix3<f64>,
    pts1: &[[f64; 2]],
    pts2: &[[f64; 2]],
) -> Result<CorrectedPoints, GeometryError> {
    if pts1.len() != pts2.len() {
        return Err(GeometryError::LengthMismatch {
            what: "pts2",
            got: pts2.len(),
            expected: pts1.len(),
        });
    }
    let norm = f.norm();
    if norm == 0.0 || !norm.is_finite() {
        return Err(GeometryError::NonFinite);
    }
    let svd = (f / norm).svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let s = svd.singular_values;
    let f2 = u * Matrix3::from_diagonal(&Vector3::new(s[0], s[1], 0.0)) * vt;
    // Right and left epipoles: F e1 = 0, Fᵀ e2 = 0.
    let e1: Vector3<f64> = vt.row(2).transpose();
    let e2: Vector3<f64> = u.column(2).into_owned();

    let mut out1 = Vec::with_capacity(pts1.len());
    let mut out2 = Vec::with_capacity(pts2.len());
    for (p1, p2) in pts1.iter().zip(pts2) {
        match correct_one(&f2, &e1, &e2, *p1, *p2) {
            Some((q1, q2)) => {
                out1.push(q1);
                out2.push(q2);
            }
            None => {
                out1.push(*p1);
                out2.push(*p2);
            }
        }
    }
    Ok((out1, out2))
}

/// Rotation about the origin taking the (translated) epipole onto the x axis, plus its
/// normalised epipole third coordinate.
fn epipole_frame(e: &Vector3<f64>, p: [f64; 2]) -> Option<(Matrix3<f64>, f64)> {
    // Epipole in coordinates where the point sits at the origin: T e with T = translate(-p).
    let (ex, ey, ez) = (e.x - p[0] * e.z, e.y - p[1] * e.z, e.z);
    let n = (ex * ex + ey * ey).sqrt();
    if n <= 1e-300 || !n.is_finite() {
        return None;
    }
    let (c, s, f) = (ex / n, ey / n, ez / n);
    Some((Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0), f))
}

fn correct_one(
    f: &Matrix3<f64>,
    e1: &Vector3<f64>,
    e2: &Vector3<f64>,
    p1: [f64; 2],
    p2: [f64; 2],
) -> Option<([f64; 2], [f64; 2])> {
    let t1_inv = Matrix3::new(1.0, 0.0, p1[0], 0.0, 1.0, p1[1], 0.0, 0.0, 1.0);
    let t2_inv = Matrix3::new(1.0, 0.0, p2[0], 0.0, 1.0, p2[1], 0.0, 0.0, 1.0);
    let (r1, f1) = epipole_frame(e1, p1)?;
    let (r2, f2) = epipole_frame(e2, p2)?;
    // F'' = R2 T2^{-T} F T1^{-1} R1ᵀ has the form of H&Z eq. (12.3).
    let fpp = r2 * t2_inv.transpose() * f * t1_inv * r1.transpose();
    let (a, b, c, d) = (fpp[(1, 1)], fpp[(1, 2)], fpp[(2, 1)], fpp[(2, 2)]);

    // g(t) = t((at+b)² + f2²(ct+d)²)² − (ad − bc)(1 + f1²t²)²(at+b)(ct+d)
    let atb = [b, a];
    let ctd = [d, c];
    let q = poly::add(
        &poly::mul(&atb, &atb),
        &poly::scale(&poly::mul(&ctd, &ctd), f2 * f2),
    );
    let lhs = poly::mul(&[0.0, 1.0], &poly::mul(&q, &q));
    let w = [1.0, 0.0, f1 * f1];
    let rhs = poly::scale(
        &poly::mul(&poly::mul(&w, &w), &poly::mul(&atb, &ctd)),
        a * d - b * c,
    );
    let g = poly::add(&lhs, &poly::scale(&rhs, -1.0));

    let cost = |t: f64| {
        let u = c * t + d;
        let v = a * t + b;
        t * t / (1.0 + f1 * f1 * t * t) + u * u / (v * v + f2 * f2 * u * u)
    };
    let mut best_t = None;
    let mut best = if f1 != 0.0 || c != 0.0 {
        1.0 / (f1 * f1) + c * c / (a * a + f2 * f2 * c * c)
    } else {
        f64::INFINITY
    };
    for t in poly::real_roots(&g) {
        let s = cost(t);
        if s < best || (best.is_nan() && s.is_finite()) {
            best = s;
            best_t = Some(t);
        }
    }
    // Epipolar lines through the optimum in both rotated frames.
    let (l1, l2) = match best_t {
        Some(t) => (
            Vector3::new(t * f1, 1.0, -t),
            Vector3::new(-f2 * (c * t + d), a * t + b, c * t + d),
        ),
        None => (Vector3::new(f1, 0.0, -1.0), Vector3::new(-f2 * c, a, c)),
    };
    let closest = |l: Vector3<f64>| Vector3::new(-l.x * l.z, -l.y * l.z, l.x * l.x + l.y * l.y);
    let x1 = t1_inv * r1.transpose() * closest(l1);
    let x2 = t2_inv * r2.transpose() * closest(l2);
    if x1.z == 0.0 || x2.z == 0.0 {
        return None;
    }
    let q1 = [x1.x / x1.z, x1.y / x1.z];
    let q2 = [x2.x / x2.z, x2.y / x2.z];
    if q1.iter().chain(q2.iter()).all(|v| v.is_finite()) {
        Some((q1, q2))
    } else {
        None
    }
}

/// OANet/CLNet virtual correspondences for the essential loss (spec §4.2): the 20×20 grid
/// `arange(-1, 1, 0.1)` (x fastest, values rounded to f32 as the peers do) used as both `p1` and
/// `p2`, moved onto `E_gt / ‖E_gt‖_F` by [`correct_matches`]. Returns `[x1, y1, x2, y2]` × 400
/// (the uncorrected grid if `E_gt` is zero or not finite).
pub fn virtual_points(e_gt: &Matrix3<f64>) -> Vec<[f64; 4]> {
    let axis: Vec<f64> = (0..20)
        .map(|i| (-1.0 + 0.1 * i as f64) as f32 as f64)
        .collect();
    let grid: Vec<[f64; 2]> = axis
        .iter()
        .flat_map(|&y| axis.iter().map(move |&x| [x, y]))
        .collect();
    let e = e_gt / e_gt.norm();
    let (p1, p2) =
        correct_matches(&e, &grid, &grid).unwrap_or_else(|_| (grid.clone(), grid.clone()));
    p1.iter()
        .zip(&p2)
        .map(|(a, b)| [a[0], a[1], b[0], b[1]])
        .collect()
}
