//! Robust essential-matrix estimation: LO-MSAC over the five-point solver, then pose recovery.
//!
//! Scoring is MSAC (truncated squared Sampson distance); inliers are points whose Sampson
//! distance is at most `threshold`, the test OpenCV's `findEssentialMat` applies. Hypotheses are
//! verified on the points in a random order with Capel's bail-out test (a model whose inlier
//! count on a prefix is far below the best model's rate is dropped early). Each new best model is
//! locally optimised (Sampson-reweighted eight-point fits on its inliers with a shrinking
//! threshold), and the final model is polished by Levenberg–Marquardt on the Sampson residuals of
//! its inliers over the 5-DoF essential manifold.

use nalgebra::{Matrix3, Matrix5, Rotation3, Vector3, Vector5};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::GeometryError;
use crate::essential::{decompose_essential, essential_from_pose};
use crate::pose::{RecoveredPose, recover_pose};
use crate::solvers::{essential_eight_point, essential_five_point};

/// Parameters of [`estimate_essential`]. Defaults follow the CLNet evaluation call (spec §6.3b).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RansacParams {
    /// Inlier threshold on the Sampson distance (not squared), in normalised coordinates.
    pub threshold: f64,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    /// Hard cap on the number of minimal samples.
    pub max_iterations: usize,
    /// Seed of the sampler (ChaCha8), so results are reproducible.
    pub seed: u64,
    /// Local optimisation of each new best model and a final polish (off = plain MSAC).
    pub local_optimization: bool,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            threshold: 1e-3,
            confidence: 0.99999,
            max_iterations: 10_000,
            seed: 0,
            local_optimization: true,
        }
    }
}

/// Result of [`estimate_essential`].
#[derive(Debug, Clone, PartialEq)]
pub struct EssentialEstimate {
    /// Best essential matrix, unit Frobenius norm.
    pub e: Matrix3<f64>,
    /// Sampson distance ≤ threshold, in input order.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Minimal samples drawn.
    pub iterations: usize,
}

/// MSAC cost and inlier count of a model.
#[derive(Debug, Clone, Copy)]
struct Score {
    cost: f64,
    inliers: usize,
}

/// The correspondences `[x1, y1, x2, y2]` in a random order (so that any prefix is a random
/// subset, which the bail-out test relies on).
struct Data {
    p: Vec<[f64; 4]>,
    /// `order[k]` = input index of `p[k]`.
    order: Vec<usize>,
    thr2: f64,
}

/// Squared Sampson residual parts `(r², den)`: `d² = r² / den`.
#[inline(always)]
fn sampson_parts(e: &Matrix3<f64>, q: &[f64; 4]) -> (f64, f64) {
    let [x1, y1, x2, y2] = *q;
    let ex = e[(0, 0)] * x1 + e[(0, 1)] * y1 + e[(0, 2)];
    let ey = e[(1, 0)] * x1 + e[(1, 1)] * y1 + e[(1, 2)];
    let ez = e[(2, 0)] * x1 + e[(2, 1)] * y1 + e[(2, 2)];
    let fx = e[(0, 0)] * x2 + e[(1, 0)] * y2 + e[(2, 0)];
    let fy = e[(0, 1)] * x2 + e[(1, 1)] * y2 + e[(2, 1)];
    let r = x2 * ex + y2 * ey + ez;
    (r * r, ex * ex + ey * ey + fx * fx + fy * fy)
}

impl Data {
    /// Full MSAC score, or `None` as soon as the model cannot beat `best` (cost bound, or the
    /// bail-out test on the inlier rate of a prefix, 3σ below the best model's rate).
    fn score(&self, e: &Matrix3<f64>, best: Option<Score>) -> Option<Score> {
        let thr2 = self.thr2;
        let n = self.p.len();
        let (bound, rate) = match best {
            Some(b) => (b.cost, b.inliers as f64 / n as f64),
            None => (f64::INFINITY, 0.0),
        };
        let mut cost = 0.0;
        let mut inl = 0usize;
        let mut checkpoint = 32;
        for (k, q) in self.p.iter().enumerate() {
            let (r2, den) = sampson_parts(e, q);
            // min(r²/den, thr²) without dividing for outliers.
            if r2 <= thr2 * den && den > 0.0 {
                cost += r2 / den;
                inl += 1;
            } else {
                cost += thr2;
            }
            if k + 1 == checkpoint {
                checkpoint *= 2;
                if cost >= bound {
                    return None;
                }
                let m = (k + 1) as f64;
                let expected = m * rate;
                if (inl as f64) < expected - 3.0 * (expected * (1.0 - rate)).sqrt() - 1.0 {
                    return None;
                }
            }
        }
        (cost < bound).then_some(Score { cost, inliers: inl })
    }

    fn is_inlier(&self, e: &Matrix3<f64>, k: usize) -> bool {
        let (r2, den) = sampson_parts(e, &self.p[k]);
        r2 <= self.thr2 * den && den > 0.0
    }

    fn point_pair(&self, k: usize) -> ([f64; 2], [f64; 2]) {
        let q = self.p[k];
        ([q[0], q[1]], [q[2], q[3]])
    }
}

