//! A training run's [`Session`]: the model, optimizer state, data and schedules it carries from
//! step to step. It starts (or resumes from the latest checkpoint), takes one step, and
//! snapshots its state for a checkpoint; the components of the loop read it through accessors.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use burn::module::Module;
use burn::prelude::*;
use corrmoe_config::{DataSource, Experiment, Split, model_diff};
use corrmoe_data::{Loader, LoaderConfig, LoaderState, Source, SyntheticParams, synthetic};
use corrmoe_dist::Collective;
use corrmoe_model::{CorrMoe, PmixNoise, PmixSampler, min_points};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{self, Checkpoints};
use crate::device::device;
use crate::digest::param_digest;
use crate::error::{Context, Result, TrainError, ensure};
use crate::export::load_trained;
use crate::schedule::{PmixSchedule, learning_rate};
use crate::state::{RngState, TrainerState, load_model};
use crate::step::{StepReport, TrainStep};

/// Whether a run continues from the latest checkpoint of its run directory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resume {
    /// A new run (refused where checkpoints exist: it would mix two runs).
    No,
    /// Continue if there is a checkpoint, else start (and say so): restarts before the first
    /// checkpoint, sweeps and torchrun's restarts rely on it.
    Latest,
    /// Continue, and fail if there is no checkpoint: for job chains, where a mistyped `run.dir`
    /// would otherwise start afresh.
    Must,
}

impl Resume {
    fn wanted(self) -> bool {
        self != Resume::No
    }
}

/// One random stream per rank (PMix draws), from `seed`.
fn rank_streams(seed: u64, world: usize) -> Vec<RngState> {
    (0..world)
        .map(|r| {
            RngState::of(&ChaCha8Rng::seed_from_u64(
                seed ^ (0x9e37_79b9 * (r as u64 + 1)),
            ))
        })
        .collect()
}

/// The data a split of this experiment reads.
fn source(exp: &Experiment, split: Split) -> Result<Option<Source>> {
    let min = min_points(&exp.model);
    match exp.data.source {
        DataSource::Dump => match exp.data.dump_path(split)? {
            Some(path) => match Source::dump(path, min) {
                Err(corrmoe_data::DataError::NotFound { file }) => {
                    Err(TrainError::Invalid(format!(
                        "{} (set by {}): no such file; make one from a COLMAP model or posed images \
                     with `corrmoe-launch dump`, or train on synthetic pairs (data.source = \"synthetic\")",
                        file.display(),
                        split.key()
                    )))
                }
                source => Ok(Some(source?)),
            },
            None => Ok(None),
        },
        DataSource::Synthetic => {
            let s = &exp.data.synthetic;
            let (pairs, seed) = match split {
                Split::Train => (s.train_pairs, s.seed),
                Split::Val => (s.val_pairs, s.seed.wrapping_add(1)),
                Split::Test => (s.val_pairs, s.seed.wrapping_add(2)),
            };
            let params = SyntheticParams {
                pairs,
                n: exp.data.n,
                outlier_ratio: s.outlier_ratio.bounds(),
                focal_ratio: s.focal_ratio,
                noise_px: s.noise_px,
                seed,
            };
            Ok(Some(Source::memory(synthetic::generate(&params)?, min)?))
        }
    }
}

/// A step as the loop saw it: the step's report and the schedules it ran under.
pub struct Stepped {
    pub report: StepReport,
    pub lr: f64,
    pub p_mix: f64,
    pub epoch: u64,
}

/// Everything a training run carries from step to step.
pub struct Session {
    exp: Experiment,
    rank: usize,
    world: usize,
    /// The worker's device (without autodiff).
    device: Device,
    model: CorrMoe,
    step: TrainStep,
    state: TrainerState,
    loader: Loader,
    /// This rank's PMix noise.
    rng: ChaCha8Rng,
    schedule: PmixSchedule,
    collective: Box<dyn Collective>,
    stop: Arc<AtomicBool>,
    /// `train.stop_after`, else `train.iterations`.
    stop_at: u64,
    /// The checkpoint this run resumed from.
    resumed_from: Option<PathBuf>,
}

