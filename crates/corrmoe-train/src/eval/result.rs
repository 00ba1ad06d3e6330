//! The result's schema: per-path metrics, per-pair poses and outcomes, the whole evaluation.

use std::path::Path;

use corrmoe_config::EvalConfig;
use corrmoe_geometry::{MetricsSummary, SceneSummary};
use serde::{Deserialize, Serialize};

/// Metrics of one pose path: the overall numbers (keys `pairs`, `auc`, `map`, `precision`,
/// `recall`, `f1`, `f1_mean`; percent) and the per-scene table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathMetrics {
    #[serde(flatten)]
    pub overall: MetricsSummary,
    /// Scenes in first-seen order; empty when the data names none.
    pub scenes: Vec<SceneSummary>,
}

/// Rotation and translation-direction error of one pair in degrees; `∞` = failure. Written
/// to JSON as `null` for failures (JSON has no infinity) and read back as `∞`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairPose {
    #[serde(with = "inf_as_null")]
    pub rotation_deg: f64,
    #[serde(with = "inf_as_null")]
    pub translation_deg: f64,
}

impl PairPose {
    pub(super) const FAILURE: Self = Self {
        rotation_deg: f64::INFINITY,
        translation_deg: f64::INFINITY,
    };

    /// `max(e_R, e_t)`, the number AUC / mAP are computed from.
    pub fn max(&self) -> f64 {
        if self.rotation_deg.is_nan() || self.translation_deg.is_nan() {
            f64::INFINITY
        } else {
            self.rotation_deg.max(self.translation_deg)
        }
    }
}

/// One pair's outcome, kept so per-pair results can be inspected or re-scored elsewhere
/// (e.g. against OpenCV on the same `Ê`, spec §6.3 [CHOICE]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairResult {
    /// Position in the evaluation pass (= index in the dump).
    pub index: usize,
    pub scene: Option<String>,
    pub name: Option<String>,
    /// Correspondences N.
    pub n: usize,
    /// `|ŷ < pose_threshold|`: the points both pose paths start from.
    pub pose_mask: usize,
    pub direct: PairPose,
    pub ransac: Option<PairPose>,
    pub precision: f64,
    pub recall: f64,
}

/// The result users get (`corrmoe-launch eval` prints [`Evaluation::to_table`] and writes
/// [`Evaluation::write_json`]). Top-level keys: `method`, `data`, then the direct path's
/// metrics (`pairs`, `auc`, `map`, `precision`, `recall`, `f1`, `f1_mean`, `scenes`), `ransac`
/// (the same block for the RANSAC path, `null` when not run), `thresholds_deg`, `eval` (the
/// settings used), `per_pair` and, under several seeds, `seed_runs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// What was evaluated (a checkpoint, `"ransac-baseline"`, …); set with [`Self::labelled`].
    pub method: String,
    /// The data file evaluated on; set with [`Self::labelled`].
    pub data: String,
    /// How the direct path's Ê was made (the network's solver, the baseline's estimator); set
    /// with [`Self::estimated_by`].
    #[serde(default)]
    pub direct_estimator: String,
    /// Direct pose path (the headline numbers).
    #[serde(flatten)]
    pub direct: PathMetrics,
    /// RANSAC pose path.
    pub ransac: Option<PathMetrics>,
    /// AUC / mAP thresholds in degrees.
    pub thresholds_deg: [f64; 3],
    /// The thresholds and RANSAC settings the numbers were computed with.
    pub eval: EvalConfig,
    pub per_pair: Vec<PairResult>,
    /// The seeded path's AUC under each of several seeds (`eval --seeds`); absent for one seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed_runs: Option<SeedRuns>,
}

/// The AUC of the path a seed drives, under several seeds of the robust estimator: its numbers
/// move from seed to seed by more than methods differ, so comparisons take the mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedRuns {
    /// `"ransac"` for a model's RANSAC path; `"direct"` for the baseline, whose direct pose is
    /// the robust estimator.
    pub path: String,
    pub seeds: Vec<u64>,
    /// Overall AUC@5/10/20 under each seed, in the order of `seeds`.
    pub auc: Vec<[f64; 3]>,
    pub mean: [f64; 3],
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Evaluation {
    /// Names the method and the data (the pass itself does not know them).
    pub fn labelled(mut self, method: impl Into<String>, data: impl AsRef<Path>) -> Self {
        self.method = method.into();
        self.data = data.as_ref().display().to_string();
        self
    }

    /// The first of `runs`, the same evaluation under each of `seeds`, with their AUC on the
    /// path a seed drives (RANSAC where it ran, else the direct pose: the baseline's robust
    /// estimator) when there are several.
    pub fn over_seeds(seeds: Vec<u64>, runs: Vec<Evaluation>) -> Self {
        let auc: Vec<[f64; 3]> = runs
            .iter()
            .map(|r| r.ransac.as_ref().unwrap_or(&r.direct).overall.auc)
            .collect();
        let mut first = runs
            .into_iter()
            .next()
            .expect("an evaluation for each seed");
        if auc.len() < 2 {
            return first;
        }
        let fold = |f: fn(f64, f64) -> f64, init: f64| {
            std::array::from_fn(|k| auc.iter().map(|a| a[k]).fold(init, f))
        };
        let sum: [f64; 3] = fold(|a, b| a + b, 0.0);
        first.seed_runs = Some(SeedRuns {
            path: if first.ransac.is_some() {
                "ransac"
            } else {
                "direct"
            }
            .into(),
            seeds,
            mean: sum.map(|s| s / auc.len() as f64),
            min: fold(f64::min, f64::INFINITY),
            max: fold(f64::max, f64::NEG_INFINITY),
            auc,
        });
        first
    }

    /// Names how the direct path's Ê was made, for the table and the JSON (`direct_estimator`).
    pub fn estimated_by(mut self, estimator: impl Into<String>) -> Self {
        self.direct_estimator = estimator.into();
        self
    }
}

/// `f64` that is `null` in JSON when not finite (a failed pose), read back as `∞`.
mod inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}