fn iterations_needed(confidence: f64, inlier_ratio: f64, sample: i32) -> f64 {
    let w = inlier_ratio.powi(sample);
    if w <= 0.0 {
        return f64::INFINITY;
    }
    if w >= 1.0 {
        return 0.0;
    }
    ((1.0 - confidence).ln() / (1.0 - w).ln()).max(0.0)
}

/// Robustly estimates the essential matrix of calibrated correspondences (LO-MSAC + 5-point).
pub fn estimate_essential(
    pts1: &[[f64; 2]],
    pts2: &[[f64; 2]],
    params: &RansacParams,
) -> Result<EssentialEstimate, GeometryError> {
    if pts1.len() != pts2.len() {
        return Err(GeometryError::LengthMismatch {
            what: "pts2",
            got: pts2.len(),
            expected: pts1.len(),
        });
    }
    let n = pts1.len();
    if n < 5 {
        return Err(GeometryError::TooFewPoints { needed: 5, got: n });
    }
    if pts1.iter().chain(pts2).flatten().any(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let data = Data {
        p: order
            .iter()
            .map(|&i| [pts1[i][0], pts1[i][1], pts2[i][0], pts2[i][1]])
            .collect(),
        order,
        thr2: params.threshold * params.threshold,
    };

    let mut best: Option<(Matrix3<f64>, Score)> = None;
    let mut limit = params.max_iterations as f64;
    let mut iterations = 0;
    let (mut s1, mut s2) = (Vec::with_capacity(5), Vec::with_capacity(5));
    while (iterations as f64) < limit && iterations < params.max_iterations {
        iterations += 1;
        s1.clear();
        s2.clear();
        for k in rand::seq::index::sample(&mut rng, n, 5) {
            let (a, b) = data.point_pair(k);
            s1.push(a);
            s2.push(b);
        }
        let mut improved = false;
        for e in essential_five_point(&s1, &s2) {
            if let Some(s) = data.score(&e, best.map(|b| b.1)) {
                best = Some((e, s));
                improved = true;
            }
        }
        if !improved {
            continue;
        }
        if params.local_optimization {
            let (e, s) = best.unwrap();
            best = Some(local_optimize(&data, e, s));
        }
        let s = best.unwrap().1;
        limit = iterations_needed(params.confidence, s.inliers as f64 / n as f64, 5);
    }
    let (mut e, s) = best.ok_or(GeometryError::NoModel)?;
    if params.local_optimization
        && let Some(p) = polish(&data, &e)
    {
        // Keep the polished model unless it loses much support: with a robust loss it may
        // legitimately have a higher MSAC cost and a few inliers less (it ignores the stray
        // outliers that fall inside the threshold and pulled the least-squares fits).
        let kept = (0..n).filter(|&k| data.is_inlier(&p, k)).count();
        if kept as f64 >= 0.95 * s.inliers as f64 || data.score(&p, Some(s)).is_some() {
            e = p;
        }
    }
    let mut inliers = vec![false; n];
    for k in 0..n {
        inliers[data.order[k]] = data.is_inlier(&e, k);
    }
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    Ok(EssentialEstimate {
        e,
        inliers,
        num_inliers,
        iterations,
    })
}

/// LO step: Sampson-reweighted least-squares fits on the inliers at a threshold shrinking from
/// 3× to 1×; keeps whatever lowers the MSAC cost.
fn local_optimize(data: &Data, e0: Matrix3<f64>, s0: Score) -> (Matrix3<f64>, Score) {
    let mut best = (e0, s0);
    let mut cur = e0;
    const STEPS: usize = 6;
    let (mut s1, mut s2, mut w) = (Vec::new(), Vec::new(), Vec::new());
    for step in 0..STEPS {
        let mult = 3.0 - 2.0 * step as f64 / (STEPS - 1) as f64;
        let t2 = data.thr2 * mult * mult;
        s1.clear();
        s2.clear();
        w.clear();
        for q in &data.p {
            let (r2, den) = sampson_parts(&cur, q);
            if r2 <= t2 * den && den > 1e-300 {
                s1.push([q[0], q[1]]);
                s2.push([q[2], q[3]]);
                w.push(1.0 / den);
            }
        }
        if s1.len() < 8 {
            break;
        }
        let Some(e) = essential_eight_point(&s1, &s2, Some(&w)) else {
            break;
        };
        cur = e;
        if let Some(s) = data.score(&e, Some(best.1)) {
            best = (e, s);
        }
    }
    best
}

/// Levenberg–Marquardt on the signed Sampson residuals of the inliers with a Cauchy loss,
/// `E = [t]x R` with `R ← R·exp([ω]x)` and `t` moved on the unit sphere (5 parameters, numeric
/// Jacobian). The loss scale comes from the residuals' median absolute value (95 %-efficient
/// Cauchy constant), so stray outliers that happen to fall inside the threshold barely pull.
fn polish(data: &Data, e: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let pts: Vec<[f64; 4]> = (0..data.p.len())
        .filter(|&k| data.is_inlier(e, k))
        .map(|k| data.p[k])
        .collect();
    if pts.len() < 6 {
        return None;
    }
    let (mut r, mut t) = decompose_essential(e)[0];
    let residuals = |r: &Matrix3<f64>, t: &Vector3<f64>, out: &mut Vec<f64>| {
        let e = essential_from_pose(r, t);
        out.clear();
        out.extend(pts.iter().map(|q| {
            let [x1, y1, x2, y2] = *q;
            let ex = e * Vector3::new(x1, y1, 1.0);
            let etx = e.tr_mul(&Vector3::new(x2, y2, 1.0));
            let den = ex.x * ex.x + ex.y * ex.y + etx.x * etx.x + etx.y * etx.y;
            Vector3::new(x2, y2, 1.0).dot(&ex) / den.max(1e-300).sqrt()
        }));
    };
    let apply = |r: &Matrix3<f64>, t: &Vector3<f64>, d: &Vector5<f64>| {
        let (b1, b2) = tangent_basis(t);
        let r2 = r * Rotation3::new(Vector3::new(d[0], d[1], d[2])).matrix();
        let t2 = (t + b1 * d[3] + b2 * d[4]).normalize();
        (r2, t2)
    };
    let mut res = Vec::with_capacity(pts.len());
    let mut tmp = Vec::with_capacity(pts.len());
    let mut plus = Vec::with_capacity(pts.len());
    residuals(&r, &t, &mut res);
    let mut jac = vec![[0.0f64; 5]; pts.len()];
    let floor = 1e-3 * data.thr2.sqrt();
    let mut last_scale = f64::INFINITY;
    // Rounds of LM at a fixed loss scale, the scale re-estimated in between: a scale taken
    // from a biased start stays too wide to suppress the stray outliers.
    for _round in 0..4 {
        let mut abs: Vec<f64> = res.iter().map(|v| v.abs()).collect();
        let mid = abs.len() / 2;
        let median = *abs.select_nth_unstable_by(mid, f64::total_cmp).1;
        let scale = (2.385 * 1.4826 * median).max(floor);
        if scale > 0.5 * last_scale {
            break;
        }
        last_scale = scale;
        let s2 = scale * scale;
        let loss = |res: &[f64]| res.iter().map(|v| (1.0 + v * v / s2).ln()).sum::<f64>();
        let mut cost = loss(&res);
        let mut lambda = 1e-3;
        for _ in 0..10 {
            // Numeric Jacobian (central differences).
            let h = 1e-7;
            for k in 0..5 {
                let mut d = Vector5::zeros();
                d[k] = h;
                let (rp, tp) = apply(&r, &t, &d);
                residuals(&rp, &tp, &mut plus);
                d[k] = -h;
                let (rm, tm) = apply(&r, &t, &d);
                residuals(&rm, &tm, &mut tmp);
                for (row, (p, m)) in jac.iter_mut().zip(plus.iter().zip(&tmp)) {
                    row[k] = (p - m) / (2.0 * h);
                }
            }
            // IRLS weights of the Cauchy loss.
            let mut jtj = Matrix5::<f64>::zeros();
            let mut jtr = Vector5::<f64>::zeros();
            for (row, &ri) in jac.iter().zip(&res) {
                let w = 1.0 / (1.0 + ri * ri / s2);
                let j = Vector5::from(*row);
                jtj.syger(w, &j, &j, 1.0);
                jtr += j * (w * ri);
            }
            let mut accepted = false;
            for _ in 0..5 {
                let mut a = jtj;
                for k in 0..5 {
                    a[(k, k)] *= 1.0 + lambda;
                    a[(k, k)] += 1e-18;
                }
                let Some(step) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
                    lambda *= 10.0;
                    continue;
                };
                let (rn, tn) = apply(&r, &t, &step);
                residuals(&rn, &tn, &mut tmp);
                let c = loss(&tmp);
                if c < cost {
                    let rel = (cost - c) / cost.max(1e-300);
                    r = rn;
                    t = tn;
                    cost = c;
                    std::mem::swap(&mut res, &mut tmp);
                    lambda = (lambda * 0.1).max(1e-9);
                    accepted = rel > 1e-12;
                    break;
                }
                lambda *= 10.0;
            }
            if !accepted {
                break;
            }
        }
    }
    let e = essential_from_pose(&r, &t);
    Some(e / e.norm())
}

/// Two unit vectors orthogonal to `t` and to each other.
fn tangent_basis(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if t.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let b1 = t.cross(&a).normalize();
    let b2 = t.cross(&b1).normalize();
    (b1, b2)
}

/// The full classical pipeline (spec §6.3b): [`estimate_essential`], then [`recover_pose`]
/// restricted to the RANSAC inliers.
pub fn estimate_pose(
    pts1: &[[f64; 2]],
    pts2: &[[f64; 2]],
    params: &RansacParams,
) -> Result<RecoveredPose, GeometryError> {
    let est = estimate_essential(pts1, pts2, params)?;
    recover_pose(&est.e, pts1, pts2, Some(&est.inliers))
}
