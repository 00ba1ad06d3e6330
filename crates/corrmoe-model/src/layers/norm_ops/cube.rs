//! The norms on cubecl's tensors: for a norm over rows four kernels forward and four backward,
//! for the layer norm two forward and four backward.
//!
//! `x: [B, G, M, C]` is read in place, one thread per sample, group and channel summing its `M`
//! rows (threads of neighbouring channels read neighbouring addresses); one thread per sample and
//! channel then combines its `G` groups, one per channel the samples, into factors per sample and
//! channel (and the running estimates); one thread per element applies them. The forward is
//! `y = f(a x + b)` (`f` the activation), the backward `dx = p g + q x + r` with `g = f'(a x + b) dy`,
//! `a`, `b`, `p`, `q`, `r` per sample and channel (the module's doc has the closed forms). A group's
//! sums are taken about its first row and the groups combined with Chan's formula, so a large
//! mean costs no precision in the variance.
//!
//! The layer norm's statistics are per row: 32 threads share a row (neighbouring channels,
//! neighbouring addresses), and its first thread adds up their sums from shared memory. Its
//! parameters' gradients are summed over each group's rows, then over the groups.

use burn::backend::TensorMetadata;
use burn::backend::ops::FloatTensorOps;
use burn_cubecl::CubeBackend;
use burn_cubecl::cubecl;
use burn_cubecl::cubecl::prelude::*;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;

use super::{Activation, LayerNormOps, RowNorm, RowNormOps, dims};
use crate::kernels::cube::{LANES, ROWS, activate, derivative, empty_like, launch, launch_rows};

/// Each group's mean and sum of squared deviations, `[B, G, C]`, of `x: [B, G, M, C]`.
#[cube(launch)]
fn group_moments<F: Float>(
    x: &Tensor<F>,
    mean: &mut Tensor<F>,
    m2: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= mean.len() {
        terminate!();
    }
    let (rows, c) = (x.shape(2), x.shape(3));
    let base = (ABSOLUTE_POS / c) * rows * c + ABSOLUTE_POS % c;
    let shift = x[base];
    let mut s1 = F::new(0.0);
    let mut s2 = F::new(0.0);
    for i in 0..rows {
        let d = x[base + i * c] - shift;
        s1 += d;
        s2 += d * d;
    }
    let n = F::cast_from(rows as u32);
    mean[ABSOLUTE_POS] = shift + s1 / n;
    m2[ABSOLUTE_POS] = s2 - s1 * s1 / n;
}

/// Each sample's mean and biased variance, `[B, 1, 1, C]`, from its groups' moments `[B, G, C]`
/// of `rows` rows each.
#[cube(launch)]
fn sample_moments<F: Float>(
    group_mean: &Tensor<F>,
    group_m2: &Tensor<F>,
    mean: &mut Tensor<F>,
    var: &mut Tensor<F>,
    rows: u32,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= mean.len() {
        terminate!();
    }
    let (groups, c) = (group_mean.shape(1), group_mean.shape(2));
    let base = (ABSOLUTE_POS / c) * groups * c + ABSOLUTE_POS % c;
    let mut total = F::new(0.0);
    for g in 0..groups {
        total += group_mean[base + g * c];
    }
    let mu = total / F::cast_from(groups as u32);
    let n = F::cast_from(rows);
    let mut m2 = F::new(0.0);
    for g in 0..groups {
        let d = group_mean[base + g * c] - mu;
        m2 += group_m2[base + g * c] + n * d * d;
    }
    mean[ABSOLUTE_POS] = mu;
    var[ABSOLUTE_POS] = m2 / (n * F::cast_from(groups as u32));
}

