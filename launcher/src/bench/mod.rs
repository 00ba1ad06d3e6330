//! `corrmoe-launch bench`: the training step (forward + losses + backward + Adam) and inference
//! timed on one device, printed as a table (and JSON). Not a test: numbers depend on the machine,
//! except one check: on a cubecl device (wgpu, CUDA) a training step after the warm-up compiles no
//! kernel and runs no autotune, or the bench fails.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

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

use crate::flags::{positive, unit};

mod host;
#[cfg(any(feature = "wgpu", feature = "cuda"))]
mod products;

use host::{HostCost, HostMeter};

#[derive(Args)]
pub struct BenchArgs {
    /// Experiment whose model and loss settings to use (default: the paper's configuration;
    /// `--set` applies to either, e.g. `--set model.dispatch="dense"`).
    #[arg(long)]
    pub experiment: Option<PathBuf>,
    #[command(flatten)]
    pub set: crate::flags::SetArgs,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long, default_value_t = 32, value_parser = positive)]
    pub batch: usize,
    #[arg(long, default_value_t = 2000, value_parser = positive)]
    pub n: usize,
    #[arg(long, default_value_t = 20, value_parser = positive)]
    pub steps: usize,
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// PMix probability during the timed steps.
    #[arg(long, default_value_t = 0.35, value_parser = unit)]
    pub pmix_p: f64,
    /// Time forward, backward and the optimizer separately (a device sync after each).
    #[arg(long)]
    pub phases: bool,
    /// Also write the table as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// On the GPU backends, also list the N kinds of block (fused kernels, operations run alone)
    /// that took fusion's server the most time in the timed training steps.
    #[arg(long, default_value_t = 0)]
    pub blocks: usize,
    /// On the GPU backends, time cubek's matrix-product routines on the network's largest
    /// products instead (`--steps` launches each), one row per routine and product.
    #[arg(long)]
    pub products: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// What [`timed`] measured over the timed steps.
struct Timed<S> {
    state: S,
    ms: Vec<f64>,
    host: Vec<HostCost>,
    kernels: Kernels,
}

/// Runs `body` on `state` for the warm-up and then the timed steps (told which it is in) and returns
/// the state, the timed steps' milliseconds and host costs and, with a kernel log, what the timed
/// steps compiled and tuned. Each step is reported on stderr as it ends: on a GPU the first steps
/// compile and tune every kernel, which takes long, and a silent wait looks like a hang. `body`
/// ends each step with a device sync, so that the step's host cost is all counted.
fn timed<S>(
    what: &str,
    args: &BenchArgs,
    log: Option<&KernelLog>,
    meter: &HostMeter,
    mut state: S,
    mut body: impl FnMut(S, bool) -> anyhow::Result<S>,
) -> anyhow::Result<Timed<S>> {
    let mut ms = Vec::with_capacity(args.steps);
    let mut host = Vec::with_capacity(args.steps);
    let mut after_warmup = Kernels::default();
    let mut mark = log.map(KernelLog::mark).transpose()?;
    for step in 0..args.warmup + args.steps {
        let timed = step >= args.warmup;
        let from = meter.mark();
        let t0 = Instant::now();
        state = body(state, timed)?;
        let elapsed = t0.elapsed().as_secs_f64() * 1e3;
        let cost = meter.since(from);
        let kind = if timed { "" } else { " (warm-up)" };
        let mut kernels = String::new();
        if let (Some(log), Some(from)) = (log, mark) {
            let to = log.mark()?;
            let k = log.between(from, to)?;
            kernels = format!(
                ", {} kernels compiled, {} autotune runs",
                k.compiled.len(),
                k.tuned.len()
            );
            if timed {
                after_warmup.compiled.extend(k.compiled);
                after_warmup.tuned.extend(k.tuned);
            }
            mark = Some(to);
        }
        eprintln!(
            "bench: {what} {}/{}{kind}: {elapsed:.1} ms ({:.3} s since launch{kernels}; {cost})",
            step + 1,
            args.warmup + args.steps,
            launched().elapsed().as_secs_f64()
        );
        if timed {
            ms.push(elapsed);
            host.push(cost);
        }
    }
    Ok(Timed {
        state,
        ms,
        host,
        kernels: after_warmup,
    })
}

