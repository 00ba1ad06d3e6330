//! The weighted eight-point solver, plain and in Hartley's frames: exact recovery on noise-free
//! inliers and a gradient that matches finite differences.

mod common;

use burn::prelude::*;
use common::*;
use corrmoe_config::EightPoint;
use corrmoe_model::eight_point::{episym, weighted_eight_point};

const SOLVERS: [EightPoint; 2] = [EightPoint::Plain, EightPoint::Hartley];

fn abs_cos(a: &[f32], e: &nalgebra::Matrix3<f64>) -> f64 {
    let en = e.norm();
    let dot: f64 = (0..9).map(|k| a[k] as f64 * e[(k / 3, k % 3)] / en).sum();
    dot.abs()
}

#[test]
fn recovers_e_exactly_from_noise_free_inliers() {
    let device = Device::flex();
    let n = 40;
    let data = two_view(11, 1, n, 1.0, 0.0);
    for solver in SOLVERS {
        let x = tensor3(&data.xs, [1, n, 4], &device);
        let w2 = Tensor::<3>::zeros([1, n, 2], &device);
        let e = values(weighted_eight_point(x, w2, solver));
        assert!(
            1.0 - abs_cos(&e, &data.e) < 1e-6,
            "{solver:?}: E-hat differs from the ground truth"
        );
    }
}

#[test]
fn outliers_with_zero_weight_do_not_matter() {
    let device = Device::flex();
    let n = 60;
    let data = two_view(12, 1, n, 0.5, 0.0);
    let x = tensor3(&data.xs, [1, n, 4], &device);
    // inlier logits high, outliers' log-weights very negative
    let w: Vec<f32> = (0..n)
        .flat_map(|i| if i < n / 2 { [8.0, 0.0] } else { [-8.0, -40.0] })
        .collect();
    for solver in SOLVERS {
        let e = values(weighted_eight_point(
            x.clone(),
            tensor3(&w, [1, n, 2], &device),
            solver,
        ));
        assert!(1.0 - abs_cos(&e, &data.e) < 1e-5, "{solver:?}");
    }
}

/// A sign-invariant loss of E-hat, so eigenvector sign flips between evaluations do not matter.
fn loss(x: &[f32], w: &[f32], n: usize, solver: EightPoint, device: &Device) -> Tensor<1> {
    let e = weighted_eight_point(
        tensor3(x, [1, n, 4], device),
        tensor3(w, [1, n, 2], device),
        solver,
    );
    let c = tensor2(
        &[0.3, -0.2, 0.5, 0.1, 0.7, -0.4, 0.2, 0.6, 0.1],
        [1, 9],
        device,
    );
    let d = episym(
        tensor3(
            &x.iter()
                .enumerate()
                .filter(|(i, _)| i % 4 < 2)
                .map(|(_, v)| *v)
                .collect::<Vec<_>>(),
            [1, n, 2],
            device,
        ),
        tensor3(
            &x.iter()
                .enumerate()
                .filter(|(i, _)| i % 4 >= 2)
                .map(|(_, v)| *v)
                .collect::<Vec<_>>(),
            [1, n, 2],
            device,
        ),
        e.clone(),
    );
    (e * c).sum_dim(1).powi_scalar(2).sum() + d.clamp_max(0.1).mean() * 10.0
}

#[test]
fn gradient_matches_finite_differences() {
    for solver in SOLVERS {
        gradient_check(solver);
    }
}

fn gradient_check(solver: EightPoint) {
    let n = 24;
    let data = two_view(13, 1, n, 0.7, 0.02);
    let mut w: Vec<f32> = (0..2 * n)
        .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.2)
        .collect();
    let ad = Device::flex().autodiff();
    let wt = tensor3(&w, [1, n, 2], &ad).require_grad();
    let e = weighted_eight_point(tensor3(&data.xs, [1, n, 4], &ad), wt.clone(), solver);
    let c = tensor2(
        &[0.3, -0.2, 0.5, 0.1, 0.7, -0.4, 0.2, 0.6, 0.1],
        [1, 9],
        &ad,
    );
    let d = {
        let x = tensor3(&data.xs, [1, n, 4], &ad);
        episym(
            x.clone().slice([0..1, 0..n, 0..2]),
            x.slice([0..1, 0..n, 2..4]),
            e.clone(),
        )
    };
    let l = (e * c).sum_dim(1).powi_scalar(2).sum() + d.clamp_max(0.1).mean() * 10.0;
    let grad = values(wt.grad(&l.backward()).unwrap());

    let host = Device::flex();
    let h = 1e-2f32;
    let mut worst = 0.0f64;
    for i in 0..2 * n {
        let orig = w[i];
        w[i] = orig + h;
        let up = values(loss(&data.xs, &w, n, solver, &host))[0] as f64;
        w[i] = orig - h;
        let down = values(loss(&data.xs, &w, n, solver, &host))[0] as f64;
        w[i] = orig;
        let fd = (up - down) / (2.0 * h as f64);
        let err = (fd - grad[i] as f64).abs() / (1e-3 + fd.abs().max(grad[i].abs() as f64));
        worst = worst.max(err);
    }
    assert!(
        worst < 0.05,
        "{solver:?}: worst relative gradient error {worst}"
    );
}