/// Each group's `Σ g` and `Σ g (x - mean)`, `[B, G, C]`, `g = f'(a x + b) dy`.
#[cube(launch)]
fn group_gradient_sums<F: Float>(
    x: &Tensor<F>,
    dy: &Tensor<F>,
    mean: &Tensor<F>,
    a: &Tensor<F>,
    b: &Tensor<F>,
    s1: &mut Tensor<F>,
    s2: &mut Tensor<F>,
    #[comptime] f: Activation,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= s1.len() {
        terminate!();
    }
    let (groups, rows, c) = (x.shape(1), x.shape(2), x.shape(3));
    let base = (ABSOLUTE_POS / c) * rows * c + ABSOLUTE_POS % c;
    let at = (ABSOLUTE_POS / (groups * c)) * c + ABSOLUTE_POS % c;
    let (mu, ai, bi) = (mean[at], a[at], b[at]);
    let mut t1 = F::new(0.0);
    let mut t2 = F::new(0.0);
    for i in 0..rows {
        let v = x[base + i * c];
        let g = dy[base + i * c] * derivative::<F>(ai * v + bi, f);
        t1 += g;
        t2 += g * (v - mu);
    }
    s1[ABSOLUTE_POS] = t1;
    s2[ABSOLUTE_POS] = t2;
}

/// The sums over the groups of `[B, G, C]`, `[B, 1, 1, C]`, of two tensors.
#[cube(launch)]
fn sample_sums<F: Float>(
    a: &Tensor<F>,
    b: &Tensor<F>,
    sum_a: &mut Tensor<F>,
    sum_b: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= sum_a.len() {
        terminate!();
    }
    let (groups, c) = (a.shape(1), a.shape(2));
    let base = (ABSOLUTE_POS / c) * groups * c + ABSOLUTE_POS % c;
    let mut ta = F::new(0.0);
    let mut tb = F::new(0.0);
    for g in 0..groups {
        ta += a[base + g * c];
        tb += b[base + g * c];
    }
    sum_a[ABSOLUTE_POS] = ta;
    sum_b[ABSOLUTE_POS] = tb;
}

/// The forward's factors per sample and channel (`a x + b`) and the running estimates moved
/// towards the batch's, one thread per channel: `eps` is the batch norm's, `instance_eps` the
/// instance norm's (with `instance`), `unbias` the variance's factor `n / (n - 1)`.
#[cube(launch)]
fn forward_factors<F: Float>(
    mean: &Tensor<F>,
    var: &Tensor<F>,
    gamma: &Tensor<F>,
    beta: &Tensor<F>,
    running_mean: &Tensor<F>,
    running_var: &Tensor<F>,
    a: &mut Tensor<F>,
    b: &mut Tensor<F>,
    new_mean: &mut Tensor<F>,
    new_var: &mut Tensor<F>,
    constants: Constants,
    #[comptime] instance: bool,
    #[define(F)] _dtype: ElemType,
) {
    let c = gamma.len();
    let ch = ABSOLUTE_POS;
    if ch >= c {
        terminate!();
    }
    let samples = mean.len() / c;
    let inst_eps = F::cast_from(constants.instance_eps);
    let eps = F::cast_from(constants.eps);
    let m = F::cast_from(constants.momentum);
    let keep = F::new(1.0) - m;
    let mut gain = gamma[ch];
    if instance {
        let mut r = F::new(0.0);
        for s in 0..samples {
            let v = var[s * c + ch];
            r += v / (v + inst_eps);
        }
        let batch_var = r / F::cast_from(samples as u32);
        gain /= F::sqrt(batch_var + eps);
        new_mean[ch] = keep * running_mean[ch];
        new_var[ch] = keep * running_var[ch] + m * F::cast_from(constants.unbias) * batch_var;
        for s in 0..samples {
            let i = s * c + ch;
            let f = gain / F::sqrt(var[i] + inst_eps);
            a[i] = f;
            b[i] = beta[ch] - mean[i] * f;
        }
    } else {
        let f = gain / F::sqrt(var[ch] + eps);
        a[ch] = f;
        b[ch] = beta[ch] - mean[ch] * f;
        new_mean[ch] = keep * running_mean[ch] + m * mean[ch];
        new_var[ch] = keep * running_var[ch] + m * F::cast_from(constants.unbias) * var[ch];
    }
}

/// The norm's scalars, in f32.
#[derive(CubeLaunch, CubeType, Clone, Copy)]
struct Constants {
    instance_eps: f32,
    eps: f32,
    momentum: f32,
    unbias: f32,
}