/// The median of each of the steps' host figures.
fn median_cost(costs: &[HostCost]) -> HostCost {
    let of = |f: fn(&HostCost) -> f64| median(costs.iter().map(f).collect());
    HostCost {
        main_ms: of(|c| c.main_ms),
        servers_ms: of(|c| c.servers_ms),
        fusion_ms: of(|c| c.fusion_ms),
        ops: of(|c| c.ops as f64) as u64,
        blocks: of(|c| c.blocks as f64) as u64,
        blocks_ms: of(|c| c.blocks_ms),
    }
}

/// `--blocks N`: the kinds of block that took fusion's server the most time in the timed training
/// steps, per step, with the share of all blocks' time.
fn print_block_kinds(meter: &HostMeter, args: &BenchArgs) {
    let kinds = meter.block_kinds();
    if args.blocks == 0 || kinds.is_empty() {
        return;
    }
    let steps = args.steps as f64;
    let total: f64 = kinds.iter().map(|k| k.2).sum();
    println!(
        "\nfusion's blocks by kind, per timed training step ({:.1} ms in all):",
        total / steps
    );
    println!("| server ms | share | blocks | us/block | kind |\n|---|---|---|---|---|");
    for (kind, n, ms) in kinds.iter().take(args.blocks) {
        println!(
            "| {:.2} | {:.1} % | {:.0} | {:.1} | {} |",
            ms / steps,
            100.0 * ms / total,
            *n as f64 / steps,
            1e3 * ms / *n as f64,
            kind.chars().take(160).collect::<String>()
        );
    }
}

/// cubecl's compilation and autotune logs, read back to count what each step compiled and tuned
/// (cubecl keeps no such counter). After the warm-up, a step at fixed B and N must do neither, or
/// its time is compilation and tuning, which no GPU starts fast on.
struct KernelLog {
    compile: PathBuf,
    tune: PathBuf,
    /// The file the bench made for the logs that cubecl's configuration did not send to one.
    temp: Option<PathBuf>,
}

/// How far each log had got.
#[derive(Clone, Copy, PartialEq)]
struct Mark {
    compile: u64,
    tune: u64,
}

/// The log lines of what was compiled and what was tuned (one line each).
#[derive(Default)]
struct Kernels {
    compiled: Vec<String>,
    tuned: Vec<String>,
}

impl KernelLog {
    /// cubecl's configuration (`configure_cubecl`: as cubecl reads it, the kernel cache on)
    /// with both loggers on and each writing to a file: its own where the configuration names one
    /// (`tools/device/h100.sh` keeps its `cubecl.log`), else one in the temporary directory.
    /// Appending, so that the two loggers can share a file. cubecl reads its configuration once,
    /// so this runs before the device is first used.
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    fn install() -> anyhow::Result<Self> {
        use cubecl_runtime::config::autotune::AutotuneLogLevel;
        use cubecl_runtime::config::compilation::CompilationLogLevel;
        let temp = std::env::temp_dir().join(format!("corrmoe-bench-{}.log", std::process::id()));
        corrmoe_train::device::configure_cubecl(|config| {
            let (c, t) = (&mut config.compilation.logger, &mut config.autotune.logger);
            if matches!(c.level, CompilationLogLevel::Disabled) {
                c.level = CompilationLogLevel::Basic;
            }
            if matches!(t.level, AutotuneLogLevel::Disabled) {
                t.level = AutotuneLogLevel::Minimal;
            }
            (c.append, t.append) = (true, true);
            let made = c.file.is_none() || t.file.is_none();
            Self {
                compile: c.file.get_or_insert_with(|| temp.clone()).clone(),
                tune: t.file.get_or_insert_with(|| temp.clone()).clone(),
                temp: made.then_some(temp),
            }
        })
        .context("cubecl's configuration was read before the bench could turn its loggers on")
    }

