//! The training loop: data, forward, loss, backward, gradient sync, Adam, schedules, logging,
//! validation and checkpoints. Every concern lives in a component; this file keeps the order.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use corrmoe_config::{DataSource, Experiment, Split, model_diff};
use corrmoe_data::{
    EvalPairs, Loader, LoaderConfig, LoaderState, Source, SyntheticParams, synthetic,
};
use corrmoe_dist::Collective;
use corrmoe_model::{CorrMoe, PmixNoise, PmixSampler};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Checkpoints};
use crate::device::{device, to_host};
use crate::eval::{Evaluation, evaluate};
use crate::inspect::param_digest;
use crate::predict::predict;
use crate::progress::{Progress, Step};
use crate::schedule::{PmixSchedule, learning_rate};
use crate::step::TrainStep;
use crate::tensorboard::Tensorboard;

/// What a checkpoint's header holds besides the model and optimizer records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainerState {
    /// Optimizer steps taken (skipped non-finite steps included).
    pub iteration: u64,
    /// Position of the next batch.
    pub loader: LoaderState,
    /// The PMix RNG of each rank: seed and word position.
    pub rng: Vec<RngState>,
    pub skipped_steps: u64,
    /// Best validation metric so far and its iteration.
    pub best: Option<(f64, u64)>,
    /// The resolved configuration (TOML) the run was started with.
    pub config: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub word_pos: String,
}

impl RngState {
    fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }
    fn restore(&self) -> anyhow::Result<ChaCha8Rng> {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_word_pos(
            self.word_pos
                .parse()
                .context("checkpoint rng word position")?,
        );
        Ok(rng)
    }
}

/// How a worker runs: resume or start, its collective, and the stop request (signals).
pub struct TrainOptions {
    pub resume: bool,
    pub collective: Box<dyn Collective>,
    pub stop: Arc<AtomicBool>,
}

#[derive(Debug)]
pub struct TrainOutcome {
    pub run_dir: PathBuf,
    /// This worker's rank (rank 0 reports).
    pub rank: usize,
    pub iteration: u64,
    /// Stopped before `train.iterations` (signal or `train.stop_after`) after a checkpoint.
    pub interrupted: bool,
    pub last_checkpoint: Option<PathBuf>,
}

/// Smallest per-pair match count the network can process (k neighbours in each stage, eight
/// points for the solver).
pub fn min_points(exp: &Experiment) -> usize {
    let m = &exp.model;
    let kept = |n: usize| (n as f64 * m.prune_ratio) as usize;
    (1..)
        .find(|&n| n >= m.k[0] && kept(n) >= m.k[1] && kept(kept(n)) >= 8)
        .expect("some n works")
}

/// The data a split of this experiment reads.
pub fn source(exp: &Experiment, split: Split) -> anyhow::Result<Option<Source>> {
    let min = min_points(exp);
    match exp.data.source {
        DataSource::Dump => match exp.data.dump_path(split)? {
            Some(path) => Ok(Some(Source::dump(path, min)?)),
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
                outlier_ratio: s.outlier_ratio,
                noise_px: s.noise_px,
                seed,
            };
            Ok(Some(Source::memory(synthetic::generate(&params)?, min)?))
        }
    }
}

