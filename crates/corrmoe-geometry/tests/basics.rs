//! Hand-checked values for the functions the data pipeline uses directly.

use corrmoe_geometry::{
    correct_matches, essential_from_pose, sampson_distance, sym_epipolar_distance, virtual_points,
};
use nalgebra::{Matrix3, Rotation3, Vector3};

fn test_pose() -> (Matrix3<f64>, Vector3<f64>) {
    let r = *Rotation3::from_euler_angles(0.1, -0.2, 0.3).matrix();
    let t = Vector3::new(0.3, -0.1, 1.0).normalize();
    (r, t)
}

#[test]
fn essential_is_skew_times_r() {
    let (r, t) = test_pose();
    let e = essential_from_pose(&r, &t);
    for v in [Vector3::x(), Vector3::y(), Vector3::new(0.2, 0.7, -1.3)] {
        let want = t.cross(&(r * v));
        assert!((e * v - want).norm() < 1e-15);
    }
    // A projected 3-D point satisfies the epipolar constraint.
    let x = Vector3::new(0.4, -0.3, 5.0);
    let y = r * x + t;
    let (p1, p2) = (x / x.z, y / y.z);
    assert!(p2.dot(&(e * p1)).abs() < 1e-15);
}

#[test]
fn episym_matches_hand_computation() {
    let e = Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0);
    // x1 = (0.5, -1), x2 = (2, 1): E x1 = (1.5, 3, 5.5), Eᵀ x2 = (13, 17, 22), x2ᵀ E x1 = 11.5.
    let d = sym_epipolar_distance(&e, [0.5, -1.0], [2.0, 1.0]);
    let want = 132.25 / (1.5f64 * 1.5 + 9.0 + 1e-15) + 132.25 / (169.0 + 289.0 + 1e-15);
    assert!((d - want).abs() < 1e-12, "{d} vs {want}");
    assert!((d - 12.044_311_013_585_636).abs() < 1e-9, "{d}");
    // Scale invariance.
    let d2 = sym_epipolar_distance(&(e * -3.7), [0.5, -1.0], [2.0, 1.0]);
    assert!((d - d2).abs() < 1e-12 * d);
    // Sampson uses the summed denominator.
    let s = sampson_distance(&e, [0.5, -1.0], [2.0, 1.0]);
    assert!((s - 132.25 / (11.25 + 458.0)).abs() < 1e-12);
    // Guard: both lines degenerate -> 1e-15 denominators.
    let e0 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let g = sym_epipolar_distance(&e0, [0.3, 0.4], [0.1, 0.2]);
    assert!((g / 2e15 - 1.0).abs() < 1e-12, "{g}");
}