/// The backward's factors per sample and channel (`dx = p dy + q x + r`) and the parameters'
/// gradients `[C]`, one thread per channel, from the sums over each sample's `entries` rows.
#[cube(launch)]
fn backward_factors<F: Float>(
    mean: &Tensor<F>,
    var: &Tensor<F>,
    gamma: &Tensor<F>,
    s1: &Tensor<F>,
    s2: &Tensor<F>,
    p: &mut Tensor<F>,
    q: &mut Tensor<F>,
    r: &mut Tensor<F>,
    d_gamma: &mut Tensor<F>,
    d_beta: &mut Tensor<F>,
    entries: u32,
    constants: Constants,
    #[comptime] instance: bool,
    #[define(F)] _dtype: ElemType,
) {
    let c = gamma.len();
    let ch = ABSOLUTE_POS;
    if ch >= c {
        terminate!();
    }
    let samples = mean.len() / c;
    let eps = F::cast_from(constants.instance_eps);
    let bn_eps = F::cast_from(constants.eps);
    let e = F::cast_from(entries);
    let one = F::new(1.0);
    if instance {
        // σ⁻¹ of the batch norm, and the sums of dy and dy z (z = (x - μ) s) over all samples
        let mut rs = F::new(0.0);
        let mut t1 = F::new(0.0);
        let mut t2 = F::new(0.0);
        for s in 0..samples {
            let i = s * c + ch;
            let v = var[i];
            rs += v / (v + eps);
            t1 += s1[i];
            t2 += s2[i] / F::sqrt(v + eps);
        }
        let sigma_inv = one / F::sqrt(rs / F::cast_from(samples as u32) + bn_eps);
        let dg = sigma_inv * t2;
        d_gamma[ch] = dg;
        d_beta[ch] = t1;
        let k = sigma_inv * dg / (F::cast_from(samples as u32) * e);
        for s in 0..samples {
            let i = s * c + ch;
            let si = one / F::sqrt(var[i] + eps);
            let qi = s2[i] * si / e + k * eps * si * si;
            let scale = si * gamma[ch] * sigma_inv;
            p[i] = scale;
            q[i] = F::new(0.0) - scale * qi * si;
            r[i] = scale * (qi * si * mean[ch + s * c] - s1[i] / e);
        }
    } else {
        let sigma_inv = one / F::sqrt(var[ch] + bn_eps);
        let dg = sigma_inv * s2[ch];
        d_gamma[ch] = dg;
        d_beta[ch] = s1[ch];
        let (m1, m2) = (s1[ch] / e, dg / e);
        let scale = gamma[ch] * sigma_inv;
        p[ch] = scale;
        q[ch] = F::new(0.0) - scale * sigma_inv * m2;
        r[ch] = scale * (sigma_inv * mean[ch] * m2 - m1);
    }
}

/// `out = f(a x + b)`, `a` and `b` per sample and channel (`[B, 1, 1, C]`).
#[cube(launch)]
fn scale_shift<F: Float>(
    x: &Tensor<F>,
    a: &Tensor<F>,
    b: &Tensor<F>,
    out: &mut Tensor<F>,
    #[comptime] f: Activation,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let c = a.shape(3);
    let i = (ABSOLUTE_POS / (x.shape(1) * x.shape(2) * c)) * c + ABSOLUTE_POS % c;
    out[ABSOLUTE_POS] = activate::<F>(a[i] * x[ABSOLUTE_POS] + b[i], f);
}

/// `out = p g + q x + r`, `g = f'(a x + b) dy`, `a`, `b`, `p`, `q` and `r` per sample and channel.
#[cube(launch)]
fn gradient_of_x<F: Float>(
    dy: &Tensor<F>,
    x: &Tensor<F>,
    a: &Tensor<F>,
    b: &Tensor<F>,
    p: &Tensor<F>,
    q: &Tensor<F>,
    r: &Tensor<F>,
    out: &mut Tensor<F>,
    #[comptime] f: Activation,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let c = p.shape(3);
    let i = (ABSOLUTE_POS / (x.shape(1) * x.shape(2) * c)) * c + ABSOLUTE_POS % c;
    let v = x[ABSOLUTE_POS];
    let g = dy[ABSOLUTE_POS] * derivative::<F>(a[i] * v + b[i], f);
    out[ABSOLUTE_POS] = p[i] * g + q[i] * v + r[i];
}

