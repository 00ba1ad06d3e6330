//! The subcommands: each resolves its inputs, calls the library crates and reports.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use burn::prelude::*;
use clap::Args;
use corrmoe_config::{DeviceSpec, Experiment};
use corrmoe_data::{EvalPairs, Source, SyntheticParams, synthetic, write_dump};
use corrmoe_model::CorrMoe;
use corrmoe_model::min_points;
use corrmoe_train::checkpoint;
use corrmoe_train::device::device;
use corrmoe_train::eval;
use corrmoe_train::export::load_trained;
use corrmoe_train::inspect::{load_checkpoint_model, param_digest};
use corrmoe_train::predict::predict;

use crate::flags::{non_negative_real, positive, positive_real, unit};
use crate::{RunArgs, launch, plot, sweep};

/// `--device` is one more override, applied last.
pub fn overrides(set: &[String], device: &Option<String>) -> Vec<String> {
    let mut all = set.to_vec();
    if let Some(d) = device {
        all.push(format!("run.device=\"{d}\""));
    }
    all
}

pub fn train(args: &RunArgs) -> anyhow::Result<()> {
    let path = args.experiment.as_ref().expect("checked by the caller");
    let set = overrides(&args.set, &args.device);
    let stop = launch::stop_on_signals()?;
    let exp = match &args.member {
        Some(name) => {
            let members = Experiment::load_sweep(path, &set)?;
            let Some((_, exp)) = members.into_iter().find(|(m, _)| &m.name == name) else {
                bail!("{}: the sweep has no member {name:?}", path.display());
            };
            exp
        }
        None => Experiment::load(path, &set)?,
    };
    if args.member.is_none() && exp.sweep.is_some() {
        return sweep::run(path, &exp, args, stop);
    }
    let Some(outcome) = launch::run(&exp, args, stop)? else {
        return Ok(());
    };
    if outcome.rank != 0 {
        return Ok(());
    }
    let dir = outcome.run_dir.display();
    if outcome.interrupted {
        eprintln!(
            "stopped at iteration {}; resume with `corrmoe-launch {} --resume`",
            outcome.iteration,
            path.display()
        );
    } else {
        eprintln!("finished {} iterations", outcome.iteration);
    }
    eprintln!("run directory: {dir}");
    eprintln!("checkpoints:   {dir}/checkpoints/");
    eprintln!("tensorboard:   tensorboard --logdir {dir}/tb");
    Ok(())
}

pub fn info(path: &Path, set: &[String]) -> anyhow::Result<()> {
    if path.extension().is_some_and(|e| e == "toml") {
        let exp = Experiment::load(path, set)?;
        print!("{}", exp.to_toml());
        let model = CorrMoe::new(&exp.model, &Device::flex());
        println!("parameters: {}", model.parameter_count());
        if exp.sweep.is_some() {
            let members = Experiment::load_sweep(path, set)?;
            println!("sweep: {} members", members.len());
            for (i, (m, e)) in members.iter().enumerate() {
                let params = CorrMoe::new(&e.model, &Device::flex()).parameter_count();
                println!(
                    "  {i:>3}  {}  ({params} parameters)  {}  [{}]",
                    m.name,
                    e.run.dir.display(),
                    m.overrides.join(" ")
                );
            }
        }
        return Ok(());
    }
    if path.extension().is_some_and(|e| e == "safetensors") {
        let trained = load_trained(path, false, &Device::flex())?;
        println!("weights: {}", trained.file.display());
        if let Some(it) = trained.iteration {
            println!("iteration: {it}");
        }
        println!("parameters: {}", trained.model.parameter_count());
        println!("param-digest: {}", param_digest(&trained.model));
        println!("--- configuration ---");
        print!("{}", trained.config);
        return Ok(());
    }
    let file = checkpoint::resolve(path, false)?;
    let (state, model) = load_checkpoint_model(&file, &Device::flex())?;
    println!("checkpoint: {}", file.display());
    println!("iteration: {}", state.iteration);
    println!("epoch: {}", state.loader.epoch);
    println!("batch-in-epoch: {}", state.loader.batch_in_epoch);
    println!("skipped-steps: {}", state.skipped_steps);
    println!("parameters: {}", model.parameter_count());
    println!("param-digest: {}", param_digest(&model));
    println!("--- configuration ---");
    print!("{}", state.config);
    Ok(())
}

