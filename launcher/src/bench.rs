//! `corrmoe-launch bench`: the training step (forward + losses + backward + Adam) and inference
//! timed on one device, printed as a table (and JSON). Not a test: numbers depend on the machine.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use burn::module::Module;
use burn::prelude::*;
use clap::Args;
use corrmoe_config::{DeviceSpec, Experiment};
use corrmoe_data::{Batch, Loader, LoaderConfig, LoaderState, Source, SyntheticParams, synthetic};
use corrmoe_dist::Solo;
use corrmoe_model::{CorrMoe, PmixNoise, PmixSampler};
use corrmoe_train::device::{device, to_host};
use corrmoe_train::step::TrainStep;
use rand::SeedableRng;

#[derive(Args)]
pub struct BenchArgs {
    /// Experiment whose model and loss settings to use (default: the paper's configuration;
    /// `--set` applies to either, e.g. `--set model.dispatch="dense"`).
    #[arg(long)]
    pub experiment: Option<PathBuf>,
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value_t = 2000)]
    pub n: usize,
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// PMix probability during the timed steps.
    #[arg(long, default_value_t = 0.35)]
    pub pmix_p: f64,
    /// Time forward, backward and the optimizer separately (a device sync after each).
    #[arg(long)]
    pub phases: bool,
    /// Also write the table as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs `body` on `state` for the warm-up and then the timed steps (told which it is in) and returns
/// the state and the timed steps' milliseconds. Each step is reported on stderr as it ends: on a
/// GPU the first steps compile and tune every kernel, which takes long, and a silent wait looks
/// like a hang.
fn timed<S>(
    what: &str,
    args: &BenchArgs,
    mut state: S,
    mut body: impl FnMut(S, bool) -> anyhow::Result<S>,
) -> anyhow::Result<(S, Vec<f64>)> {
    let mut ms = Vec::with_capacity(args.steps);
    for step in 0..args.warmup + args.steps {
        let t0 = Instant::now();
        let timed = step >= args.warmup;
        state = body(state, timed)?;
        let elapsed = t0.elapsed().as_secs_f64() * 1e3;
        let kind = if timed { "" } else { " (warm-up)" };
        eprintln!(
            "bench: {what} {}/{}{kind}: {elapsed:.1} ms ({:.1} s since launch)",
            step + 1,
            args.warmup + args.steps,
            launched().elapsed().as_secs_f64()
        );
        if timed {
            ms.push(elapsed);
        }
    }
    Ok((state, ms))
}

/// When the process started (the clock of "launch to first step").
fn launched() -> Instant {
    static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    *START.get_or_init(Instant::now)
}

fn peak_gib(dev: &Device) -> Option<f64> {
    dev.memory_pool_usage()
        .map(|u| u.bytes_reserved as f64 / (1u64 << 30) as f64)
}

/// The experiment a bench or check runs: `path`, or the paper's defaults at `N = n`, with the
/// environment's and `--set` overrides.
pub fn experiment(path: Option<&Path>, set: &[String], n: usize) -> anyhow::Result<Experiment> {
    Ok(match path {
        Some(p) => Experiment::load(p, set)?,
        None => corrmoe_config::Loader::from_process_env()
            .set(set)
            .load_str("<bench defaults>", &format!("[data]\nn = {n}\n"))?,
    })
}

