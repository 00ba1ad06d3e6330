//! Robust relative pose: LO-MSAC over the five-point solver, scored with cheirality.
//!
//! Every essential matrix of a minimal sample becomes the pose of its decomposition that puts the
//! sample's first point in front of both cameras (one in general). A pose is scored by MSAC on
//! the Sampson distance: a point is an inlier when its Sampson distance is at most `threshold`
//! (the test OpenCV's `findEssentialMat` applies) and it lies in front of both cameras; inliers
//! cost their squared distance, every other point `threshold²`. Hypotheses are verified on the
//! points in a random order with Capel's bail-out test (a model whose inlier count on a prefix is
//! far below the best model's rate is dropped early). Each minimal model with a lower cost or
//! more inliers than every minimal model before it is locally optimised: Levenberg–Marquardt
//! over the pose on the Sampson residuals with a loss truncated at the threshold, from the points
//! within √5 × threshold ([`crate::refine`]); the optimised model replaces the best if it scores
//! better. After the sampling the best model is optimised once more, then refined on its inliers
//! with a Cauchy loss whose scale follows their residuals ([`crate::refine_essential`]'s rounds),
//! so that stray outliers inside the threshold barely pull. The local optimisation's design and defaults are
//! PoseLib's (Larsson et al.); the README measures what each part adds.
//!
//! [`estimate_essential_weighted`] takes a weight per point (a network's): minimal samples come
//! from PROSAC's sampler over the points ranked by weight ([`crate::prosac`]), and the local
//! optimisation and final refinement weigh each residual by it.

use nalgebra::Matrix3;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::GeometryError;
use crate::distance::sampson_residual;
use crate::essential::{decompose_essential, essential_from_pose};
use crate::pose::{Pose, RecoveredPose, in_front, recover_pose};
use crate::prosac::Prosac;
use crate::refine::{Loss, refine_pose, refine_pose_adaptive};
use crate::solvers::essential_five_point;

/// Parameters of [`estimate_essential`]. The threshold and confidence follow the CLNet evaluation
/// call (spec §6.3b), the iteration cap PoseLib.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RansacParams {
    /// Inlier threshold on the Sampson distance (not squared), in normalised coordinates (see
    /// [`pixel_threshold`] for one given in pixels).
    pub threshold: f64,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    /// Hard cap on the number of minimal samples. The default is PoseLib's, 100,000: where few
    /// matches are inliers (10 % on the held-out bird) 10,000 samples rarely hold a clean one
    /// (bird, 1 px, seed 0: AUC@5/20 0.7/10.6 at 10,000 against 7.5/38.0 at 100,000, README).
    pub max_iterations: usize,
    /// Seed of the sampler (ChaCha8), so results are reproducible.
    pub seed: u64,
    /// Local optimisation of the promising models and the final refinement (off = plain MSAC).
    pub local_optimization: bool,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            threshold: 1e-3,
            confidence: 0.99999,
            max_iterations: 100_000,
            seed: 0,
            local_optimization: true,
        }
    }
}

/// A threshold of `px` pixels in the normalised coordinates of two cameras with intrinsics `k1`
/// and `k2` (row-major 3×3): `px` times the mean of the reciprocal focal lengths, each focal the
/// mean of `fx` and `fy` (PoseLib's conversion, so thresholds in pixels mean the same in both).
pub fn pixel_threshold(px: f64, k1: &Matrix3<f64>, k2: &Matrix3<f64>) -> f64 {
    let focal = |k: &Matrix3<f64>| 0.5 * (k[(0, 0)] + k[(1, 1)]);
    px * 0.5 * (1.0 / focal(k1) + 1.0 / focal(k2))
}