impl Session {
    /// Builds the model and everything around it; with `resume`, from the latest checkpoint.
    /// `stop` is the stop request (signals) that the step reports to every rank.
    pub fn start(
        exp: &Experiment,
        resume: Resume,
        collective: Box<dyn Collective>,
        stop: Arc<AtomicBool>,
    ) -> Result<Self> {
        let (rank, world) = (collective.rank(), collective.world_size());
        let t = &exp.train;
        let resolved = exp.to_toml();
        prepare_run_dir(&exp.run.dir, &resolved, exp, resume.wanted(), rank)?;
        let device = device(&exp.run.device_spec()?)?;
        device.seed(t.seed);
        let resumed_from = resume
            .wanted()
            .then(|| Checkpoints::new(&exp.run.dir, 1).latest())
            .flatten();
        if resume.wanted() && resumed_from.is_none() {
            let dir = exp.run.dir.display();
            ensure!(
                resume != Resume::Must,
                "{dir}: --resume=must, but the run directory holds no checkpoint \
                 (checkpoints/ckpt-*.corrmoe): check run.dir"
            );
            if rank == 0 {
                tracing::info!(
                    "--resume: {dir} holds no checkpoint, so this starts a NEW run at iteration 0"
                );
            }
        }
        let mut model = match (&t.init, &resumed_from) {
            (Some(init), None) => initial_weights(init, exp, &device, rank)?,
            _ => CorrMoe::new(&exp.model, &device.clone().autodiff()),
        };
        if t.deterministic {
            model = model.sample_independent();
        }
        let mut state = TrainerState {
            iteration: 0,
            loader: LoaderState::default(),
            rng: rank_streams(t.seed, world),
            skipped_steps: 0,
            best: None,
            config: resolved,
        };
        let mut adam = None;
        if let Some(path) = &resumed_from {
            let ck = checkpoint::load::<TrainerState>(path)?;
            let saved = Experiment::from_toml_str(&ck.state.config).with_context(|| {
                format!("{}: configuration stored in the checkpoint", path.display())
            })?;
            same_model(&saved, exp, path)?;
            let section = ck.section("model").context("checkpoint has no model")?;
            model = load_model(model, section, path)?;
            adam = Some(match (ck.section("adam"), ck.section("optimizer")) {
                (Some(adam), _) => adam.to_vec(),
                (None, Some(_)) => {
                    return Err(TrainError::Invalid(format!(
                        "{}: holds burn's optimizer record, not corrmoe's Adam state, and cannot \
                         be resumed; start a new run",
                        path.display()
                    )));
                }
                (None, None) => {
                    return Err(TrainError::Invalid(format!(
                        "{}: checkpoint has no optimizer state",
                        path.display()
                    )));
                }
            });
            state = ck.state;
            if state.rng.len() != world {
                // The loader's position, Adam and the schedules are those of the global batch;
                // only the per-rank streams (PMix draws) belong to the old split: new ones, keyed
                // by the iteration, so that this continuation is itself reproducible.
                if rank == 0 {
                    tracing::info!(
                        "{} was written by {} workers and continues with {world}: the global \
                         batch ({}) and so the schedules continue exactly, but not bit-identically \
                         (the batch is split and PMix drawn differently)",
                        path.display(),
                        state.rng.len(),
                        t.batch_size
                    );
                }
                state.rng = rank_streams(t.seed ^ state.iteration.rotate_left(32), world);
            }
        }
        // After the model is loaded: the step's bucket layout names the model's parameters.
        let mut step = TrainStep::new(exp, &model, &device);
        if let (Some(bytes), Some(path)) = (adam, &resumed_from) {
            step.restore_optimizer(&bytes)
                .with_context(|| path.display().to_string())?;
        }
        let rng = state.rng[rank].restore()?;
        let train_source = source(exp, Split::Train)?.context("no training data")?;
        let train_pairs = train_source.len();
        let loader_cfg = LoaderConfig {
            batch_size: t.batch_size,
            max_points: exp.data.n,
            seed: t.seed,
            rank,
            world,
            prefetch: exp.data.prefetch,
            ..LoaderConfig::default()
        };
        let loader = Loader::new(train_source, loader_cfg, state.loader)?;
        let schedule = PmixSchedule::new(&exp.model, t, train_pairs);
        if rank == 0 {
            tracing::info!(
                "{} parameters, {train_pairs} training pairs, {} batches per epoch, PMix over {} epochs; run directory {}",
                model.parameter_count(),
                loader.batches_per_epoch(),
                schedule.total_epochs,
                exp.run.dir.display()
            );
        }
        Ok(Session {
            exp: exp.clone(),
            rank,
            world,
            device,
            model,
            step,
            state,
            loader,
            rng,
            schedule,
            collective,
            stop,
            stop_at: t.stop_after.map_or(t.iterations, |s| s.min(t.iterations)),
            resumed_from,
        })
    }