/// One synthetic batch of `b` pairs of `n` correspondences (90% outliers), the same every call.
pub fn synthetic_batch(b: usize, n: usize) -> anyhow::Result<Batch> {
    let params = SyntheticParams {
        pairs: b.max(2),
        n,
        outlier_ratio: [0.9, 0.9],
        focal_ratio: corrmoe_data::synthetic::FOCAL_RATIO,
        noise_px: 1.0,
        seed: 7,
    };
    let source = Source::memory(synthetic::generate(&params)?, 8)?;
    let cfg = LoaderConfig {
        batch_size: b,
        max_points: n,
        prefetch: 1,
        ..LoaderConfig::default()
    };
    Ok(Loader::new(source, cfg, LoaderState::default())?
        .next()
        .context("no batch")??)
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    launched();
    let exp = experiment(args.experiment.as_deref(), &args.set, args.n)?;
    let spec: DeviceSpec = args.device.parse()?;
    let plain = device(&spec)?;
    plain.seed(exp.train.seed);
    let dev = plain.clone().autodiff();
    let b = args.batch;
    let batch = synthetic_batch(b, args.n)?;
    let mut exp = exp;
    exp.train.ess_start = 0; // every loss term, as late in training
    let model = CorrMoe::new(&exp.model, &dev);
    let mut step = TrainStep::new(&exp, &model, &plain);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let sampler = PmixSampler {
        p: args.pmix_p,
        alpha: exp.model.pmix.alpha,
    };
    println!(
        "corrmoe bench: device {spec}, B={b}, N={}, {} parameters, {} timed steps",
        batch.n,
        model.parameter_count(),
        args.steps
    );
    let mut losses = Vec::new();
    // With --phases each half of the step ends in a device sync: the split, at some cost to it.
    let mut phases = [Vec::new(), Vec::new()];
    let sync = || plain.sync().map_err(|e| anyhow::anyhow!("{e:?}"));
    let (model, times) = timed("train", args, model, |model, timed| {
        let noise = sampler.sample(b, &mut rng);
        let (model, report) = if args.phases {
            let t = Instant::now();
            let grads = step.gradients(&model, &batch, &noise, 1);
            sync()?;
            let t_grads = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let done = step.update(model, grads, exp.train.lr, false, &mut Solo)?;
            sync()?;
            if timed {
                phases[0].push(t_grads);
                phases[1].push(t.elapsed().as_secs_f64() * 1e3);
            }
            done
        } else {
            step.run(model, &batch, &noise, 1, exp.train.lr, false, &mut Solo)?
        };
        sync()?;
        if timed {
            losses.push(report.loss);
        }
        Ok(model)
    })?;
    let phase_ms: Vec<f64> = phases
        .into_iter()
        .filter(|p| !p.is_empty())
        .map(median)
        .collect();
    let train_peak = peak_gib(&plain);
    let train_ms = median(times);

    let eval_model = model.valid();
    let xs1 = Tensor::<3>::from_data(
        TensorData::new(batch.xs[..batch.n * 4].to_vec(), [1, batch.n, 4]),
        &plain,
    );
    let (_, infer) = timed("infer", args, (), |(), _| {
        let out = eval_model.forward(xs1.clone(), None, &PmixNoise::off());
        to_host(out.e_hat).map(drop)
    })?;
    let infer_ms = median(infer);

    // `prune` as users run it: one pass over the B pairs, then each pair's direct pose
    let pairs: Vec<crate::prune::Input> = batch
        .xs
        .chunks_exact(4 * batch.n)
        .enumerate()
        .map(|(index, xs)| crate::prune::Input {
            index,
            name: None,
            scene: None,
            xs: xs.to_vec(),
        })
        .collect();
    let (_, pruning) = timed("prune", args, (), |(), _| {
        crate::prune::prune(&eval_model, &pairs, &exp.eval, false, b, &plain).map(drop)
    })?;
    let prune_ms = median(pruning);
    let prune_pairs_s = b as f64 * 1e3 / prune_ms;
    let peak = |p: Option<f64>| p.map(|g| format!("{g:.2}")).unwrap_or_else(|| "n/a".into());
    println!("| mode | ms/step | it/s | peak GiB (reserved) |");
    println!("|---|---|---|---|");
    println!(
        "| train step (fwd+loss+bwd+reduce+adam) | {train_ms:.1} | {:.2} | {} |",
        1e3 / train_ms,
        peak(train_peak)
    );
    println!(
        "| infer (B=1) | {infer_ms:.1} | {:.2} | {} |",
        1e3 / infer_ms,
        peak(peak_gib(&plain))
    );
    if let [grads, update] = phase_ms[..] {
        println!("| - forward + losses + backward | {grads:.1} | | |");
        println!("| - all-reduce, checks, read-back, adam | {update:.1} | | |");
    }
    println!(
        "| prune (B={b} pairs per pass + poses) | {prune_ms:.1} | {prune_pairs_s:.2} pairs/s | {} |",
        peak(peak_gib(&plain))
    );
    println!(
        "losses over timed steps: first {:.4}, last {:.4}",
        losses[0],
        losses[losses.len() - 1]
    );
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "device": spec.to_string(), "batch": b, "n": batch.n, "steps": args.steps,
            "train_ms": train_ms, "phases_ms": phase_ms, "train_peak_gib": train_peak, "infer_ms": infer_ms,
            "prune_ms": prune_ms, "prune_pairs_per_s": prune_pairs_s, "losses": losses,
        });
        corrmoe_train::checkpoint::write_atomic(
            path,
            serde_json::to_string_pretty(&json)?.as_bytes(),
        )?;
    }
    Ok(())
}
