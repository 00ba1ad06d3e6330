//! The experiment schema. Defaults are the paper's settings (spec §2, §5, §10), so an empty
//! file describes the paper's model and schedule.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// One experiment: everything a run reads. `config.resolved.toml` is this, serialised.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Experiment {
    pub run: RunConfig,
    pub data: DataConfig,
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub eval: EvalConfig,
    pub dist: DistConfig,
    /// Present only in sweep files; a sweep member's own config has none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sweep: Option<SweepConfig>,
}

/// Where a run lives and what it runs on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Human name; also the default directory `runs/<name>`.
    pub name: String,
    /// Run directory (checkpoints, logs, `config.resolved.toml`). Left empty in a file it is
    /// resolved to `runs/<name>` at load time. Relative paths are relative to the current
    /// directory of the process, not to the experiment file.
    #[serde(default)]
    pub dir: PathBuf,
    /// `"cpu"`, `"cuda"` (= `"cuda:0"`) or `"cuda:<i>"`; see [`crate::DeviceSpec`].
    pub device: String,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            name: "corrmoe".into(),
            dir: PathBuf::from("runs/corrmoe"),
            device: "cuda".into(),
        }
    }
}

/// Where training/evaluation samples come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DataSource {
    /// OANet-style HDF5 dumps (spec §7).
    #[default]
    Dump,
    /// Generated two-view problems; needs no files (quickstart, tests).
    Synthetic,
}

/// Data files and sampling. Paths are relative to the current directory of the process (as
/// with PyTorch scripts), not to the experiment file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    pub source: DataSource,
    /// Training dump; required by training when `source = "dump"` (checked by
    /// [`DataConfig::dump_path`], not at load time, so evaluation configs need not name it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test: Option<PathBuf>,
    /// Correspondences per training sample (the collate may reduce it to the batch minimum).
    pub n: usize,
    pub synthetic: SyntheticConfig,
    /// Batches prepared ahead of the training step.
    pub prefetch: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            source: DataSource::Dump,
            train: None,
            val: None,
            test: None,
            n: 2000,
            synthetic: SyntheticConfig::default(),
            prefetch: 4,
        }
    }
}

/// The synthetic generator (used when `data.source = "synthetic"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyntheticConfig {
    pub train_pairs: usize,
    pub val_pairs: usize,
    /// Fraction of correspondences that are outliers: `0.55`, or `[0.5, 0.9]` for a fraction
    /// each pair draws uniformly from that range.
    pub outlier_ratio: OutlierRatio,
    /// Focal length over image width `[lo, hi]`, drawn per camera: 0.55-1.2 are normal lenses,
    /// 2.4 the telephoto view of the Middlebury temple.
    pub focal_ratio: [f64; 2],
    /// Gaussian noise on inlier image coordinates, in pixels.
    pub noise_px: f64,
    pub seed: u64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        SyntheticConfig {
            train_pairs: 2000,
            val_pairs: 100,
            outlier_ratio: OutlierRatio::Fixed(0.55),
            focal_ratio: [0.55, 1.2],
            noise_px: 1.0,
            seed: 1234,
        }
    }
}

/// `data.synthetic.outlier_ratio`: one fraction for every pair, or a `[lo, hi]` range.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(
    untagged,
    expecting = "a fraction such as 0.55 or a range such as [0.5, 0.9]"
)]
pub enum OutlierRatio {
    Fixed(f64),
    Range([f64; 2]),
}

impl OutlierRatio {
    /// `[lo, hi]`; a fixed fraction is the range of one value.
    pub fn bounds(self) -> [f64; 2] {
        match self {
            OutlierRatio::Fixed(r) => [r, r],
            OutlierRatio::Range(r) => r,
        }
    }
}

/// Router weighting in the MoE layer (spec §2.8).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Gate {
    /// The paper's masked softmax: weight 1 for the top-1 expert; the router gets no gradient.
    #[default]
    Paper,
    /// `softmax(z)[e*]` over all experts, which trains the router.
    Switch,
}

