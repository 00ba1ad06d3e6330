use corrmoe_data::SyntheticParams;
use corrmoe_data::synthetic::{self, generate, generate_pair};
use corrmoe_geometry::INLIER_THRESHOLD;

fn params(seed: u64) -> SyntheticParams {
    SyntheticParams {
        pairs: 12,
        n: 2000,
        outlier_ratio: [0.5, 0.5],
        focal_ratio: corrmoe_data::synthetic::FOCAL_RATIO,
        noise_px: 1.0,
        seed,
    }
}

fn quantile(mut v: Vec<f32>, q: f64) -> f32 {
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * q) as usize]
}

#[test]
fn labels_match_planted_truth_and_geometry() {
    let p = params(3);
    let (mut inl, mut out) = (Vec::new(), Vec::new());
    for i in 0..p.pairs {
        let g = generate_pair(&p, i).unwrap();
        let pair = &g.pair;
        assert_eq!(pair.len(), p.n);
        assert_eq!(g.planted_outlier.iter().filter(|&&o| o).count(), 1000);
        // Pose: a rotation of 5..30 degrees and a unit translation.
        let r = pair.rotation();
        assert!((r * r.transpose() - nalgebra::Matrix3::identity()).norm() < 1e-5);
        let angle = ((r.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(
            (4.99..=30.01).contains(&angle),
            "pair {i}: rotation {angle} deg"
        );
        assert!((pair.translation().norm() - 1.0).abs() < 1e-6);
        // ys is exactly the geometry crate's episym of the stored R, t, xs.
        let e = pair.essential();
        for (x, &y) in pair.xs.iter().zip(&pair.ys) {
            let d = corrmoe_geometry::sym_epipolar_distance(
                &e,
                [x[0].into(), x[1].into()],
                [x[2].into(), x[3].into()],
            );
            assert_eq!(d as f32, y);
            assert!(
                x.iter().all(|v| v.abs() < 1.2),
                "normalised coordinate out of view: {x:?}"
            );
        }
        for (&y, &o) in pair.ys.iter().zip(&g.planted_outlier) {
            if o { out.push(y) } else { inl.push(y) }
        }
    }
    let inlier_hit = inl
        .iter()
        .filter(|&&y| f64::from(y) < INLIER_THRESHOLD)
        .count() as f64
        / inl.len() as f64;
    let outlier_hit = out
        .iter()
        .filter(|&&y| f64::from(y) >= INLIER_THRESHOLD)
        .count() as f64
        / out.len() as f64;
    let (inl_med, out_med) = (quantile(inl.clone(), 0.5), quantile(out.clone(), 0.5));
    println!(
        "planted inliers: {inlier_hit:.4} below 1e-4, median ys {inl_med:.2e}; \
         planted outliers: {outlier_hit:.4} above, median ys {out_med:.2e}"
    );
    assert!(inlier_hit > 0.99, "{inlier_hit}");
    assert!(inl_med < 1e-5, "{inl_med}");
    assert!(outlier_hit > 0.9, "{outlier_hit}");
    assert!(out_med > 1e-3, "{out_med}");
}

#[test]
fn noiseless_inliers_lie_on_their_epipolar_lines() {
    let p = SyntheticParams {
        noise_px: 0.0,
        pairs: 4,
        ..params(5)
    };
    for i in 0..p.pairs {
        let g = generate_pair(&p, i).unwrap();
        let inl: Vec<f32> = g
            .pair
            .ys
            .iter()
            .zip(&g.planted_outlier)
            .filter(|(_, o)| !**o)
            .map(|(y, _)| *y)
            .collect();
        let q = quantile(inl, 0.999);
        assert!(q < 1e-9, "pair {i}: 99.9% quantile {q}");
    }
}

#[test]
fn outliers_include_locally_consistent_clusters() {
    // Among planted outliers, count those whose nearest image-1 neighbour is also a planted
    // outlier moving the same way (flow within 0.01): uniform mismatches alone give almost none (measured 0.20 with clusters).
    let p = SyntheticParams {
        pairs: 4,
        ..params(9)
    };
    let (mut coherent, mut total) = (0, 0);
    for i in 0..p.pairs {
        let g = generate_pair(&p, i).unwrap();
        let xs = &g.pair.xs;
        for a in (0..xs.len()).filter(|&a| g.planted_outlier[a]) {
            let nearest = (0..xs.len())
                .filter(|&b| b != a)
                .min_by(|&b, &c| {
                    let d =
                        |k: usize| (xs[k][0] - xs[a][0]).powi(2) + (xs[k][1] - xs[a][1]).powi(2);
                    d(b).total_cmp(&d(c))
                })
                .unwrap();
            let flow = |k: usize| [xs[k][2] - xs[k][0], xs[k][3] - xs[k][1]];
            let (fa, fb) = (flow(a), flow(nearest));
            let same = (fa[0] - fb[0]).hypot(fa[1] - fb[1]) < 0.01;
            coherent += usize::from(same && g.planted_outlier[nearest]);
            total += 1;
        }
    }
    let share = coherent as f64 / total as f64;
    println!("outliers with a coherent outlier neighbour: {share:.3}");
    assert!(share > 0.12, "{share}");
}

#[test]
fn deterministic_from_seed() {
    let p = params(42);
    let a = generate(&p).unwrap();
    assert_eq!(a, generate(&p).unwrap());
    // Pair i does not depend on how many pairs are asked for.
    let fewer = generate(&SyntheticParams {
        pairs: 3,
        ..p.clone()
    })
    .unwrap();
    assert_eq!(&a[..3], &fewer[..]);
    assert_eq!(generate_pair(&p, 7).unwrap().pair, a[7]);
    let b = generate(&params(43)).unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| x.xs != y.xs && x.r != y.r));
    assert!(a.windows(2).all(|w| w[0].xs != w[1].xs));
    assert_eq!(a[0].scene.as_deref(), Some(synthetic::SCENE));
}