#[test]
fn correction_satisfies_constraint() {
    let (r, t) = test_pose();
    let e = essential_from_pose(&r, &t);
    let e = e / e.norm();
    let pts1: Vec<[f64; 2]> = (0..50)
        .map(|i| [0.03 * i as f64 - 0.7, 0.5 - 0.02 * i as f64])
        .collect();
    let pts2: Vec<[f64; 2]> = (0..50)
        .map(|i| [0.6 - 0.025 * i as f64, -0.4 + 0.017 * i as f64])
        .collect();
    let (c1, c2) = correct_matches(&e, &pts1, &pts2).unwrap();
    for i in 0..50 {
        let x1 = Vector3::new(c1[i][0], c1[i][1], 1.0);
        let x2 = Vector3::new(c2[i][0], c2[i][1], 1.0);
        let res = x2.dot(&(e * x1));
        assert!(res.abs() < 1e-9, "pair {i}: residual {res}");
    }
    // Optimality: no other point pair on corresponding epipolar lines is closer. Sample the
    // pencil of epipolar lines through the epipole of image 1 densely.
    let e1 = e.svd(true, true).v_t.unwrap().row(2).transpose();
    for i in [0usize, 17, 42] {
        let d_opt = (c1[i][0] - pts1[i][0]).powi(2)
            + (c1[i][1] - pts1[i][1]).powi(2)
            + (c2[i][0] - pts2[i][0]).powi(2)
            + (c2[i][1] - pts2[i][1]).powi(2);
        let mut d_min = f64::INFINITY;
        for k in 0..20000 {
            let a = std::f64::consts::PI * k as f64 / 20000.0;
            // A point on the line through e1 with direction a, then its lines in both images.
            let q = Vector3::new(e1.x + a.cos() * e1.z, e1.y + a.sin() * e1.z, e1.z);
            let l1 = e1.cross(&q);
            let l2 = e * q;
            let dist2 = |l: &Vector3<f64>, p: [f64; 2]| {
                (l.x * p[0] + l.y * p[1] + l.z).powi(2) / (l.x * l.x + l.y * l.y)
            };
            d_min = d_min.min(dist2(&l1, pts1[i]) + dist2(&l2, pts2[i]));
        }
        assert!(
            d_opt <= d_min * (1.0 + 1e-6) + 1e-15,
            "pair {i}: {d_opt} > {d_min}"
        );
        assert!(
            d_opt >= d_min * (1.0 - 1e-3) - 1e-12,
            "pair {i}: {d_opt} << {d_min}"
        );
    }
    assert!(correct_matches(&e, &pts1, &pts2[..3]).is_err());
}

#[test]
fn virtual_points_match_opencv_correct_matches() {
    // E_gt of temple pair 0 and cv2.correctMatches output (OpenCV 5.1, float32 points) for six
    // grid points, computed once with Python and pasted here.
    let e = Matrix3::from_row_slice(&[
        0.0003558838756087238,
        0.038951736810709923,
        0.7059697144182722,
        0.05452433369987415,
        -0.00020644508074900883,
        -0.009457003198086941,
        -0.7049895786770483,
        -0.004085217327119486,
        -0.00014943879235618782,
    ]);
    let want: [(usize, [f64; 4]); 6] = [
        (
            0,
            [
                -0.9216038584709167,
                -0.9953024983406067,
                -1.0688297748565674,
                -0.9938586950302124,
            ],
        ),
        (
            57,
            [
                0.6698827743530273,
                -0.7990177869796753,
                0.7271708250045776,
                -0.7989039421081543,
            ],
        ),
        (
            133,
            [
                0.29590973258018494,
                -0.3999558985233307,
                0.3038865923881531,
                -0.3999619483947754,
            ],
        ),
        (
            210,
            [
                -0.00010582799586700276,
                -6.126239213699591e-07,
                0.00010597511572996154,
                -1.4204838407749776e-06,
            ],
        ),
        (
            321,
            [
                -0.9404208064079285,
                0.5977434515953064,
                -0.8562062382698059,
                0.5963437557220459,
            ],
        ),
        (
            399,
            [
                0.9429901838302612,
                0.898105800151825,
                0.851402997970581,
                0.8972614407539368,
            ],
        ),
    ];
    let v = virtual_points(&e);
    for (i, w) in want {
        for k in 0..4 {
            assert!(
                (v[i][k] - w[k]).abs() < 2e-7,
                "point {i}[{k}]: {} vs {}",
                v[i][k],
                w[k]
            );
        }
    }
}

#[test]
fn virtual_points_are_consistent() {
    let (r, t) = test_pose();
    let e = essential_from_pose(&r, &t) * 4.2;
    let v = virtual_points(&e);
    assert_eq!(v.len(), 400);
    let en = e / e.norm();
    for p in &v {
        let x1 = Vector3::new(p[0], p[1], 1.0);
        let x2 = Vector3::new(p[2], p[3], 1.0);
        assert!(x2.dot(&(en * x1)).abs() < 1e-9);
    }
    // The corrections are small for points near consistency: first grid point starts at (-1,-1).
    assert!((v[0][0] + 1.0).abs() < 0.5 && (v[0][1] + 1.0).abs() < 0.5);
}