/// How tokens reach their experts: the same outputs either way, a speed choice (so a resume
/// may change it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Dispatch {
    /// Sparse on the CPU, dense on a GPU (cubecl): a GPU step must keep its shapes to run
    /// compiled and tuned kernels, and a CPU step pays for every FLOP.
    #[default]
    Auto,
    /// Each expert runs on the tokens routed to it only: top_k/E of the expert FLOPs, at the
    /// cost of reading the routing back to the host once per layer and of matrix products
    /// sized by each step's token counts.
    Sparse,
    /// Every expert runs on every token and the gate weights select: E/top_k times the expert
    /// FLOPs, no readback, the same shapes every step.
    Dense,
}

/// How the weighted eight-point solver (spec §3) conditions its least-squares problem. The
/// weights are the network's either way; the solver turns them into E-hat (and so `y_hat`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum EightPoint {
    /// The peers' solver on the normalised camera coordinates as they are (spec §3.1).
    #[default]
    Plain,
    /// Hartley's normalisation first: each view's points moved to their centroid and scaled to a
    /// mean distance of sqrt(2), E solved there and mapped back. The plain problem's algebraic
    /// residuals scale with the coordinates (the constant column is 1, the products are far
    /// smaller), so the noise of the weighted points moves E more than it should.
    Hartley,
}

/// What happens to the eight-point's E-hat at inference (evaluation, `prune`, `match`); training
/// always differentiates the eight-point itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Refine {
    /// E-hat is the eight-point's (spec §3).
    #[default]
    None,
    /// Levenberg–Marquardt from the eight-point's E on the Sampson residuals of the kept points,
    /// each weighted by the solver's weight, with a Cauchy loss: the algebraic fit's minimum is
    /// not the geometric one, and a small weight on a far point still pulls a linear fit.
    Sampson,
}

/// Network knobs (spec §2). A resume refuses any change here (see [`crate::model_diff`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Point-feature channels C.
    pub channels: usize,
    /// DiffPool clusters M.
    pub clusters: usize,
    /// kNN neighbours per stage, `[stage 1, stage 2]`.
    pub k: Vec<usize>,
    /// Bi-Fusion MoE layers L per stage.
    pub stack_depth: usize,
    /// Experts E per MoE layer.
    pub experts: usize,
    /// Experts used per token.
    pub top_k: usize,
    /// Bi-Fusion token width D (paper: 2C).
    pub width: usize,
    /// FlowAttention heads H (must divide `width`).
    pub heads: usize,
    pub gate: Gate,
    pub dispatch: Dispatch,
    /// OA filters in the implicit branch.
    pub oa_filters: usize,
    /// ResBlocks after the stem's first conv (0 = a literal single perceptron layer).
    pub stem_resblocks: usize,
    /// Expert FFN expansion (D -> mult*D -> D).
    pub expert_mult: usize,
    /// Router hidden width is `width / router_div`.
    pub router_div: usize,
    /// Fraction of correspondences kept by each pruning stage.
    pub prune_ratio: f64,
    /// FlowAttention epsilon.
    pub flow_eps: f64,
    pub eight_point: EightPoint,
    pub refine: Refine,
    /// LayerNorm epsilon.
    pub ln_eps: f64,
    pub pmix: PmixConfig,
}

/// Points kept by one pruning step of `n` points at `prune_ratio` (`floor(n * ratio)`, as the
/// peers).
pub fn kept(n: usize, prune_ratio: f64) -> usize {
    (n as f64 * prune_ratio) as usize
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            channels: 128,
            clusters: 250,
            k: vec![9, 6],
            stack_depth: 4,
            experts: 3,
            top_k: 1,
            width: 256,
            heads: 4,
            gate: Gate::Paper,
            dispatch: Dispatch::Auto,
            oa_filters: 2,
            stem_resblocks: 4,
            expert_mult: 2,
            router_div: 4,
            prune_ratio: 0.5,
            flow_eps: 1e-6,
            eight_point: EightPoint::Plain,
            refine: Refine::None,
            ln_eps: 1e-5,
            pmix: PmixConfig::default(),
        }
    }
}