/// Result of [`estimate_essential`].
#[derive(Debug, Clone, PartialEq)]
pub struct EssentialEstimate {
    /// Best essential matrix, unit Frobenius norm.
    pub e: Matrix3<f64>,
    /// The pose of `e` that the inliers' cheirality chose.
    pub pose: Pose,
    /// Sampson distance ≤ threshold and in front of both cameras, in input order.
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

/// What a model must beat to be worth scoring in full.
#[derive(Debug, Clone, Copy)]
enum Bar {
    None,
    /// A lower cost than this model's: to replace the best model.
    Cost(Score),
    /// A lower cost than `cost` or more inliers than `inliers` (the lowest cost and the most
    /// inliers of the minimal models so far): to be locally optimised. PoseLib optimises every
    /// minimal model with more inliers than those before it; on the held-out bird (a tenth of
    /// the matches inliers) taking either criterion gains 0.5/1.2/1.9 AUC@5/10/20 over the cost
    /// alone (README: The robust estimator).
    CostOrInliers(Score),
}

/// A pose hypothesis and its essential matrix `[t]x R`.
#[derive(Debug, Clone, Copy)]
struct Model {
    pose: Pose,
    e: Matrix3<f64>,
}

impl Model {
    fn new(pose: Pose) -> Self {
        Self {
            e: essential_from_pose(&pose.r, &pose.t),
            pose,
        }
    }
}

/// The least depth (in units of the baseline) of a point counted as in front of a camera.
const MIN_DEPTH: f64 = 0.01;

/// The correspondences `[x1, y1, x2, y2]` in a random order (so that any prefix is a random
/// subset, which the bail-out test relies on).
struct Data {
    p: Vec<[f64; 4]>,
    /// `order[k]` = input index of `p[k]`.
    order: Vec<usize>,
    thr2: f64,
    /// Each point's weight in the local optimisation and final refinement.
    w: Vec<f64>,
}

fn split(q: &[f64; 4]) -> ([f64; 2], [f64; 2]) {
    ([q[0], q[1]], [q[2], q[3]])
}

impl Data {
    /// Whether point `q` is within `thr2` (squared Sampson distance) of the model and in front
    /// of both cameras; its squared distance if so.
    #[inline(always)]
    fn inlier_distance(&self, m: &Model, q: &[f64; 4], thr2: f64) -> Option<f64> {
        let (a, b) = split(q);
        let (r, den) = sampson_residual(&m.e, a, b);
        let r2 = r * r;
        // Compared without dividing, so outliers cost no division.
        if !(r2 <= thr2 * den && den > 0.0) {
            return None;
        }
        in_front(&m.pose, a, b, MIN_DEPTH).then(|| r2 / den)
    }

    /// Full MSAC score if the model clears `bar`, `None` as soon as it cannot (the cost and
    /// inlier bounds, or the bail-out test on the inlier rate of a prefix, 3σ below the bar's
    /// rate).
    fn score(&self, m: &Model, bar: Bar) -> Option<Score> {
        let thr2 = self.thr2;
        let n = self.p.len();
        let (bound, most, rate) = match bar {
            Bar::None => (f64::INFINITY, None, 0.0),
            Bar::Cost(b) => (b.cost, None, b.inliers as f64 / n as f64),
            Bar::CostOrInliers(b) => (b.cost, Some(b.inliers), b.inliers as f64 / n as f64),
        };
        let clears = |cost: f64, inl: usize| cost < bound || most.is_some_and(|b| inl > b);
        let mut cost = 0.0;
        let mut inl = 0usize;
        let mut checkpoint = 32;
        for (k, q) in self.p.iter().enumerate() {
            match self.inlier_distance(m, q, thr2) {
                Some(d2) => {
                    cost += d2;
                    inl += 1;
                }
                None => cost += thr2,
            }
            if k + 1 == checkpoint {
                checkpoint *= 2;
                // The cost only grows; the inliers reach at most those so far plus the rest.
                if !clears(cost, inl + n - k - 1) {
                    return None;
                }
                let m = (k + 1) as f64;
                let expected = m * rate;
                if (inl as f64) < expected - 3.0 * (expected * (1.0 - rate)).sqrt() - 1.0 {
                    return None;
                }
            }
        }
        clears(cost, inl).then_some(Score { cost, inliers: inl })
    }

