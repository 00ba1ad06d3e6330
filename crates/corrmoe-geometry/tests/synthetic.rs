//! Noise-free (and slightly noisy) synthetic two-view scenes with known pose.

use corrmoe_geometry::{
    GeometryError, Pose, RansacParams, decompose_essential, essential_five_point,
    essential_from_pose, estimate_essential, estimate_essential_weighted, estimate_pose,
    pixel_threshold, pose_error, recover_pose, recover_pose_with_threshold, rotation_error_deg,
    translation_error_deg,
};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

struct Scene {
    gt: Pose,
    pts1: Vec<[f64; 2]>,
    pts2: Vec<[f64; 2]>,
    depths: Vec<(f64, f64)>,
}

fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )
    .normalize();
    let angle = rng.random_range(2.0f64..35.0).to_radians();
    let r = *Rotation3::from_scaled_axis(axis * angle).matrix();
    let t = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )
    .normalize();
    Pose { r, t }
}

/// `n` points in front of both cameras (depth 2..12 in camera 1, > 0.5 in camera 2).
fn scene(rng: &mut ChaCha8Rng, n: usize, far: f64) -> Scene {
    let gt = random_pose(rng);
    let (mut pts1, mut pts2, mut depths) = (Vec::new(), Vec::new(), Vec::new());
    while pts1.len() < n {
        let z = rng.random_range(2.0..far);
        let x = Vector3::new(
            rng.random_range(-0.6..0.6) * z,
            rng.random_range(-0.45..0.45) * z,
            z,
        );
        let y = gt.r * x + gt.t;
        if y.z < 0.5 || (y.x / y.z).abs() > 1.0 || (y.y / y.z).abs() > 1.0 {
            continue;
        }
        pts1.push([x.x / x.z, x.y / x.z]);
        pts2.push([y.x / y.z, y.y / y.z]);
        depths.push((x.z, y.z));
    }
    Scene {
        gt,
        pts1,
        pts2,
        depths,
    }
}

#[test]
fn decomposition_and_cheirality_recover_the_gt_pose() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..50 {
        let s = scene(&mut rng, 100, 12.0);
        let e = essential_from_pose(&s.gt.r, &s.gt.t);
        // Scale and sign of E must not matter.
        for scale in [1.0, -3.5] {
            let rp = recover_pose(&(e * scale), &s.pts1, &s.pts2, None).unwrap();
            let err = pose_error(&rp.pose, &s.gt);
            assert!(err.rotation < 1e-6 && err.translation < 1e-6, "{err:?}");
            // The chosen t points the right way, not just along the right line.
            assert!(rp.pose.t.dot(&s.gt.t) > 0.999_999);
            assert_eq!(rp.num_inliers, 100);
        }
        // Exactly one candidate of the four is the GT pose.
        let hits = decompose_essential(&e)
            .iter()
            .filter(|(r, t)| rotation_error_deg(r, &s.gt.r) < 1e-6 && t.dot(&s.gt.t) > 0.999)
            .count();
        assert_eq!(hits, 1);
    }
}

#[test]
fn recover_pose_respects_mask_and_distance_threshold() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let s = scene(&mut rng, 80, 150.0);
    let e = essential_from_pose(&s.gt.r, &s.gt.t);
    let near = s
        .depths
        .iter()
        .filter(|(a, b)| *a < 50.0 && *b < 50.0)
        .count();
    assert!(near > 5 && near < 80, "{near}");
    let rp = recover_pose(&e, &s.pts1, &s.pts2, None).unwrap();
    assert_eq!(rp.num_inliers, near, "OpenCV counts only depths below 50");
    let rp = recover_pose_with_threshold(&e, &s.pts1, &s.pts2, None, 1e9).unwrap();
    assert_eq!(rp.num_inliers, 80);
    let mask: Vec<bool> = (0..80).map(|i| i % 3 == 0).collect();
    let rp = recover_pose_with_threshold(&e, &s.pts1, &s.pts2, Some(&mask), 1e9).unwrap();
    assert_eq!(rp.num_inliers, mask.iter().filter(|&&m| m).count());
    assert!(rp.inliers.iter().zip(&mask).all(|(i, m)| !i || *m));
    assert!(recover_pose(&e, &s.pts1, &s.pts2[..10], None).is_err());
}