/// Progressive MixStyle (spec §2.6): probability grows linearly from `p_start` to `p_end`
/// over the epochs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PmixConfig {
    /// Beta(alpha, alpha) mixing weights.
    pub alpha: f64,
    pub p_start: f64,
    pub p_end: f64,
    /// Added to the variance before the square root.
    pub eps: f64,
}

impl Default for PmixConfig {
    fn default() -> Self {
        PmixConfig {
            alpha: 0.1,
            p_start: 0.2,
            p_end: 0.5,
            eps: 1e-6,
        }
    }
}

/// The validation metric that selects the best checkpoint (spec §6): pose AUC or OANet mAP of the
/// direct path at 5/10/20 degrees, or F.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SelectMetric {
    Auc5,
    Auc10,
    Auc20,
    Map5,
    Map10,
    Map20,
    F1,
}

impl std::fmt::Display for SelectMetric {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SelectMetric::Auc5 => "auc5",
            SelectMetric::Auc10 => "auc10",
            SelectMetric::Auc20 => "auc20",
            SelectMetric::Map5 => "map5",
            SelectMetric::Map10 => "map10",
            SelectMetric::Map20 => "map20",
            SelectMetric::F1 => "f1",
        })
    }
}

/// Optimisation and bookkeeping (spec §5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub iterations: u64,
    /// Global batch, split evenly over the workers.
    pub batch_size: usize,
    pub lr: f64,
    /// `lr * lr_decay^floor(step / lr_decay_every)`.
    pub lr_decay: f64,
    pub lr_decay_every: u64,
    /// PyTorch's Adam epsilon (burn defaults to 1e-5).
    pub adam_eps: f64,
    /// Weight tau of the essential loss.
    pub ess_weight: f64,
    /// Step from which the essential loss is added.
    pub ess_start: u64,
    /// Clamp of the per-point essential loss.
    pub ess_margin: f64,
    /// Weight of the experts' load-balancing term (Switch Transformer's, which uses 0.01 with
    /// `model.gate = "switch"`); 0, the paper's recipe, leaves it out.
    pub balance_weight: f64,
    /// A correspondence is an inlier iff its GT symmetric epipolar distance is below this.
    pub label_threshold: f64,
    pub checkpoint_every: u64,
    /// Periodic checkpoints kept (the best one is kept besides).
    pub keep_last: usize,
    pub val_every: u64,
    pub select_metric: SelectMetric,
    /// Stop at this step while keeping the schedules of `iterations` (short or split runs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stop_after: Option<u64>,
    pub seed: u64,
    pub log_every: u64,
    /// Switch off randomness that depends on batch composition (e.g. PMix), so results do not
    /// depend on how the batch is split over workers.
    pub deterministic: bool,
    /// Start from a trained model's weights (a `.safetensors` export, a checkpoint, or a run
    /// directory's latest checkpoint) instead of random ones: fine-tuning. Its model section must
    /// equal this one; the schedules and Adam start afresh. A resume ignores it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init: Option<std::path::PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            iterations: 500_000,
            batch_size: 32,
            lr: 1e-3,
            lr_decay: 0.9,
            lr_decay_every: 20_000,
            adam_eps: 1e-8,
            ess_weight: 0.5,
            ess_start: 20_000,
            ess_margin: 0.1,
            balance_weight: 0.0,
            label_threshold: corrmoe_geometry::INLIER_THRESHOLD,
            checkpoint_every: 10_000,
            keep_last: 3,
            val_every: 10_000,
            select_metric: SelectMetric::Auc5,
            stop_after: None,
            seed: 0,
            log_every: 100,
            deterministic: false,
            init: None,
        }
    }
}

/// RANSAC's default threshold in pixels, chosen on the held-out bird scene (README: "The robust
/// estimator").
pub const RANSAC_THRESHOLD_PX: f64 = 3.0;