    /// The points within `thr2` of the model and in front of both cameras, with their weights.
    fn inliers(&self, m: &Model, thr2: f64) -> (Vec<[f64; 4]>, Vec<f64>) {
        self.p
            .iter()
            .zip(&self.w)
            .filter(|(q, _)| self.inlier_distance(m, q, thr2).is_some())
            .map(|(q, w)| (*q, *w))
            .unzip()
    }

    /// Local optimisation: 25 LM steps with the loss truncated at the threshold, from the points
    /// within √5 × threshold; `None` with six or fewer of them.
    fn local_optimize(&self, m: &Model) -> Option<Model> {
        let (pts, w) = self.inliers(m, 5.0 * self.thr2);
        let loss = Loss::Truncated(self.thr2.sqrt());
        (pts.len() > 5).then(|| Model::new(refine_pose(&m.pose, &pts, &w, loss, 25)))
    }
}

/// The poses of the decompositions of `e` that put the sample point `(x1, x2)` in front of both
/// cameras. One point, not the whole sample: where few matches are inliers nearly every sample
/// holds an outlier, and an outlier that lies behind the cameras under every decomposition would
/// drop the sample's model, which local optimisation may still carry to the truth (held-out bird,
/// seeds 0-1: AUC@5/10/20 10.3/25.4/44.3 against 9.3/22.9/41.1 at 4 px, README).
fn sample_poses(e: &Matrix3<f64>, x1: [f64; 2], x2: [f64; 2], out: &mut Vec<Model>) {
    for (r, t) in decompose_essential(e) {
        let pose = Pose { r, t };
        if in_front(&pose, x1, x2, 0.0) {
            out.push(Model::new(pose));
        }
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

/// Where minimal samples come from.
enum Sampler {
    /// Five points uniformly at random.
    Uniform,
    /// PROSAC over the points ranked by weight; `rank[r]` = position in [`Data::p`] of the
    /// `r`-th heaviest point.
    Prosac { sampler: Prosac, rank: Vec<usize> },
}

impl Sampler {
    /// The positions in [`Data::p`] of the next minimal sample of the `n` points.
    fn draw(&mut self, rng: &mut ChaCha8Rng, n: usize, out: &mut Vec<usize>) {
        match self {
            Sampler::Uniform => {
                out.clear();
                out.extend(rand::seq::index::sample(rng, n, 5));
            }
            Sampler::Prosac { sampler, rank } => {
                sampler.draw(rng, out);
                for r in out.iter_mut() {
                    *r = rank[*r];
                }
            }
        }
    }
}

/// Robustly estimates the relative pose of calibrated correspondences (LO-MSAC + 5-point, see
/// the module docs).
pub fn estimate_essential(
    pts1: &[[f64; 2]],
    pts2: &[[f64; 2]],
    params: &RansacParams,
) -> Result<EssentialEstimate, GeometryError> {
    estimate(pts1, pts2, None, params)
}

/// [`estimate_essential`] guided by a weight per correspondence (a network's solver weights):
/// minimal samples are drawn by PROSAC from the highest weights first, the pool growing to all
/// points by `params.max_iterations` samples, and the local optimisation and final refinement
/// weigh each residual by its weight relative to the largest, at least [`WEIGHT_FLOOR`].
/// Scoring and stopping are [`estimate_essential`]'s. On the held-out bird, a model's kept
/// matches at 3 px, seeds 0-7, AUC@5/10/20: 30.2/52.6/72.0 against 25.7/47.5/67.5 unguided;
/// the weighted optimisation alone 29.6/51.1/70.7 (README: The robust estimator).
pub fn estimate_essential_weighted(
    pts1: &[[f64; 2]],
    pts2: &[[f64; 2]],
    weights: &[f64],
    params: &RansacParams,
) -> Result<EssentialEstimate, GeometryError> {
    estimate(pts1, pts2, Some(weights), params)
}

/// The least relative weight of a point in [`estimate_essential_weighted`]'s optimisation, so
/// that a match the network gave no weight still counts when it fits (bird, seeds 0-7, AUC@5:
/// floor 0 29.6, 0.01 30.5, 0.05 30.2, 0.1 29.2).
pub const WEIGHT_FLOOR: f64 = 0.05;

fn estimate(
    pts1: &[[f64; 2]],
    pts2: &[[f64; 2]],
    weights: Option<&[f64]>,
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
    if let Some(w) = weights {
        if w.len() != n {
            return Err(GeometryError::LengthMismatch {
                what: "weights",
                got: w.len(),
                expected: n,
            });
        }
        if let Some((index, &value)) = w
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(GeometryError::InvalidWeight { index, value });
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let mut sampler = match weights {
        None => Sampler::Uniform,
        Some(w) => {
            // Positions in the shuffled order, sorted stably: equal weights in random order.
            let mut rank: Vec<usize> = (0..n).collect();
            rank.sort_by(|&a, &b| w[order[b]].total_cmp(&w[order[a]]));
            Sampler::Prosac {
                sampler: Prosac::new(5, n, params.max_iterations.max(1)),
                rank,
            }
        }
    };
    let data = Data {
        p: order
            .iter()
            .map(|&i| [pts1[i][0], pts1[i][1], pts2[i][0], pts2[i][1]])
            .collect(),
        w: match weights {
            None => vec![1.0; n],
            Some(w) => {
                let most = w.iter().copied().fold(f64::MIN_POSITIVE, f64::max);
                order.iter().map(|&i| w[i] / most + WEIGHT_FLOOR).collect()
            }
        },
        order,
        thr2: params.threshold * params.threshold,
    };
    let lo = params.local_optimization;

    let mut best: Option<(Model, Score)> = None;
    // The lowest cost and the most inliers of the minimal models so far: a minimal model that
    // beats either is worth optimising.
    let mut best_minimal: Option<Score> = None;
    let mut limit = params.max_iterations as f64;
    let mut iterations = 0;
    let (mut s1, mut s2, mut models) = (Vec::with_capacity(5), Vec::with_capacity(5), Vec::new());
    let mut sample = Vec::with_capacity(5);
    while (iterations as f64) < limit && iterations < params.max_iterations {
        iterations += 1;
        s1.clear();
        s2.clear();
        sampler.draw(&mut rng, n, &mut sample);
        for &k in &sample {
            let (a, b) = split(&data.p[k]);
            s1.push(a);
            s2.push(b);
        }
        models.clear();
        for e in essential_five_point(&s1, &s2) {
            sample_poses(&e, s1[0], s2[0], &mut models);
        }
        let mut candidate = None;
        for m in &models {
            if let Some(s) = data.score(m, best_minimal.map_or(Bar::None, Bar::CostOrInliers)) {
                best_minimal = Some(best_minimal.map_or(s, |b| Score {
                    cost: b.cost.min(s.cost),
                    inliers: b.inliers.max(s.inliers),
                }));
                candidate = Some((*m, s));
            }
        }
        let Some((m, s)) = candidate else {
            continue;
        };
        if best.is_none_or(|b| s.cost < b.1.cost) {
            best = Some((m, s));
        }
        if lo
            && let Some(o) = data.local_optimize(&m)
            && let Some(so) = data.score(&o, best.map_or(Bar::None, |b| Bar::Cost(b.1)))
        {
            best = Some((o, so));
        }
        let s = best.expect("a model was considered").1;
        limit = iterations_needed(params.confidence, s.inliers as f64 / n as f64, 5);
    }
    let (mut m, s) = best.ok_or(GeometryError::NoModel)?;
    if lo {
        if let Some(o) = data.local_optimize(&m)
            && data.score(&o, Bar::Cost(s)).is_some()
        {
            m = o;
        }
        let (pts, w) = data.inliers(&m, data.thr2);
        if pts.len() > 5 {
            let floor = 1e-3 * data.thr2.sqrt();
            m = Model::new(refine_pose_adaptive(&m.pose, &pts, &w, floor));
        }
    }
    let mut inliers = vec![false; n];
    for (k, q) in data.p.iter().enumerate() {
        inliers[data.order[k]] = data.inlier_distance(&m, q, data.thr2).is_some();
    }
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    Ok(EssentialEstimate {
        e: m.e / m.e.norm(),
        pose: m.pose,
        inliers,
        num_inliers,
        iterations,
    })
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    /// Points of a scene seen from the identity and from `pose`, every fourth one's match
    /// replaced by a random point (spread over the order, as the bail-out test expects).
    fn data(pose: &Pose, n: usize) -> Data {
        let mut state = 7u64;
        let mut uniform = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let p = (0..n)
            .map(|k| {
                let x = Vector3::new(uniform(), uniform(), 4.0 + uniform());
                let y = pose.r * x + pose.t;
                let second = if k % 4 == 0 {
                    [uniform(), uniform()]
                } else {
                    [y.x / y.z, y.y / y.z]
                };
                [x.x / x.z, x.y / x.z, second[0], second[1]]
            })
            .collect();
        Data {
            p,
            order: (0..n).collect(),
            thr2: 1e-6,
            w: vec![1.0; n],
        }
    }

    /// A sample whose outlier lies behind the cameras under the true pose still yields the true
    /// pose: the decompositions are chosen by the first point alone.
    #[test]
    fn a_sample_with_a_point_behind_the_cameras_keeps_its_true_pose() {
        let truth = Pose {
            r: *Rotation3::from_euler_angles(0.03, 0.2, -0.05).matrix(),
            t: Vector3::new(-0.9, 0.2, 0.1).normalize(),
        };
        let project = |x: Vector3<f64>| {
            let y = truth.r * x + truth.t;
            ([x.x / x.z, x.y / x.z], [y.x / y.z, y.y / y.z])
        };
        let (mut s1, mut s2): (Vec<_>, Vec<_>) = [
            Vector3::new(0.1, 0.2, 4.0),
            Vector3::new(-0.3, 0.1, 5.0),
            Vector3::new(0.2, -0.4, 3.5),
            Vector3::new(-0.1, -0.2, 4.5),
        ]
        .into_iter()
        .map(project)
        .unzip();
        // An outlier consistent with the epipolar geometry but behind both cameras.
        let (a, b) = project(Vector3::new(0.3, 0.1, -4.0));
        s1.push(a);
        s2.push(b);
        assert!(!in_front(&truth, s1[4], s2[4], 0.0));
        let mut models = Vec::new();
        sample_poses(&Model::new(truth).e, s1[0], s2[0], &mut models);
        assert!(
            models
                .iter()
                .any(|m| (m.pose.r - truth.r).norm() < 1e-9 && (m.pose.t - truth.t).norm() < 1e-9),
            "{models:?}"
        );
    }

    /// A model with more inliers than the bar but a higher cost clears the bar for local
    /// optimisation and not the one for replacing the best model; one with neither clears none.
    #[test]
    fn a_model_with_more_inliers_is_optimised_though_it_costs_more() {
        let pose = Pose {
            r: *Rotation3::from_euler_angles(0.02, -0.05, 0.01).matrix(),
            t: Vector3::new(1.0, 0.1, 0.0).normalize(),
        };
        let d = data(&pose, 200);
        let s = d.score(&Model::new(pose), Bar::None).expect("no bar");
        assert_eq!(s.inliers, 150);
        let fewer_but_cheaper = Score {
            cost: s.cost - 1e-9,
            inliers: s.inliers - 1,
        };
        assert!(
            d.score(&Model::new(pose), Bar::Cost(fewer_but_cheaper))
                .is_none()
        );
        let beaten = d.score(&Model::new(pose), Bar::CostOrInliers(fewer_but_cheaper));
        assert_eq!(beaten.map(|b| b.inliers), Some(150));
        let better_on_both = Score {
            cost: s.cost - 1e-9,
            inliers: s.inliers,
        };
        assert!(
            d.score(&Model::new(pose), Bar::CostOrInliers(better_on_both))
                .is_none()
        );
    }
}