impl RowNormOps for CubeBackend {
    fn row_norm(
        x: CubeTensor,
        gamma: CubeTensor,
        beta: CubeTensor,
        running_mean: CubeTensor,
        running_var: CubeTensor,
        norm: RowNorm,
    ) -> (
        CubeTensor,
        CubeTensor,
        CubeTensor,
        CubeTensor,
        CubeTensor,
        CubeTensor,
        CubeTensor,
    ) {
        let shape = x.shape();
        let [x, gamma, beta, running_mean, running_var] =
            [x, gamma, beta, running_mean, running_var].map(into_contiguous);
        let x = norm.grouped::<Self>(x);
        let [b, g, m, c] = dims::<Self, 4>(&x);
        let new = |shape: &[usize]| empty_like(&x, shape);
        let (group_mean, group_m2) = (new(&[b, g, c]), new(&[b, g, c]));
        launch(&x, b * g * c, |client, count, dim, dtype| {
            group_moments::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                group_mean.clone().into_tensor_arg(),
                group_m2.clone().into_tensor_arg(),
                dtype,
            )
        });
        let (mean, var) = (new(&[b, 1, 1, c]), new(&[b, 1, 1, c]));
        launch(&x, b * c, |client, count, dim, dtype| {
            sample_moments::launch(
                client,
                count,
                dim,
                group_mean.into_tensor_arg(),
                group_m2.into_tensor_arg(),
                mean.clone().into_tensor_arg(),
                var.clone().into_tensor_arg(),
                m as u32,
                dtype,
            )
        });
        let (scale, shift) = (new(&[b, 1, 1, c]), new(&[b, 1, 1, c]));
        let (new_mean, new_var) = (new(&[c]), new(&[c]));
        launch(&x, c, |client, count, dim, dtype| {
            forward_factors::launch(
                client,
                count,
                dim,
                mean.clone().into_tensor_arg(),
                var.clone().into_tensor_arg(),
                gamma.into_tensor_arg(),
                beta.into_tensor_arg(),
                running_mean.into_tensor_arg(),
                running_var.into_tensor_arg(),
                scale.clone().into_tensor_arg(),
                shift.clone().into_tensor_arg(),
                new_mean.clone().into_tensor_arg(),
                new_var.clone().into_tensor_arg(),
                constants(norm, b * g * m),
                norm.instance_eps.is_some(),
                dtype,
            )
        });
        let y = new(&[b, g, m, c]);
        launch(&x, b * g * m * c, |client, count, dim, dtype| {
            scale_shift::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                scale.clone().into_tensor_arg(),
                shift.clone().into_tensor_arg(),
                y.clone().into_tensor_arg(),
                norm.then,
                dtype,
            )
        });
        let y = Self::float_reshape(y, shape);
        (y, mean, var, scale, shift, new_mean, new_var)
    }

    fn row_norm_backward(
        x: CubeTensor,
        mean: CubeTensor,
        var: CubeTensor,
        a: CubeTensor,
        b_factor: CubeTensor,
        gamma: CubeTensor,
        dy: CubeTensor,
        norm: RowNorm,
    ) -> (CubeTensor, CubeTensor, CubeTensor) {
        let shape = x.shape();
        let [x, dy, gamma] = [x, dy, gamma].map(into_contiguous);
        let [x, dy] = [x, dy].map(|t| norm.grouped::<Self>(t));
        let [b, g, m, c] = dims::<Self, 4>(&x);
        assert_eq!(
            dy.shape(),
            x.shape(),
            "norm backward: a gradient of {:?} for an input of {:?}",
            dy.shape(),
            x.shape()
        );
        let new = |shape: &[usize]| empty_like(&x, shape);
        let (group_s1, group_s2) = (new(&[b, g, c]), new(&[b, g, c]));
        launch(&x, b * g * c, |client, count, dim, dtype| {
            group_gradient_sums::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                dy.clone().into_tensor_arg(),
                mean.clone().into_tensor_arg(),
                a.clone().into_tensor_arg(),
                b_factor.clone().into_tensor_arg(),
                group_s1.clone().into_tensor_arg(),
                group_s2.clone().into_tensor_arg(),
                norm.then,
                dtype,
            )
        });
        let (s1, s2) = (new(&[b, 1, 1, c]), new(&[b, 1, 1, c]));
        launch(&x, b * c, |client, count, dim, dtype| {
            sample_sums::launch(
                client,
                count,
                dim,
                group_s1.into_tensor_arg(),
                group_s2.into_tensor_arg(),
                s1.clone().into_tensor_arg(),
                s2.clone().into_tensor_arg(),
                dtype,
            )
        });
        let [p, q, r] = [(); 3].map(|_| new(&[b, 1, 1, c]));
        let (d_gamma, d_beta) = (new(&[c]), new(&[c]));
        launch(&x, c, |client, count, dim, dtype| {
            backward_factors::launch(
                client,
                count,
                dim,
                mean.into_tensor_arg(),
                var.into_tensor_arg(),
                gamma.into_tensor_arg(),
                s1.into_tensor_arg(),
                s2.into_tensor_arg(),
                p.clone().into_tensor_arg(),
                q.clone().into_tensor_arg(),
                r.clone().into_tensor_arg(),
                d_gamma.clone().into_tensor_arg(),
                d_beta.clone().into_tensor_arg(),
                (g * m) as u32,
                constants(norm, b * g * m),
                norm.instance_eps.is_some(),
                dtype,
            )
        });
        let dx = new(&[b, g, m, c]);
        launch(&x, b * g * m * c, |client, count, dim, dtype| {
            gradient_of_x::launch(
                client,
                count,
                dim,
                dy.into_tensor_arg(),
                x.clone().into_tensor_arg(),
                a.into_tensor_arg(),
                b_factor.into_tensor_arg(),
                p.into_tensor_arg(),
                q.into_tensor_arg(),
                r.into_tensor_arg(),
                dx.clone().into_tensor_arg(),
                norm.then,
                dtype,
            )
        });
        (Self::float_reshape(dx, shape), d_gamma, d_beta)
    }
}