#[test]
fn a_ratio_range_gives_each_pair_its_own_share_of_outliers() {
    let p = SyntheticParams {
        pairs: 24,
        n: 500,
        outlier_ratio: [0.5, 0.9],
        ..params(5)
    };
    let shares: Vec<f64> = (0..p.pairs)
        .map(|i| {
            let g = generate_pair(&p, i).unwrap();
            g.planted_outlier.iter().filter(|&&o| o).count() as f64 / p.n as f64
        })
        .collect();
    assert!(shares.iter().all(|s| (0.5..=0.9).contains(s)), "{shares:?}");
    let (min, max) = shares
        .iter()
        .fold((1.0f64, 0.0f64), |(a, b), &s| (a.min(s), b.max(s)));
    assert!(
        min < 0.6 && max > 0.8,
        "not spread over the range: {shares:?}"
    );
    // A fixed ratio is the degenerate range: the pairs of a plain number stay as they were.
    let fixed = generate_pair(&params(5), 3).unwrap();
    assert_eq!(fixed.planted_outlier.iter().filter(|&&o| o).count(), 1000);
}

#[test]
fn rejects_bad_parameters() {
    assert!(
        generate(&SyntheticParams {
            outlier_ratio: [1.5, 1.5],
            ..params(0)
        })
        .is_err()
    );
    assert!(
        generate(&SyntheticParams {
            outlier_ratio: [0.9, 0.5],
            ..params(0)
        })
        .is_err()
    );
    assert!(
        generate(&SyntheticParams {
            noise_px: f64::NAN,
            ..params(0)
        })
        .is_err()
    );
    let all_out = generate_pair(
        &SyntheticParams {
            outlier_ratio: [1.0, 1.0],
            ..params(0)
        },
        0,
    )
    .unwrap();
    assert!(all_out.planted_outlier.iter().all(|&o| o));
}