/// Run (or resume) the training described by `exp`; returns after the last iteration or after a
/// requested stop, each with a checkpoint written.
pub fn train(exp: &Experiment, mut opts: TrainOptions) -> anyhow::Result<TrainOutcome> {
    let (rank, world) = (opts.collective.rank(), opts.collective.world_size());
    let run_dir = exp.run.dir.clone();
    let t = &exp.train;
    let checkpoints = Checkpoints::new(&run_dir, t.keep_last);
    let resolved = exp.to_toml();
    prepare_run_dir(&run_dir, &resolved, exp, opts.resume, rank)?;

    let plain = device(&exp.run.device_spec()?)?;
    plain.seed(t.seed);
    let dev = plain.clone().autodiff();
    let mut model = CorrMoe::new(&exp.model, &dev);
    if t.deterministic {
        model = model.sample_independent();
    }
    let mut state = TrainerState {
        iteration: 0,
        loader: LoaderState::default(),
        rng: (0..world)
            .map(|r| {
                RngState::of(&ChaCha8Rng::seed_from_u64(
                    t.seed ^ (0x9e37_79b9 * (r as u64 + 1)),
                ))
            })
            .collect(),
        skipped_steps: 0,
        best: None,
        config: resolved.clone(),
    };
    let resumed_from = if opts.resume {
        checkpoints.latest()
    } else {
        None
    };
    let mut optimizer = None;
    if let Some(path) = &resumed_from {
        let ck = checkpoint::load::<TrainerState>(path)?;
        let saved: Experiment = Experiment::from_toml_str(&ck.state.config).with_context(|| {
            format!("{}: configuration stored in the checkpoint", path.display())
        })?;
        let diff = model_diff(&saved.model, &exp.model);
        if !diff.is_empty() {
            bail!(
                "{}: cannot resume with a different model; changed keys: {}",
                path.display(),
                diff.join(", ")
            );
        }
        model = load_model(
            model,
            ck.section("model").context("checkpoint has no model")?,
            path,
        )?;
        let adam = match (ck.section("adam"), ck.section("optimizer")) {
            (Some(adam), _) => adam,
            (None, Some(_)) => bail!(
                "{}: holds burn's optimizer record (written by corrmoe before its own Adam), \
                 which cannot be resumed; start a new run",
                path.display()
            ),
            (None, None) => bail!("{}: checkpoint has no optimizer state", path.display()),
        };
        optimizer = Some((adam.to_vec(), path));
        state = ck.state;
        if state.rng.len() != world {
            bail!(
                "{}: written by {} workers, resumed with {world}",
                path.display(),
                state.rng.len()
            );
        }
    }
    let mut rng = state.rng[rank].restore()?;
    // After the model is loaded: the step's bucket layout names the model's parameters.
    let mut step = TrainStep::new(exp, &model, &plain);
    if let Some((adam, path)) = optimizer {
        step.restore_optimizer(&adam)
            .with_context(|| path.display().to_string())?;
    }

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
    let mut loader = Loader::new(train_source, loader_cfg, state.loader)?;
    let schedule = PmixSchedule::new(&exp.model, t, train_pairs);
    let stop_at = t
        .stop_after
        .map(|s| s.min(t.iterations))
        .unwrap_or(t.iterations);
    let val_source = if rank == 0 {
        source(exp, Split::Val)?
    } else {
        None
    };
    let mut tb = if rank == 0 {
        let mut tb = Tensorboard::new(run_dir.join("tb"))?;
        tb.hparams(exp)?;
        Some(tb)
    } else {
        None
    };
    let progress = Progress::new(t.iterations, state.iteration, rank != 0);
    let mut reduce_mark = (state.iteration, opts.collective.busy());
    let mut last_checkpoint = resumed_from;
    if rank == 0 {
        eprintln!(
            "corrmoe: {} parameters, {train_pairs} training pairs, {} batches per epoch, PMix over {} epochs; run directory {}",
            model.parameter_count(),
            loader.batches_per_epoch(),
            schedule.total_epochs,
            run_dir.display()
        );
    }

    while state.iteration < stop_at {
        let epoch = loader.state().epoch;
        let batch = loader.next().context("the data loader stopped")??;
        let p = schedule.probability(epoch);
        let noise = if t.deterministic {
            PmixNoise::off()
        } else {
            PmixSampler {
                p,
                alpha: exp.model.pmix.alpha,
            }
            .sample(batch.b, &mut rng)
        };
        let lr = learning_rate(t, state.iteration);
        let (next, report) = step.run(
            model,
            &batch,
            &noise,
            state.iteration,
            lr,
            opts.stop.load(Ordering::Relaxed),
            opts.collective.as_mut(),
        )?;
        model = next;
        let (loss_value, stop_all) = (report.loss, report.stop);
        state.iteration += 1;
        if !report.applied {
            state.skipped_steps += 1;
            progress.println(&format!(
                "corrmoe: iteration {}: non-finite loss ({loss_value}) or gradient norm² ({}); step skipped ({} so far)",
                state.iteration, report.grad_sq, state.skipped_steps
            ));
        }
        let log_now = state.iteration % t.log_every.max(1) == 0 || state.iteration == stop_at;
        let busy = opts.collective.busy();
        progress.step(
            &Step {
                iteration: state.iteration,
                loss: loss_value,
                lr,
                p_mix: p,
                epoch,
                allreduce: (world > 1 || !busy.is_zero())
                    .then(|| (busy - reduce_mark.1) / (state.iteration - reduce_mark.0) as u32),
            },
            log_now,
        );
        if log_now {
            reduce_mark = (state.iteration, busy);
        }
        if let Some(tb) = tb.as_mut().filter(|_| log_now) {
            log_step(
                tb,
                state.iteration,
                &report.terms,
                &report.routing,
                exp.model.experts,
            )?;
            tb.scalar("train/lr", state.iteration, lr);
            tb.scalar("train/p_mix", state.iteration, p);
            tb.scalar(
                "train/iterations_per_second",
                state.iteration,
                progress.rate(state.iteration),
            );
            tb.scalar(
                "train/skipped_steps",
                state.iteration,
                state.skipped_steps as f64,
            );
            tb.scalar(
                "train/allreduce_ms_total",
                state.iteration,
                busy.as_secs_f64() * 1e3,
            );
            tb.flush()?;
        }
        if state.iteration % t.val_every.max(1) == 0 || state.iteration == stop_at {
            if let (Some(val), Some(tb)) = (&val_source, tb.as_mut()) {
                let eval_model = model.valid();
                let pairs = EvalPairs::new(val.clone(), 2)?;
                let evaluation =
                    evaluate(pairs, &exp.eval, false, |b| predict(&eval_model, b, &plain))?;
                let metric = selected_metric(&evaluation, &t.select_metric);
                let rate = progress.rate(state.iteration);
                let line =
                    log_validation(tb, &run_dir, state.iteration, &evaluation, metric, rate)?;
                progress.println(&line);
                if state.best.is_none_or(|(best, _)| metric > best) {
                    state.best = Some((metric, state.iteration));
                    state.loader = loader.state();
                    state.rng[rank] = RngState::of(&rng);
                    save_best(&checkpoints, &state, &model, &step)?;
                    progress.println(&format!(
                        "corrmoe: new best {} = {metric:.2} at iteration {}",
                        t.select_metric, state.iteration
                    ));
                }
            }
            opts.collective.barrier()?;
        }
        let check_every = exp.dist.check_params_every;
        if check_every > 0 && world > 1 && state.iteration % check_every == 0 {
            check_replicas(opts.collective.as_mut(), &model, state.iteration)?;
            if rank == 0 {
                progress.println(&format!(
                    "corrmoe: parameters identical on all {world} ranks at iteration {}",
                    state.iteration
                ));
            }
        }
        let finished = state.iteration == stop_at;
        let periodic = state.iteration % t.checkpoint_every.max(1) == 0;
        if finished || periodic || stop_all {
            state.loader = loader.state();
            state.rng[rank] = RngState::of(&rng);
            gather_rng_states(&mut state, opts.collective.as_mut())?;
            if rank == 0 {
                let path = save(&checkpoints, &state, &model, &step)?;
                last_checkpoint = Some(path);
            }
            opts.collective.barrier()?;
        }
        if stop_all && !finished {
            if rank == 0 {
                progress.println(&format!(
                    "corrmoe: stop requested; checkpoint written at iteration {}",
                    state.iteration
                ));
            }
            return Ok(TrainOutcome {
                run_dir,
                rank,
                iteration: state.iteration,
                interrupted: true,
                last_checkpoint,
            });
        }
    }
    let interrupted = state.iteration < t.iterations;
    Ok(TrainOutcome {
        run_dir,
        rank,
        iteration: state.iteration,
        interrupted,
        last_checkpoint,
    })
}