/// The kernels' scalars for `norm` over `rows` rows.
fn constants(norm: RowNorm, rows: usize) -> ConstantsLaunch {
    ConstantsLaunch::new(
        norm.instance_eps.unwrap_or(0.0) as f32,
        norm.eps as f32,
        norm.momentum as f32,
        (rows as f64 / (rows.max(2) - 1) as f64) as f32,
    )
}

/// Each row's mean and `1 / sqrt(var + eps)`, `[R]`, of the rows of `x: [.., C]`: a row's `LANES`
/// threads sum every `LANES`-th channel about the row's first entry (neighbouring threads read
/// neighbouring addresses), and its first thread adds up their sums.
#[cube(launch)]
fn row_moments<F: Float>(
    x: &Tensor<F>,
    mean: &mut Tensor<F>,
    rstd: &mut Tensor<F>,
    eps: f32,
    #[define(F)] _dtype: ElemType,
) {
    let c = x.shape(x.rank() - 1);
    let lane = UNIT_POS_X as usize;
    let slot = UNIT_POS_Y as usize * LANES;
    let row = CUBE_POS * ROWS + UNIT_POS_Y as usize;
    let mut sums = Shared::<[F]>::new_slice(LANES * ROWS);
    let mut squares = Shared::<[F]>::new_slice(LANES * ROWS);
    let mut t1 = F::new(0.0);
    let mut t2 = F::new(0.0);
    let mut shift = F::new(0.0);
    if row < mean.len() {
        shift = x[row * c];
        for k in 0..c.div_ceil(LANES) {
            let j = k * LANES + lane;
            if j < c {
                let d = x[row * c + j] - shift;
                t1 += d;
                t2 += d * d;
            }
        }
    }
    sums[slot + lane] = t1;
    squares[slot + lane] = t2;
    sync_cube();
    if lane == 0 && row < mean.len() {
        let mut s1 = F::new(0.0);
        let mut s2 = F::new(0.0);
        for l in 0..LANES {
            s1 += sums[slot + l];
            s2 += squares[slot + l];
        }
        let n = F::cast_from(c as u32);
        let m = s1 / n;
        mean[row] = shift + m;
        rstd[row] = F::new(1.0) / F::sqrt((s2 - s1 * m) / n + F::cast_from(eps));
    }
}

