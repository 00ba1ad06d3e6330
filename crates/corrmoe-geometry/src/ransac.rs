//! Robust essential-matrix estimation: LO-MSAC over the five-point solver, then pose recovery.
//!
//! Scoring is MSAC (truncated squared Sampson distance); inliers are points whose Sampson
//! distance is at most `threshold`, the test OpenCV's `findEssentialMat` applies. Hypotheses are
//! verified on the points in a random order with Capel's bail-out test (a model whose inlier
//! count on a prefix is far below the best model's rate is dropped early). Each new best model is
//! locally optimised (Sampson-reweighted eight-point fits on its inliers with a shrinking
//! threshold), and the final model is polished by Levenberg–Marquardt on the Sampson residuals of
//! its inliers over the 5-DoF essential manifold ([`crate::refine`]).

use nalgebra::Matrix3;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::GeometryError;
use crate::pose::{RecoveredPose, recover_pose};
use crate::refine::refine_essential;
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

/// The final polish: [`refine_essential`] on the inliers with unit weights and the Cauchy loss,
/// so stray outliers that happen to fall inside the threshold barely pull.
fn polish(data: &Data, e: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let pts: Vec<[f64; 4]> = (0..data.p.len())
        .filter(|&k| data.is_inlier(e, k))
        .map(|k| data.p[k])
        .collect();
    let floor = 1e-3 * data.thr2.sqrt();
    refine_essential(e, &pts, &vec![1.0; pts.len()], floor)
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