#[test]
fn five_point_solutions_are_essential_and_contain_gt() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut found = 0;
    let trials = 200;
    for _ in 0..trials {
        let s = scene(&mut rng, 5, 12.0);
        let egt = essential_from_pose(&s.gt.r, &s.gt.t).normalize();
        let sols = essential_five_point(&s.pts1, &s.pts2);
        assert!(!sols.is_empty() && sols.len() <= 10);
        let mut best = f64::INFINITY;
        for e in &sols {
            assert!((e.norm() - 1.0).abs() < 1e-12);
            for (a, b) in s.pts1.iter().zip(&s.pts2) {
                let r = Vector3::new(b[0], b[1], 1.0).dot(&(e * Vector3::new(a[0], a[1], 1.0)));
                assert!(r.abs() < 1e-8, "epipolar residual {r}");
            }
            assert!(e.determinant().abs() < 1e-8, "det {}", e.determinant());
            let eet = e * e.transpose();
            let c = 2.0 * eet * e - eet.trace() * e;
            assert!(c.norm() < 1e-8, "trace constraint {}", c.norm());
            best = best.min((e - egt).norm().min((e + egt).norm()));
        }
        if best < 1e-6 {
            found += 1;
        }
    }
    // Near-degenerate random draws may lose precision, but almost all must contain the GT.
    assert!(found >= trials * 98 / 100, "GT found in {found}/{trials}");
}

fn with_outliers(rng: &mut ChaCha8Rng, s: &mut Scene, ratio: f64) -> Vec<bool> {
    let n = s.pts1.len();
    let k = (n as f64 * ratio).round() as usize;
    let mut is_inlier = vec![true; n];
    for (i, flag) in is_inlier.iter_mut().enumerate().take(k) {
        s.pts1[i] = [rng.random_range(-0.6..0.6), rng.random_range(-0.45..0.45)];
        s.pts2[i] = [rng.random_range(-0.6..0.6), rng.random_range(-0.45..0.45)];
        *flag = false;
    }
    is_inlier
}

#[test]
fn robust_estimator_recovers_pose_with_40_percent_outliers() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for trial in 0..10 {
        let mut s = scene(&mut rng, 300, 12.0);
        let truth = with_outliers(&mut rng, &mut s, 0.4);
        let params = RansacParams {
            seed: trial,
            ..Default::default()
        };
        let est = estimate_essential(&s.pts1, &s.pts2, &params).unwrap();
        // Every true inlier is kept; accidental outlier agreement stays rare.
        let missed = truth
            .iter()
            .zip(&est.inliers)
            .filter(|(t, e)| **t && !**e)
            .count();
        let extra = truth
            .iter()
            .zip(&est.inliers)
            .filter(|(t, e)| !**t && **e)
            .count();
        assert_eq!(missed, 0, "trial {trial}");
        assert!(extra <= 6, "trial {trial}: {extra} outliers accepted");
        let rp = estimate_pose(&s.pts1, &s.pts2, &params).unwrap();
        let err = pose_error(&rp.pose, &s.gt);
        // Noise-free inliers: the robust polish removes the pull of stray outliers.
        assert!(err.max() < 1e-5, "trial {trial}: {err:?}");
    }
}

#[test]
fn robust_estimator_with_pixel_noise() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for trial in 0..5 {
        let mut s = scene(&mut rng, 500, 12.0);
        // ≈0.3 px at f = 1000.
        for p in s.pts1.iter_mut().chain(s.pts2.iter_mut()) {
            p[0] += rng.random_range(-3e-4..3e-4);
            p[1] += rng.random_range(-3e-4..3e-4);
        }
        with_outliers(&mut rng, &mut s, 0.4);
        let params = RansacParams {
            seed: trial,
            ..Default::default()
        };
        let rp = estimate_pose(&s.pts1, &s.pts2, &params).unwrap();
        let err = pose_error(&rp.pose, &s.gt);
        assert!(err.max() < 1.0, "trial {trial}: {err:?}");
    }
}