/// Each row's means over its channels of `g = γ dy` and `g x̂`, `[R]`, as [`row_moments`] sums.
#[cube(launch)]
fn row_gradient_moments<F: Float>(
    x: &Tensor<F>,
    dy: &Tensor<F>,
    mean: &Tensor<F>,
    rstd: &Tensor<F>,
    gamma: &Tensor<F>,
    m1: &mut Tensor<F>,
    m2: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    let c = gamma.len();
    let lane = UNIT_POS_X as usize;
    let slot = UNIT_POS_Y as usize * LANES;
    let row = CUBE_POS * ROWS + UNIT_POS_Y as usize;
    let mut sums = Shared::<[F]>::new_slice(LANES * ROWS);
    let mut products = Shared::<[F]>::new_slice(LANES * ROWS);
    let mut t1 = F::new(0.0);
    let mut t2 = F::new(0.0);
    if row < mean.len() {
        let (mu, s) = (mean[row], rstd[row]);
        for k in 0..c.div_ceil(LANES) {
            let j = k * LANES + lane;
            if j < c {
                let g = gamma[j] * dy[row * c + j];
                t1 += g;
                t2 += g * (x[row * c + j] - mu) * s;
            }
        }
    }
    sums[slot + lane] = t1;
    products[slot + lane] = t2;
    sync_cube();
    if lane == 0 && row < mean.len() {
        let mut s1 = F::new(0.0);
        let mut s2 = F::new(0.0);
        for l in 0..LANES {
            s1 += sums[slot + l];
            s2 += products[slot + l];
        }
        let n = F::cast_from(c as u32);
        m1[row] = s1 / n;
        m2[row] = s2 / n;
    }
}

/// `out = γ x̂ + β`, `x̂ = (x - mean) rstd` per row.
#[cube(launch)]
fn layer_scale_shift<F: Float>(
    x: &Tensor<F>,
    mean: &Tensor<F>,
    rstd: &Tensor<F>,
    gamma: &Tensor<F>,
    beta: &Tensor<F>,
    out: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let c = gamma.len();
    let (row, ch) = (ABSOLUTE_POS / c, ABSOLUTE_POS % c);
    out[ABSOLUTE_POS] = (x[ABSOLUTE_POS] - mean[row]) * rstd[row] * gamma[ch] + beta[ch];
}

/// `out = rstd (γ dy - m1 - x̂ m2)` per row.
#[cube(launch)]
fn layer_gradient_of_x<F: Float>(
    x: &Tensor<F>,
    dy: &Tensor<F>,
    mean: &Tensor<F>,
    rstd: &Tensor<F>,
    gamma: &Tensor<F>,
    m1: &Tensor<F>,
    m2: &Tensor<F>,
    out: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let c = gamma.len();
    let (row, ch) = (ABSOLUTE_POS / c, ABSOLUTE_POS % c);
    let s = rstd[row];
    let normed = (x[ABSOLUTE_POS] - mean[row]) * s;
    out[ABSOLUTE_POS] = s * (gamma[ch] * dy[ABSOLUTE_POS] - m1[row] - normed * m2[row]);
}

/// Each group's `Σ dy x̂` and `Σ dy`, `[1, G, C]`, of `x, dy: [G, M, C]`, one thread per group and
/// channel.
#[cube(launch)]
fn group_parameter_sums<F: Float>(
    x: &Tensor<F>,
    dy: &Tensor<F>,
    mean: &Tensor<F>,
    rstd: &Tensor<F>,
    d_gamma: &mut Tensor<F>,
    d_beta: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= d_gamma.len() {
        terminate!();
    }
    let (rows, c) = (x.shape(1), x.shape(2));
    let first = (ABSOLUTE_POS / c) * rows;
    let ch = ABSOLUTE_POS % c;
    let mut t1 = F::new(0.0);
    let mut t2 = F::new(0.0);
    for i in 0..rows {
        let row = first + i;
        let g = dy[row * c + ch];
        t1 += g * (x[row * c + ch] - mean[row]) * rstd[row];
        t2 += g;
    }
    d_gamma[ABSOLUTE_POS] = t1;
    d_beta[ABSOLUTE_POS] = t2;
}