/// The losses and the per-layer expert usage of a logged step.
fn log_step(
    tb: &mut Tensorboard,
    step: u64,
    loss: &crate::loss::Loss,
    routing: &[Tensor<3, Int>],
    experts: usize,
) -> anyhow::Result<()> {
    let mut terms: Vec<Tensor<1>> = loss
        .classification
        .iter()
        .map(|c| c.clone().inner())
        .collect();
    terms.push(loss.essential.clone().inner());
    terms.push(loss.total.clone().inner());
    let values = to_host(Tensor::cat(terms, 0))?;
    for (i, v) in values[..5].iter().enumerate() {
        tb.scalar(&format!("loss/classification_{i}"), step, f64::from(*v));
    }
    tb.scalar("loss/essential", step, f64::from(values[5]));
    tb.scalar("loss/total", step, f64::from(values[6]));
    let layers = routing.len() / 2;
    for (l, sel) in routing.iter().enumerate() {
        let ids: Vec<i64> = sel
            .clone()
            .into_data()
            .convert::<i64>()
            .try_into_vec()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mut counts = vec![0usize; experts];
        for &i in &ids {
            counts[i as usize] += 1;
        }
        for (e, c) in counts.iter().enumerate() {
            let tag = format!(
                "experts/stage{}_layer{}_expert{e}",
                l / layers.max(1) + 1,
                l % layers.max(1)
            );
            tb.scalar(&tag, step, *c as f64 / ids.len().max(1) as f64);
        }
    }
    Ok(())
}