    pub fn exp(&self) -> &Experiment {
        &self.exp
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world(&self) -> usize {
        self.world
    }

    /// The worker's device (without autodiff).
    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn model(&self) -> &CorrMoe {
        &self.model
    }

    /// The state a checkpoint stores (the loader and RNG positions as of the last
    /// [`Session::snapshot`]).
    pub fn state(&self) -> &TrainerState {
        &self.state
    }

    /// `train.stop_after`, else `train.iterations`.
    pub fn stop_at(&self) -> u64 {
        self.stop_at
    }

    /// The checkpoint this run resumed from.
    pub fn resumed_from(&self) -> Option<&Path> {
        self.resumed_from.as_deref()
    }

    /// Time spent in the collective's all-reduces so far.
    pub fn allreduce_busy(&self) -> Duration {
        self.collective.busy()
    }

    pub fn collective_mut(&mut self) -> &mut dyn Collective {
        self.collective.as_mut()
    }

    /// The data `split` of this run's experiment reads.
    pub fn source(&self, split: Split) -> Result<Option<Source>> {
        source(&self.exp, split)
    }

    /// Whether something done every `every` iterations is due now: at its multiples and at the
    /// last iteration of the run (the logger, checkpointer and validator each ask).
    pub fn due(&self, every: u64) -> bool {
        let it = self.state.iteration;
        it % every == 0 || it == self.stop_at
    }

    /// One training step on the next batch, under the schedules of this iteration.
    pub fn step(&mut self) -> Result<Stepped> {
        let epoch = self.loader.state().epoch;
        let batch = self.loader.next().context("the data loader stopped")??;
        let p_mix = self.schedule.probability(epoch);
        let noise = if self.exp.train.deterministic {
            PmixNoise::off()
        } else {
            let alpha = self.exp.model.pmix.alpha;
            PmixSampler { p: p_mix, alpha }.sample(batch.b, &mut self.rng)
        };
        let lr = learning_rate(&self.exp.train, self.state.iteration);
        let model = self.model.clone();
        let (model, report) = self.step.run(
            model,
            &batch,
            &noise,
            self.state.iteration,
            lr,
            self.stop.load(Ordering::Relaxed),
            self.collective.as_mut(),
        )?;
        self.model = model;
        self.state.iteration += 1;
        if !report.applied {
            self.state.skipped_steps += 1;
        }
        Ok(Stepped {
            report,
            lr,
            p_mix,
            epoch,
        })
    }

    /// The trainer state with this rank's loader and RNG positions.
    pub fn snapshot(&mut self) {
        self.state.loader = self.loader.state();
        self.state.rng[self.rank] = RngState::of(&self.rng);
    }

    /// Every rank's RNG position reaches rank 0, which writes them all (every rank calls it).
    pub fn gather_rng_states(&mut self) -> Result<()> {
        if self.world == 1 {
            return Ok(());
        }
        let mine = serde_json::to_vec(&self.state.rng[self.rank])
            .context("serialising this rank's rng state")?;
        for r in 0..self.world {
            let bytes = if r == self.rank {
                mine.clone()
            } else {
                Vec::new()
            };
            let bytes = self.collective.broadcast_bytes(r, bytes)?;
            self.state.rng[r] = serde_json::from_slice(&bytes).context("rng state of a peer")?;
        }
        Ok(())
    }

    /// Records `metric` as the best validation so far, at this iteration.
    pub fn set_best(&mut self, metric: f64) {
        self.state.best = Some((metric, self.state.iteration));
    }

    /// The checkpoint sections: the model (running statistics included) and Adam's state.
    pub fn sections(&self) -> Result<Vec<(&'static str, Vec<u8>)>> {
        let model = self
            .model
            .valid()
            .into_record()
            .into_bytes()
            .context("serialising the model")?;
        Ok(vec![
            ("model", model.to_vec()),
            ("adam", self.step.optimizer_bytes()?),
        ])
    }
}

/// A resume or a start from `train.init` must build the network `saved` (read from `path`) was
/// trained with.
fn same_model(saved: &Experiment, exp: &Experiment, path: &Path) -> Result<()> {
    let diff = model_diff(&saved.model, &exp.model);
    ensure!(
        diff.is_empty(),
        "{}: holds another model than the experiment's; keys that differ: {}",
        path.display(),
        diff.join(", ")
    );
    Ok(())
}

/// The weights `train.init` names, for the experiment's network on `device` (with gradients).
fn initial_weights(path: &Path, exp: &Experiment, device: &Device, rank: usize) -> Result<CorrMoe> {
    let context = || format!("train.init = {:?}", path.display().to_string());
    let device = device.clone().autodiff();
    let trained = load_trained(path, false, &device).with_context(context)?;
    // The solver for E-hat has no parameters: a fine-tune may change it.
    let mut saved = trained.experiment.clone();
    saved.model.eight_point = exp.model.eight_point;
    saved.model.refine = exp.model.refine;
    same_model(&saved, exp, &trained.file).with_context(context)?;
    // the experiment's network (its expert dispatch, which the file need not share), those weights
    let model = CorrMoe::new(&exp.model, &device).load_record(trained.model.into_record());
    if rank == 0 {
        let iteration = trained
            .iteration
            .map_or(String::new(), |i| format!(", iteration {i}"));
        tracing::info!(
            "weights from {}{iteration} (param digest {})",
            trained.file.display(),
            param_digest(&model)
        );
    }
    Ok(model)
}

/// Create the run directory and write `config.resolved.toml` once; a resume with a different
/// model is refused by the caller, a fresh start in a directory holding checkpoints is refused
/// here (it would mix two runs).
fn prepare_run_dir(
    dir: &Path,
    resolved: &str,
    exp: &Experiment,
    resume: bool,
    rank: usize,
) -> Result<()> {
    let cfg_path = dir.join("config.resolved.toml");
    ensure!(
        resume || Checkpoints::new(dir, 1).latest().is_none(),
        "{}: holds checkpoints of an earlier run; pass --resume to continue it or choose another run.dir",
        dir.display()
    );
    if rank != 0 {
        return Ok(());
    }
    std::fs::create_dir_all(dir).map_err(TrainError::io("creating run directory", dir))?;
    if resume && cfg_path.is_file() {
        let text =
            std::fs::read_to_string(&cfg_path).map_err(TrainError::io("reading", &cfg_path))?;
        let saved =
            Experiment::from_toml_str(&text).with_context(|| format!("{}", cfg_path.display()))?;
        same_model(&saved, exp, &cfg_path)?;
        return Ok(());
    }
    corrmoe_data::write_atomic(&cfg_path, resolved.as_bytes())
        .map_err(TrainError::io("writing", &cfg_path))?;
    Ok(())
}