#[derive(Args)]
#[command(mut_arg("set", |a| a.help(
    "Change an evaluation setting, `eval.*` keys, `model.eight_point` or `model.refine` \
     (repeatable), e.g. `--set eval.pose_threshold=1e-4`; the rest of the configuration is the \
     trained run's"
)))]
pub struct EvalArgs {
    /// Run directory, checkpoint file or exported `.safetensors` of the model to evaluate.
    pub model: Option<PathBuf>,
    /// Dump (HDF5, OANet layout) to evaluate on.
    #[arg(long)]
    pub data: PathBuf,
    /// Also write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Also report the RANSAC post-processed pose.
    #[arg(long)]
    pub ransac: bool,
    /// Evaluate a classical pipeline instead of a model: `ransac` (robust estimator on all matches).
    #[arg(long, value_name = "NAME")]
    pub baseline: Option<String>,
    /// Use the best checkpoint of a run directory instead of the latest.
    #[arg(long)]
    pub best: bool,
    /// Device for the network: `cpu`, `cuda`, `cuda:<i>`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Seed of the robust estimator, the baseline's and `--ransac`'s alike: each pair draws from
    /// its own seed, derived from this one and the pair's index.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run the robust estimator under this many seeds, `--seed` and the ones after it: the
    /// table and JSON keep the first seed's results and add each seed's AUC and their mean,
    /// smallest and largest (`seed_runs`). A model runs its network once.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Also draw the cumulative pose-error curves (`.png`; feature `vision`). With a model: its
    /// direct curve, its RANSAC curve with `--ransac`, and the baseline's (`--baseline ransac`
    /// with the same settings and seed, on the same pairs); with `--baseline ransac`, the
    /// baseline's. The legend gives each curve's AUC@5/10/20, the areas under it.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[command(flatten)]
    pub set: crate::flags::SetArgs,
}

/// Keys a trained model's file may change: the evaluation settings, and the solver that turns
/// the head's weights into E-hat (no parameter depends on them).
const SETTINGS: [&str; 3] = ["eval.", "model.eight_point", "model.refine"];

/// `exp` with the `--set` overrides of [`SETTINGS`] applied (validated as the configuration they
/// belong to); any other key is refused, as the trained run's.
pub(crate) fn settings(exp: &Experiment, set: &[String]) -> anyhow::Result<Experiment> {
    let allowed = |s: &str| SETTINGS.iter().any(|k| s.trim_start().starts_with(k));
    if let Some(other) = set.iter().find(|s| !allowed(s)) {
        bail!(
            "--set {other}: only eval.* keys, model.eight_point and model.refine can change here \
             (the model, its data and its training are the trained run's)"
        );
    }
    if set.is_empty() {
        return Ok(exp.clone());
    }
    Ok(corrmoe_config::Loader::default()
        .set(set)
        .load_str("the evaluated configuration", &exp.to_toml())?)
}

pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    if let Some(path) = &args.plot {
        plot::check(path)?;
    }
    let seeds: Vec<u64> = (args.seed..args.seed.saturating_add(args.seeds)).collect();
    let (evaluation, baseline) = match (&args.baseline, &args.model) {
        (Some(name), None) => {
            if name != "ransac" {
                bail!("--baseline {name}: unknown baseline (known: ransac)");
            }
            let cfg = settings(&Experiment::default(), &args.set)?.eval;
            let runs = seeds
                .iter()
                .map(|&seed| baseline_evaluation(&args.data, 8, &cfg, seed))
                .collect::<anyhow::Result<Vec<_>>>()?;
            (eval::Evaluation::over_seeds(seeds, runs), None)
        }
        (None, Some(model_path)) => {
            if seeds.len() > 1 && !args.ransac {
                bail!(
                    "--seeds {}: a model's pose is seeded only with --ransac (its direct pose \
                     draws nothing at random)",
                    args.seeds
                );
            }
            let dev = device(&args.device.parse::<DeviceSpec>()?)?;
            let trained = load_trained(model_path, args.best, &dev)?;
            let exp = settings(&trained.experiment, &args.set)?;
            let model = trained.model.valid().with_solver(&exp.model);
            let min = min_points(&exp.model);
            let label = match trained.iteration {
                Some(it) => format!("corrmoe@{it}"),
                None => format!("corrmoe:{}", trained.file.display()),
            };
            // The network runs once: later seeds read its predictions back, in the pass's order.
            let mut predictions: Vec<eval::Prediction> = Vec::new();
            let mut runs = Vec::new();
            for &seed in &seeds {
                let pairs = EvalPairs::new(Source::dump(&args.data, min)?, 2)?;
                let mut index = 0;
                let evaluation =
                    eval::evaluate(pairs, &exp.eval, args.ransac.then_some(seed), |item| {
                        let p = match predictions.get(index) {
                            Some(p) => p.clone(),
                            None => {
                                let p = predict(&model, &item.batch, &dev)?;
                                predictions.push(p.clone());
                                p
                            }
                        };
                        index += 1;
                        Ok(p)
                    })?
                    .labelled(&label, &args.data)
                    .estimated_by(eval::network_estimator(&exp.model));
                runs.push(evaluation);
            }
            // The plot's reference: the baseline under the same settings and seed.
            let baseline = match args.plot {
                Some(_) => Some(baseline_evaluation(&args.data, min, &exp.eval, args.seed)?),
                None => None,
            };
            (eval::Evaluation::over_seeds(seeds, runs), baseline)
        }
        (Some(_), Some(_)) => bail!("give either a model or --baseline, not both"),
        (None, None) => {
            bail!("nothing to evaluate: give a run directory or checkpoint, or --baseline ransac")
        }
    };
    print!("{}", evaluation.to_table());
    let picture = match &args.plot {
        Some(_) => Some(plot::draw(&evaluation, baseline.as_ref(), args.seed)?),
        None => None,
    };
    if let Some(json) = &args.json {
        evaluation.write_json(json)?;
        eprintln!("wrote {}", json.display());
    }
    if let (Some(path), Some(png)) = (&args.plot, picture) {
        if let Err(e) = corrmoe_data::write_atomic(path, &png) {
            if let Some(json) = &args.json {
                let _ = std::fs::remove_file(json);
            }
            return Err(e).with_context(|| format!("writing the plot {}", path.display()));
        }
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// The classical pipeline on every pair of `data` (pairs of fewer than `min_points` matches are
/// errors), scored as a model is.
fn baseline_evaluation(
    data: &Path,
    min_points: usize,
    cfg: &corrmoe_config::EvalConfig,
    seed: u64,
) -> anyhow::Result<eval::Evaluation> {
    let pairs = EvalPairs::new(Source::dump(data, min_points)?, 2)?;
    Ok(eval::evaluate(pairs, cfg, None, |item| {
        eval::ransac_baseline(item, cfg, seed)
    })?
    .labelled(eval::BASELINE, data)
    .estimated_by(eval::baseline_estimator(cfg)))
}

#[derive(Args)]
pub struct SynthArgs {
    /// Output file (HDF5, dump layout).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of pairs.
    #[arg(long, default_value_t = 100, value_parser = positive)]
    pub pairs: usize,
    /// Correspondences per pair.
    #[arg(long, default_value_t = 2000, value_parser = positive)]
    pub n: usize,
    /// Share of outliers in [0, 1], or a range `LO,HI` that each pair draws its own share from.
    #[arg(long, value_delimiter = ',', num_args = 1..=2, default_value = "0.55", value_parser = unit)]
    pub outlier_ratio: Vec<f64>,
    /// Focal length over image width, a range `LO,HI` drawn per camera.
    #[arg(long, value_delimiter = ',', num_args = 2, default_value = "0.55,1.2", value_parser = positive_real)]
    pub focal_ratio: Vec<f64>,
    /// Pixel noise of the inliers (standard deviation, px).
    #[arg(long, default_value_t = 1.0, value_parser = non_negative_real)]
    pub noise_px: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn synth(args: &SynthArgs) -> anyhow::Result<()> {
    let params = SyntheticParams {
        pairs: args.pairs,
        n: args.n,
        outlier_ratio: match args.outlier_ratio[..] {
            [r] => [r, r],
            [lo, hi] => [lo, hi],
            _ => anyhow::bail!("--outlier-ratio takes one value or LO,HI"),
        },
        focal_ratio: [args.focal_ratio[0], args.focal_ratio[1]],
        noise_px: args.noise_px,
        seed: args.seed,
    };
    let pairs = synthetic::generate(&params)?;
    write_dump(&args.out, &pairs)?;
    let inliers: f64 =
        pairs.iter().map(|p| p.inlier_ratio()).sum::<f64>() / pairs.len().max(1) as f64;
    eprintln!(
        "wrote {} pairs to {} (inlier ratio {:.3})",
        pairs.len(),
        args.out.display(),
        inliers
    );
    Ok(())
}
