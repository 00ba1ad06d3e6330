//! The LR and PMix schedules at chosen iterations, and finite-difference checks of both losses.

use burn::prelude::*;
use corrmoe_config::{ModelConfig, TrainConfig};
use corrmoe_train::loss::{classification, essential};
use corrmoe_train::schedule::{PmixSchedule, learning_rate};

#[test]
fn learning_rate_decays_by_09_every_20k() {
    let t = TrainConfig::default();
    assert_eq!(learning_rate(&t, 0), 1e-3);
    assert_eq!(learning_rate(&t, 19_999), 1e-3);
    assert!((learning_rate(&t, 20_000) - 9e-4).abs() < 1e-15);
    assert!((learning_rate(&t, 499_999) - 1e-3 * 0.9f64.powi(24)).abs() < 1e-15);
    let t = TrainConfig {
        lr: 2e-3,
        lr_decay: 0.5,
        lr_decay_every: 10,
        ..TrainConfig::default()
    };
    assert!((learning_rate(&t, 25) - 5e-4).abs() < 1e-15);
}

#[test]
fn pmix_probability_grows_linearly_over_the_epochs() {
    let model = ModelConfig::default();
    // YFCC: 500k iterations x 32 over ~541k pairs: T = round(29.57) = 30 epochs
    let s = PmixSchedule::new(&model, &TrainConfig::default(), 541_000);
    assert_eq!(s.total_epochs, 30);
    assert_eq!(s.probability(0), 0.2);
    assert!((s.probability(15) - 0.35).abs() < 1e-12);
    assert!((s.probability(29) - (0.5 - 0.3 / 30.0)).abs() < 1e-12);
    let short = TrainConfig {
        iterations: 100,
        batch_size: 8,
        ..TrainConfig::default()
    };
    let s = PmixSchedule::new(&model, &short, 200); // 4 epochs
    assert_eq!(s.total_epochs, 4);
    assert!((s.probability(1) - 0.275).abs() < 1e-12);
}

fn t2(v: &[f32], b: usize, n: usize, d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [b, n]), d)
}

fn value(t: Tensor<1>) -> f64 {
    t.into_data()
        .convert::<f64>()
        .try_into_vec::<f64>()
        .unwrap()[0]
}

/// Central differences of `f` at `x` against the autodiff gradient `g`.
fn check(x: &[f32], g: &[f32], f: impl Fn(&[f32]) -> f64, h: f32, tol: f64) {
    let mut x = x.to_vec();
    for i in 0..x.len() {
        let o = x[i];
        x[i] = o + h;
        let up = f(&x);
        x[i] = o - h;
        let down = f(&x);
        x[i] = o;
        let fd = (up - down) / (2.0 * h as f64);
        let err = (fd - g[i] as f64).abs();
        assert!(
            err < tol * (1.0 + fd.abs()),
            "entry {i}: finite difference {fd} vs gradient {}",
            g[i]
        );
    }
}

#[test]
fn classification_loss_matches_the_formula_and_its_gradient() {
    let (b, n, th) = (2, 5, 1e-4);
    let o = [0.3f32, -1.2, 2.0, 0.1, -0.4, 1.5, -0.3, 0.8, -2.0, 0.05];
    let d = [1e-6f32, 5e-5, 3e-3, 2e-1, 9e-5, 2e-5, 1.0, 4e-4, 7e-5, 1e-2];
    // by hand: positives d < 1e-4 -> weight max(neg/pos, 1), logit scaled by exp(-|d-th|/th)
    let mut want = 0.0;
    for s in 0..b {
        let pos: Vec<bool> = (0..n).map(|i| d[s * n + i] < th as f32).collect();
        let np = pos.iter().filter(|&&p| p).count().max(1) as f64;
        let nn = pos.iter().filter(|&&p| !p).count().max(1) as f64;
        let pw = (nn / np).max(1.0);
        for i in 0..n {
            let (oi, di) = (o[s * n + i] as f64, d[s * n + i] as f64);
            let sig = |z: f64| 1.0 / (1.0 + (-z).exp());
            want += if pos[i] {
                -pw * sig(oi * (-(di - th).abs() / th).exp()).ln()
            } else {
                -(1.0 - sig(oi)).ln()
            };
        }
    }
    want /= (b * n) as f64;
    let plain = Device::flex();
    let got = value(classification(
        t2(&o, b, n, &plain),
        t2(&d, b, n, &plain),
        th,
    ));
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");

    let ad = Device::flex().autodiff();
    let ot = t2(&o, b, n, &ad).require_grad();
    let l = classification(ot.clone(), t2(&d, b, n, &ad), th);
    let g: Vec<f32> = ot
        .grad(&l.backward())
        .unwrap()
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .unwrap();
    check(
        &o,
        &g,
        |x| {
            value(classification(
                t2(x, b, n, &plain),
                t2(&d, b, n, &plain),
                th,
            ))
        },
        1e-2,
        1e-3,
    );
}

#[test]
fn essential_loss_gradient_matches_finite_differences() {
    let plain = Device::flex();
    // virtual points on the epipolar geometry of E_gt, E-hat a small perturbation of it: the
    // distances stay below the 0.1 margin, so the loss is smooth there
    let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.05);
    let t = nalgebra::Vector3::new(0.3, -0.1, 0.9).normalize();
    let e_gt = corrmoe_geometry::essential_from_pose(r.matrix(), &t);
    let virt: Vec<f32> = corrmoe_geometry::virtual_points(&e_gt)
        .iter()
        .take(12)
        .flatten()
        .map(|&v| v as f32)
        .collect();
    let n = e_gt.norm();
    let e: Vec<f32> = (0..9)
        .map(|k| (e_gt[(k / 3, k % 3)] / n) as f32 + 0.01 * ((k as f32 * 1.7).sin()))
        .collect();
    let v = |d: &Device| Tensor::<3>::from_data(TensorData::new(virt.clone(), [1, 12, 4]), d);
    let f = |x: &[f32]| value(essential(t2(x, 1, 9, &plain), v(&plain), 0.1));
    let ad = Device::flex().autodiff();
    let et = t2(&e, 1, 9, &ad).require_grad();
    let l = essential(et.clone(), v(&ad), 0.1);
    let g: Vec<f32> = et
        .grad(&l.backward())
        .unwrap()
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .unwrap();
    assert!(
        g.iter().any(|x| x.abs() > 1e-4),
        "the loss depends on E-hat"
    );
    check(&e, &g, f, 1e-3, 2e-2);
}