/// Weights that rank the inliers first (a network's, at 85 % outliers) find the pose within 50
/// samples, where 50 uniform samples rarely hold a clean one.
#[test]
fn weights_that_rank_the_inliers_first_find_the_pose_in_few_samples() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut uniform_found = 0;
    for trial in 0..5 {
        let mut s = scene(&mut rng, 400, 12.0);
        let truth = with_outliers(&mut rng, &mut s, 0.85);
        // Inliers mostly weighted above outliers, not all: a ranking, not a label.
        let weights: Vec<f64> = truth
            .iter()
            .map(|&t| f64::from(t) * 0.5 + rng.random_range(0.0..0.6))
            .collect();
        let params = RansacParams {
            seed: trial,
            max_iterations: 50,
            ..Default::default()
        };
        let guided = estimate_essential_weighted(&s.pts1, &s.pts2, &weights, &params).unwrap();
        let err = pose_error(&guided.pose, &s.gt).max();
        assert!(err < 1e-5, "trial {trial}: guided {err} degrees");
        let uniform = estimate_essential(&s.pts1, &s.pts2, &params);
        uniform_found +=
            usize::from(uniform.is_ok_and(|u| pose_error(&u.pose, &s.gt).max() < 1e-5));
    }
    assert!(uniform_found <= 1, "uniform found {uniform_found} of 5");
}

/// Inliers of which a third sit off their true place by a common shift well inside the
/// threshold: weighted low, they barely pull the optimised pose; unweighted they bias it.
#[test]
fn the_optimisation_follows_the_weights() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut weighted, mut unweighted) = (0.0, 0.0);
    for trial in 0..5 {
        let mut s = scene(&mut rng, 300, 12.0);
        let mut weights = vec![1.0; 300];
        for (p, w) in s.pts2.iter_mut().zip(&mut weights).take(100) {
            p[0] += 4e-4;
            *w = 0.0;
        }
        let params = RansacParams {
            seed: trial,
            ..Default::default()
        };
        let w = estimate_essential_weighted(&s.pts1, &s.pts2, &weights, &params).unwrap();
        let u = estimate_essential(&s.pts1, &s.pts2, &params).unwrap();
        weighted += pose_error(&w.pose, &s.gt).max();
        unweighted += pose_error(&u.pose, &s.gt).max();
    }
    assert!(
        weighted < 0.5 * unweighted,
        "summed errors: weighted {weighted}, unweighted {unweighted}"
    );
}

#[test]
fn weights_are_checked() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let s = scene(&mut rng, 50, 12.0);
    let p = RansacParams::default();
    let mut w = vec![1.0; 50];
    assert!(matches!(
        estimate_essential_weighted(&s.pts1, &s.pts2, &w[..49], &p),
        Err(GeometryError::LengthMismatch {
            what: "weights",
            ..
        })
    ));
    w[7] = -1.0;
    assert_eq!(
        estimate_essential_weighted(&s.pts1, &s.pts2, &w, &p),
        Err(GeometryError::InvalidWeight {
            index: 7,
            value: -1.0
        })
    );
}

#[test]
fn estimator_is_deterministic_and_validates_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut s = scene(&mut rng, 100, 12.0);
    with_outliers(&mut rng, &mut s, 0.5);
    let p = RansacParams::default();
    let a = estimate_essential(&s.pts1, &s.pts2, &p).unwrap();
    let b = estimate_essential(&s.pts1, &s.pts2, &p).unwrap();
    assert_eq!(a, b);
    assert!(estimate_essential(&s.pts1[..4], &s.pts2[..4], &p).is_err());
    assert!(estimate_essential(&s.pts1, &s.pts2[..50], &p).is_err());
    let mut bad = s.pts1.clone();
    bad[3][0] = f64::NAN;
    assert!(estimate_essential(&bad, &s.pts2, &p).is_err());
}

#[test]
fn pose_error_definitions() {
    let r = *Rotation3::from_euler_angles(0.0, 0.0, 10f64.to_radians()).matrix();
    assert!((rotation_error_deg(&r, &Matrix3::identity()) - 10.0).abs() < 1e-9);
    let t = Vector3::new(1.0, 0.0, 0.0);
    // Sign ambiguity folds 180° to 0°, and 120° to 60°.
    assert!(translation_error_deg(&-t, &t) < 1e-6);
    let t120 = Vector3::new(-0.5, 3f64.sqrt() / 2.0, 0.0);
    assert!((translation_error_deg(&t120, &t) - 60.0).abs() < 1e-9);
    assert!(translation_error_deg(&Vector3::zeros(), &t).is_infinite());
    let e = pose_error(
        &Pose { r, t: t120 },
        &Pose {
            r: Matrix3::identity(),
            t,
        },
    );
    assert!((e.max() - 60.0).abs() < 1e-9);
    assert!(corrmoe_geometry::PoseError::FAILURE.max().is_infinite());
}