/// The configured model-selection metric of a validation pass (percent).
pub fn selected_metric(e: &Evaluation, name: &str) -> f64 {
    let o = &e.direct.overall;
    match name {
        "auc5" => o.auc[0],
        "auc10" => o.auc[1],
        "auc20" => o.auc[2],
        "map5" => o.map[0],
        "map10" => o.map[1],
        "map20" => o.map[2],
        _ => o.f1.unwrap_or(0.0),
    }
}

/// Validation metrics to TensorBoard and one line of `metrics.jsonl`.
fn log_validation(
    tb: &mut Tensorboard,
    run_dir: &Path,
    step: u64,
    e: &Evaluation,
    metric: f64,
    iterations_per_second: f64,
) -> anyhow::Result<String> {
    let o = &e.direct.overall;
    for (i, th) in ["5", "10", "20"].iter().enumerate() {
        tb.scalar(&format!("val/auc{th}"), step, o.auc[i]);
        tb.scalar(&format!("val/map{th}"), step, o.map[i]);
    }
    for (name, v) in [
        ("precision", o.precision),
        ("recall", o.recall),
        ("f1", o.f1),
    ] {
        if let Some(v) = v {
            tb.scalar(&format!("val/{name}"), step, v);
        }
    }
    tb.flush()?;
    let line = serde_json::json!({
        "iteration": step,
        "selected": metric,
        "iterations_per_second": iterations_per_second,
        "val": o,
    });
    use std::io::Write;
    let path = run_dir.join("metrics.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("{}", path.display()))?;
    writeln!(f, "{line}").with_context(|| format!("{}", path.display()))?;
    Ok(format!(
        "validation @ {step}: AUC@5/10/20 {:.2}/{:.2}/{:.2} | mAP@5/10/20 {:.2}/{:.2}/{:.2} | F1 {:.2}",
        o.auc[0],
        o.auc[1],
        o.auc[2],
        o.map[0],
        o.map[1],
        o.map[2],
        o.f1.unwrap_or(f64::NAN)
    ))
}

/// `dist.check_params_every`: every rank compares the digest of its parameters with rank 0's.
fn check_replicas(
    collective: &mut dyn Collective,
    model: &CorrMoe,
    iteration: u64,
) -> anyhow::Result<()> {
    let mine = param_digest(model);
    let reference = collective.broadcast_bytes(0, mine.clone().into_bytes())?;
    let same = u8::from(reference == mine.as_bytes());
    // Every rank learns every verdict, so all stop together.
    let verdicts: Vec<u8> = (0..collective.world_size())
        .map(|r| collective.broadcast_bytes(r, vec![same]).map(|v| v[0]))
        .collect::<Result<_, _>>()?;
    if let Some(bad) = verdicts.iter().position(|&v| v == 0) {
        bail!(
            "iteration {iteration}: the parameters of rank {bad} differ from rank 0's \
             (dist.check_params_every); replicas have diverged"
        );
    }
    Ok(())
}

/// Every rank's RNG position reaches rank 0, which writes them all.
fn gather_rng_states(
    state: &mut TrainerState,
    collective: &mut dyn Collective,
) -> anyhow::Result<()> {
    let world = collective.world_size();
    if world == 1 {
        return Ok(());
    }
    let mine = serde_json::to_vec(&state.rng[collective.rank()])?;
    for r in 0..world {
        let bytes = collective.broadcast_bytes(
            r,
            if r == collective.rank() {
                mine.clone()
            } else {
                Vec::new()
            },
        )?;
        state.rng[r] = serde_json::from_slice(&bytes).context("rng state of a peer")?;
    }
    Ok(())
}

fn sections(model: &CorrMoe, step: &TrainStep) -> anyhow::Result<[(&'static str, Vec<u8>); 2]> {
    // `valid()` commits the batch-norm running statistics of the last step, which burn keeps
    // pending (per thread) until the next update: without it a checkpoint lags them by one step
    // and a resumed run drifts from an uninterrupted one.
    let model_bytes = model
        .valid()
        .into_record()
        .into_bytes()
        .context("serialising the model")?;
    Ok([
        ("model", model_bytes.to_vec()),
        ("adam", step.optimizer_bytes()?),
    ])
}

fn save(
    checkpoints: &Checkpoints,
    state: &TrainerState,
    model: &CorrMoe,
    step: &TrainStep,
) -> anyhow::Result<PathBuf> {
    let s = sections(model, step)?;
    Ok(checkpoints.save(
        state.iteration,
        state,
        &[(s[0].0, &s[0].1[..]), (s[1].0, &s[1].1[..])],
    )?)
}

fn save_best(
    checkpoints: &Checkpoints,
    state: &TrainerState,
    model: &CorrMoe,
    step: &TrainStep,
) -> anyhow::Result<PathBuf> {
    let s = sections(model, step)?;
    Ok(checkpoints.save_best(state, &[(s[0].0, &s[0].1[..]), (s[1].0, &s[1].1[..])])?)
}

/// Apply a model section of a checkpoint.
pub fn load_model(model: CorrMoe, bytes: &[u8], path: &Path) -> anyhow::Result<CorrMoe> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .with_context(|| format!("{}: model record", path.display()))?;
    model
        .try_load_record(record)
        .with_context(|| format!("{}: model does not match the configuration", path.display()))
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
) -> anyhow::Result<()> {
    let cfg_path = dir.join("config.resolved.toml");
    if !resume && Checkpoints::new(dir, 1).latest().is_some() {
        bail!(
            "{}: holds checkpoints of an earlier run; pass --resume to continue it or choose another run.dir",
            dir.display()
        );
    }
    if rank != 0 {
        return Ok(());
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("creating run directory {}", dir.display()))?;
    if resume && cfg_path.is_file() {
        let text = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("reading {}", cfg_path.display()))?;
        let saved =
            Experiment::from_toml_str(&text).with_context(|| format!("{}", cfg_path.display()))?;
        let diff = model_diff(&saved.model, &exp.model);
        if !diff.is_empty() {
            bail!(
                "{}: cannot resume with a different model; changed keys: {}",
                cfg_path.display(),
                diff.join(", ")
            );
        }
        return Ok(());
    }
    checkpoint::write_atomic(&cfg_path, resolved.as_bytes())?;
    Ok(())
}