/// Pose and inlier evaluation (spec §6, §10 #27-28).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Predicted-inlier threshold on the episym distance under E-hat for pose recovery.
    pub pose_threshold: f64,
    /// Predicted-inlier threshold for precision/recall/F.
    pub inlier_threshold: f64,
    /// How RANSAC's inlier threshold is given: `pixels` (`ransac_threshold_px`, turned into
    /// normalised coordinates with each pair's intrinsics, which the data must then carry) or
    /// `normalised` (`ransac_threshold`, the OANet/CLNet protocol, for comparisons with papers).
    pub ransac_protocol: RansacProtocol,
    /// RANSAC's Sampson-distance threshold in pixels (protocol `pixels`).
    pub ransac_threshold_px: f64,
    /// RANSAC's Sampson-distance threshold in normalised coordinates (protocol `normalised`).
    pub ransac_threshold: f64,
    pub ransac_confidence: f64,
    pub ransac_max_iters: usize,
    /// Whether a model's RANSAC path is guided by the network's weights (PROSAC in their order,
    /// the local optimisation weighted by them); `false` samples the kept matches uniformly and
    /// optimises them unweighted, as the OANet/CLNet evaluations run OpenCV's RANSAC on them.
    pub ransac_guided: bool,
}

/// The unit of RANSAC's inlier threshold ([`EvalConfig::ransac_protocol`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RansacProtocol {
    /// `ransac_threshold_px` pixels, converted per pair with its intrinsics.
    Pixels,
    /// `ransac_threshold` in normalised coordinates (1e-3 in the OANet/CLNet evaluations).
    Normalised,
}

/// The name the configuration uses.
impl std::fmt::Display for RansacProtocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RansacProtocol::Pixels => "pixels",
            RansacProtocol::Normalised => "normalised",
        })
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        // The robust estimator's own defaults (OpenCV's findEssentialMat as CLNet calls it).
        let ransac = corrmoe_geometry::RansacParams::default();
        EvalConfig {
            pose_threshold: 3e-5,
            inlier_threshold: corrmoe_geometry::INLIER_THRESHOLD,
            ransac_protocol: RansacProtocol::Pixels,
            ransac_threshold_px: RANSAC_THRESHOLD_PX,
            ransac_threshold: ransac.threshold,
            ransac_confidence: ransac.confidence,
            ransac_max_iters: ransac.max_iterations,
            ransac_guided: true,
        }
    }
}

/// Worker processes and collectives.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistConfig {
    /// Workers on this node; absent = one per visible GPU (1 on CPU).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nproc_per_node: Option<usize>,
    /// Restarts of the whole worker group from the last checkpoint.
    pub max_restarts: u32,
    pub rendezvous_timeout_s: u64,
    pub collective_timeout_s: u64,
    /// Gradient all-reduce bucket size, MiB.
    pub bucket_mb: usize,
    /// Compare parameter checksums across workers every this many steps (0 = off).
    pub check_params_every: u64,
}

impl Default for DistConfig {
    fn default() -> Self {
        DistConfig {
            nproc_per_node: None,
            max_restarts: 3,
            rendezvous_timeout_s: 300,
            collective_timeout_s: 600,
            bucket_mb: 25,
            check_params_every: 0,
        }
    }
}

/// A family of runs derived from one file (see [`SweepConfig::expand`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SweepConfig {
    /// Dotted key -> values; every combination is a member.
    pub grid: BTreeMap<String, Vec<toml::Value>>,
    /// Dotted key -> values; the lists (all one length) advance together, crossed with `grid`.
    pub zip: BTreeMap<String, Vec<toml::Value>>,
    /// Repetitions: each member runs once per seed (sets `train.seed`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seeds: Option<Vec<u64>>,
    /// GPUs given to each member run.
    pub gpus_per_run: usize,
}

impl Default for SweepConfig {
    fn default() -> Self {
        SweepConfig {
            grid: BTreeMap::new(),
            zip: BTreeMap::new(),
            seeds: None,
            gpus_per_run: 1,
        }
    }
}