/// Pose errors (max of rotation and translation, degrees) of `trials` noisy scenes: 1 px of
/// noise at f = 1000 and 60 % outliers, what the estimator meets on real SIFT matches.
fn noisy_outlier_heavy_errors(params: &RansacParams, trials: u64) -> Vec<f64> {
    (0..trials)
        .map(|trial| {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + trial);
            let mut s = scene(&mut rng, 500, 12.0);
            for p in s.pts1.iter_mut().chain(s.pts2.iter_mut()) {
                p[0] += rng.random_range(-1.7e-3..1.7e-3);
                p[1] += rng.random_range(-1.7e-3..1.7e-3);
            }
            with_outliers(&mut rng, &mut s, 0.6);
            let params = RansacParams {
                seed: trial,
                ..*params
            };
            let rp = estimate_pose(&s.pts1, &s.pts2, &params).unwrap();
            pose_error(&rp.pose, &s.gt).max()
        })
        .collect()
}

/// The local optimisation (LM on the Sampson residuals with a truncated loss) and the final
/// refinement are what brought the estimator to PoseLib's accuracy on real pairs; on a noisy,
/// outlier-heavy scene they cut the plain MSAC pose's error several times.
#[test]
fn local_optimisation_makes_the_pose_measurably_more_accurate() {
    let params = RansacParams {
        threshold: 2e-3,
        ..Default::default()
    };
    let plain = RansacParams {
        local_optimization: false,
        ..params
    };
    let plain = noisy_outlier_heavy_errors(&plain, 8);
    let lo = noisy_outlier_heavy_errors(&params, 8);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!("plain MSAC {plain:.3?}\nLO-MSAC    {lo:.3?}");
    assert!(
        mean(&lo) < 0.3 * mean(&plain),
        "mean error: LO {:.3} vs plain {:.3}",
        mean(&lo),
        mean(&plain)
    );
    assert!(lo.iter().all(|&e| e < 0.3), "{lo:.3?}");
}

/// Matches of points behind both cameras satisfy the epipolar constraint exactly; only the
/// cheirality test in the scoring keeps them out of the inliers.
#[test]
fn points_behind_the_cameras_are_not_inliers() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for trial in 0..5 {
        let mut s = scene(&mut rng, 200, 12.0);
        let mut behind = 0;
        while behind < 40 {
            let z = -rng.random_range(2.0..12.0);
            let x = Vector3::new(
                rng.random_range(-0.6..0.6) * z,
                rng.random_range(-0.45..0.45) * z,
                z,
            );
            let y = s.gt.r * x + s.gt.t;
            if y.z > -0.5 {
                continue;
            }
            s.pts1.push([x.x / x.z, x.y / x.z]);
            s.pts2.push([y.x / y.z, y.y / y.z]);
            behind += 1;
        }
        let params = RansacParams {
            seed: trial,
            ..Default::default()
        };
        let est = estimate_essential(&s.pts1, &s.pts2, &params).unwrap();
        assert!(pose_error(&est.pose, &s.gt).max() < 1e-5, "trial {trial}");
        assert!(est.inliers[..200].iter().all(|&i| i), "trial {trial}");
        assert!(est.inliers[200..].iter().all(|&i| !i), "trial {trial}");
        assert_eq!(est.num_inliers, 200);
    }
}

#[test]
fn pixel_thresholds_become_normalised_by_the_mean_reciprocal_focal() {
    let k = |fx: f64, fy: f64| Matrix3::new(fx, 0.0, 320.0, 0.0, fy, 240.0, 0.0, 0.0, 1.0);
    assert!((pixel_threshold(1.0, &k(1000.0, 1000.0), &k(1000.0, 1000.0)) - 1e-3).abs() < 1e-15);
    // Focal = mean of fx and fy; the two cameras' reciprocals averaged: 0.5 (1/500 + 1/1000).
    let t = pixel_threshold(2.0, &k(400.0, 600.0), &k(1000.0, 1000.0));
    assert!(
        (t - 2.0 * 0.5 * (1.0 / 500.0 + 1.0 / 1000.0)).abs() < 1e-15,
        "{t}"
    );
}