impl LayerNormOps for CubeBackend {
    fn layer_norm_rows(
        x: CubeTensor,
        gamma: CubeTensor,
        beta: CubeTensor,
        eps: f64,
        _groups: usize,
    ) -> (CubeTensor, CubeTensor, CubeTensor) {
        let [x, gamma, beta] = [x, gamma, beta].map(into_contiguous);
        let shape = x.shape();
        let rows = shape.num_elements() / gamma.shape().num_elements();
        let mut stats: Vec<usize> = (0..shape.num_dims()).map(|i| shape[i]).collect();
        stats[shape.num_dims() - 1] = 1;
        let (mean, rstd) = (empty_like(&x, &stats), empty_like(&x, &stats));
        launch_rows(&x, rows, |client, count, dim, dtype| {
            row_moments::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                mean.clone().into_tensor_arg(),
                rstd.clone().into_tensor_arg(),
                eps as f32,
                dtype,
            )
        });
        let y = empty_like(&x, &shape);
        launch(&x, shape.num_elements(), |client, count, dim, dtype| {
            layer_scale_shift::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                mean.clone().into_tensor_arg(),
                rstd.clone().into_tensor_arg(),
                gamma.into_tensor_arg(),
                beta.into_tensor_arg(),
                y.clone().into_tensor_arg(),
                dtype,
            )
        });
        (y, mean, rstd)
    }

    fn layer_norm_backward(
        x: CubeTensor,
        mean: CubeTensor,
        rstd: CubeTensor,
        gamma: CubeTensor,
        dy: CubeTensor,
        groups: usize,
    ) -> (CubeTensor, CubeTensor, CubeTensor) {
        let shape = x.shape();
        let [x, dy, gamma] = [x, dy, gamma].map(into_contiguous);
        let [x, dy] = [x, dy].map(|t| super::in_row_groups::<Self>(t, groups));
        let [g, m, c] = dims::<Self, 3>(&x);
        let (m1, m2) = (empty_like(&x, &[g, m, 1]), empty_like(&x, &[g, m, 1]));
        launch_rows(&x, g * m, |client, count, dim, dtype| {
            row_gradient_moments::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                dy.clone().into_tensor_arg(),
                mean.clone().into_tensor_arg(),
                rstd.clone().into_tensor_arg(),
                gamma.clone().into_tensor_arg(),
                m1.clone().into_tensor_arg(),
                m2.clone().into_tensor_arg(),
                dtype,
            )
        });
        let dx = empty_like(&x, &[g, m, c]);
        launch(&x, g * m * c, |client, count, dim, dtype| {
            layer_gradient_of_x::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                dy.clone().into_tensor_arg(),
                mean.clone().into_tensor_arg(),
                rstd.clone().into_tensor_arg(),
                gamma.into_tensor_arg(),
                m1.into_tensor_arg(),
                m2.into_tensor_arg(),
                dx.clone().into_tensor_arg(),
                dtype,
            )
        });
        let (group_dg, group_db) = (empty_like(&x, &[1, g, c]), empty_like(&x, &[1, g, c]));
        launch(&x, g * c, |client, count, dim, dtype| {
            group_parameter_sums::launch(
                client,
                count,
                dim,
                x.clone().into_tensor_arg(),
                dy.into_tensor_arg(),
                mean.into_tensor_arg(),
                rstd.into_tensor_arg(),
                group_dg.clone().into_tensor_arg(),
                group_db.clone().into_tensor_arg(),
                dtype,
            )
        });
        let (d_gamma, d_beta) = (empty_like(&x, &[c]), empty_like(&x, &[c]));
        launch(&x, c, |client, count, dim, dtype| {
            sample_sums::launch(
                client,
                count,
                dim,
                group_dg.into_tensor_arg(),
                group_db.into_tensor_arg(),
                d_gamma.clone().into_tensor_arg(),
                d_beta.clone().into_tensor_arg(),
                dtype,
            )
        });
        (Self::float_reshape(dx, shape), d_gamma, d_beta)
    }
}