    /// Both logs' lengths once they stop growing: cubecl writes compilations from a thread of its
    /// own, after the step that compiled them may have ended.
    fn mark(&self) -> anyhow::Result<Mark> {
        let len = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
        let mut at = Mark {
            compile: len(&self.compile),
            tune: len(&self.tune),
        };
        loop {
            std::thread::sleep(Duration::from_millis(50));
            let now = Mark {
                compile: len(&self.compile),
                tune: len(&self.tune),
            };
            if now == at {
                return Ok(at);
            }
            at = now;
        }
    }

    /// What was compiled and tuned between two marks: `[Compiling kernel] NAME` lines (or
    /// `[START_KERNEL_COMPILATION]` at level "full") and autotune's `Fastest result NAME-KEY`.
    fn between(&self, from: Mark, to: Mark) -> anyhow::Result<Kernels> {
        let lines = |path: &Path, from: u64, to: u64, kinds: &[&str]| -> anyhow::Result<_> {
            let mut text = Vec::new();
            if to > from {
                let mut file = std::fs::File::open(path)
                    .with_context(|| format!("reading cubecl's log {}", path.display()))?;
                file.seek(SeekFrom::Start(from))?;
                file.take(to - from).read_to_end(&mut text)?;
            }
            Ok(String::from_utf8_lossy(&text)
                .lines()
                .filter(|l| kinds.iter().any(|k| l.starts_with(k)))
                .map(str::to_owned)
                .collect())
        };
        Ok(Kernels {
            compiled: lines(
                &self.compile,
                from.compile,
                to.compile,
                &["[Compiling kernel]", "[START_KERNEL_COMPILATION]"],
            )?,
            tuned: lines(&self.tune, from.tune, to.tune, &["Fastest result"])?,
        })
    }
}

impl Drop for KernelLog {
    fn drop(&mut self) {
        if let Some(temp) = &self.temp {
            let _ = std::fs::remove_file(temp);
        }
    }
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
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    let log = (spec != DeviceSpec::Cpu)
        .then(KernelLog::install)
        .transpose()?;
    #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
    let log: Option<KernelLog> = None;
    let plain = device(&spec)?;
    if args.products {
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        if spec != DeviceSpec::Cpu {
            return products::run(&plain, args.batch, args.n, &exp.model, args.steps);
        }
        anyhow::bail!("bench --products times cubek's routines: it needs --device cuda or wgpu");
    }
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
        "corrmoe bench: device {spec}, B={b}, N={}, {} parameters, {} expert dispatch, {} timed steps",
        batch.n,
        model.parameter_count(),
        if corrmoe_model::moe::dense_dispatch(exp.model.dispatch, &dev) {
            "dense"
        } else {
            "sparse"
        },
        args.steps
    );
    let mut losses = Vec::new();
    // With --phases each half of the step ends in a device sync: the split, at some cost to it.
    let mut phases = [Vec::new(), Vec::new()];
    // How long the step's closing sync waits for the device: the work still queued when the
    // host has recorded the whole step.
    let mut closing = Vec::new();
    let sync = || plain.sync().map_err(|e| anyhow::anyhow!("{e:?}"));
    let meter = HostMeter::install();
    let train = timed(
        "train",
        args,
        log.as_ref(),
        &meter,
        model,
        |model, timed| {
            meter.record_block_kinds(timed && args.blocks > 0);
            let noise = sampler.sample(b, &mut rng);
            let (model, report) = if args.phases {
                let t = Instant::now();
                let grads = step.gradients(&model, &batch, &noise, 1, None);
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
            let t = Instant::now();
            sync()?;
            if timed {
                losses.push(report.loss);
                closing.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Ok(model)
        },
    )?;
    let phase_ms: Vec<f64> = phases
        .into_iter()
        .filter(|p| !p.is_empty())
        .map(median)
        .collect();
    let closing_ms = median(closing);
    let train_peak = peak_gib(&plain);
    let train_ms = median(train.ms);
    let train_host = median_cost(&train.host);
    let kernels = train.kernels;
    meter.record_block_kinds(false);

    let eval_model = train.state.valid();
    let xs1 = Tensor::<3>::from_data(
        TensorData::new(batch.xs[..batch.n * 4].to_vec(), [1, batch.n, 4]),
        &plain,
    );
    let infer = timed("infer", args, log.as_ref(), &meter, (), |(), _| {
        let out = eval_model.forward(xs1.clone(), None, &PmixNoise::off());
        Ok(to_host(out.e_hat).map(drop)?)
    })?;
    let infer_ms = median(infer.ms);

    // `prune` as users run it: one pass over the B pairs, then each pair's direct pose
    let pairs: Vec<corrmoe_train::prune::Input> = batch
        .xs
        .chunks_exact(4 * batch.n)
        .enumerate()
        .map(|(index, xs)| corrmoe_train::prune::Input {
            index,
            name: None,
            scene: None,
            xs: xs.to_vec(),
            intrinsics: None,
        })
        .collect();
    let pruning = timed("prune", args, log.as_ref(), &meter, (), |(), _| {
        corrmoe_train::prune::prune(&eval_model, &pairs, &exp.eval, false, b, &plain)?;
        Ok(())
    })?;
    let prune_ms = median(pruning.ms);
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
    println!("| - the closing sync's wait for the device | {closing_ms:.1} | | |");
    println!(
        "| - host CPU: main thread / device threads (fusion's server) | {:.1} / {:.1} ({:.1}) | | |",
        train_host.main_ms, train_host.servers_ms, train_host.fusion_ms
    );
    println!(
        "| prune (B={b} pairs per pass + poses) | {prune_ms:.1} | {prune_pairs_s:.2} pairs/s | {} |",
        peak(peak_gib(&plain))
    );
    if train_host.ops > 0 {
        println!(
            "operations per training step: {} recorded, run in {} blocks (fused kernels or single operations)",
            train_host.ops, train_host.blocks
        );
        println!(
            "fusion's server ran them in {:.1} ms of the step (median) and used {:.1} ms of CPU in all: the rest went to taking in the operations",
            train_host.blocks_ms, train_host.fusion_ms
        );
    }
    print_block_kinds(&meter, args);
    println!(
        "losses over timed steps: first {:.4}, last {:.4}",
        losses[0],
        losses[losses.len() - 1]
    );
    if let Some(path) = &args.json {
        let mut json = serde_json::json!({
            "device": spec.to_string(), "batch": b, "n": batch.n, "steps": args.steps,
            "train_ms": train_ms, "phases_ms": phase_ms, "train_peak_gib": train_peak, "infer_ms": infer_ms,
            "prune_ms": prune_ms, "prune_pairs_per_s": prune_pairs_s, "losses": losses,
            "train_host_main_ms": train_host.main_ms, "train_host_servers_ms": train_host.servers_ms,
            "train_ops": train_host.ops, "train_blocks": train_host.blocks,
            "train_host_blocks_ms": train_host.blocks_ms, "train_host_fusion_ms": train_host.fusion_ms,
            "train_closing_sync_ms": closing_ms,
        });
        if log.is_some() {
            json["train_kernels_compiled"] = kernels.compiled.len().into();
            json["train_autotune_runs"] = kernels.tuned.len().into();
        }
        corrmoe_data::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if log.is_some() {
        let Kernels { compiled, tuned } = &kernels;
        println!(
            "kernels compiled in timed steps: {}, autotune runs: {}",
            compiled.len(),
            tuned.len()
        );
        if !compiled.is_empty() || !tuned.is_empty() {
            // which kernels, and which autotune keys (a key holds the shape), most frequent first
            for lines in [compiled, tuned] {
                let mut counts = std::collections::BTreeMap::<&str, usize>::new();
                for line in lines {
                    *counts
                        .entry(line.split(". Top 3").next().unwrap())
                        .or_default() += 1;
                }
                let mut counts: Vec<_> = counts.into_iter().collect();
                counts.sort_by_key(|&(_, n)| std::cmp::Reverse(n));
                for (line, n) in counts.iter().take(10) {
                    println!("  {n} x {line}");
                }
                if counts.len() > 10 {
                    println!("  ... and {} more", counts.len() - 10);
                }
            }
            anyhow::bail!(
                "FAIL: after the warm-up, training steps at fixed B and N compiled {} kernels and \
                 ran {} autotunes (a warm step must do neither)",
                compiled.len(),
                tuned.len()
            );
        }
    }
    Ok(())
}
