//! `corrmoe-launch`: train an experiment (one worker per GPU), run its sweep, evaluate, inspect,
//! make synthetic data, benchmark, match photographs, dump reconstructions, write and prune COLMAP
//! databases.

mod bench;
mod check;
mod colmap;
mod commands;
mod compare;
mod export;
mod flags;
mod images;
mod launch;
mod logging;
mod plot;
mod prune;
mod summary;
mod supervise;
mod sweep;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use corrmoe_dist::DistError;
use corrmoe_train::TrainError;

#[derive(Parser)]
#[command(
    name = "corrmoe-launch",
    version,
    about,
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

/// Train the experiment (or run its `[sweep]`).
#[derive(Args, Clone, Debug, Default)]
#[command(mut_arg("set", |a| a.help(
    "Override a configuration key, e.g. `--set model.experts=4` (repeatable; after env vars)"
)))]
pub struct RunArgs {
    /// Experiment file (TOML).
    pub experiment: Option<PathBuf>,
    #[command(flatten)]
    pub set: flags::SetArgs,
    /// Device: `cpu`, `cuda` or `cuda:<i>` (overrides `run.device`).
    #[arg(long)]
    pub device: Option<String>,
    /// Continue the run in `run.dir` from its latest checkpoint, or start it if there is none
    /// (and say so); `--resume=must` fails instead, for job chains.
    #[arg(
        long,
        value_enum,
        num_args = 0..=1,
        require_equals = true,
        default_missing_value = "latest",
        overrides_with = "resume"
    )]
    pub resume: Option<ResumeFlag>,
    #[command(flatten)]
    pub launch: launch::LaunchArgs,
    /// Run one member of the file's sweep (how a sweep starts its runs).
    #[arg(long, hide = true)]
    pub member: Option<String>,
}

/// `--resume`'s values.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResumeFlag {
    Latest,
    Must,
}

impl RunArgs {
    /// What `--resume` asks of the trainer.
    pub fn resume(&self) -> corrmoe_train::Resume {
        match self.resume {
            None => corrmoe_train::Resume::No,
            Some(ResumeFlag::Latest) => corrmoe_train::Resume::Latest,
            Some(ResumeFlag::Must) => corrmoe_train::Resume::Must,
        }
    }

    /// `--resume` as given, for the processes this one starts.
    pub fn resume_as_arg(&self) -> Option<std::ffi::OsString> {
        self.resume.map(|r| match r {
            ResumeFlag::Latest => "--resume".into(),
            ResumeFlag::Must => "--resume=must".into(),
        })
    }

    /// `--set` and `--device` as given, for the runs this one starts (workers, sweep members).
    pub fn overrides_as_args(&self) -> Vec<std::ffi::OsString> {
        let sets = self.set.iter().flat_map(|s| ["--set".into(), s.into()]);
        let device = self
            .device
            .iter()
            .flat_map(|d| ["--device".into(), d.into()]);
        sets.chain(device).collect()
    }
}

#[derive(Subcommand)]
enum Command {
    /// Resolved configuration and parameter count of an experiment file; iteration, epoch,
    /// configuration and parameter digest of a checkpoint or run directory.
    Info {
        path: PathBuf,
        #[command(flatten)]
        set: flags::SetArgs,
    },
    /// Evaluate a trained model (run directory or checkpoint) or a classical baseline on a dump.
    Eval(commands::EvalArgs),
    /// Write a synthetic two-view set in the OANet/CLNet dump layout.
    Synth(commands::SynthArgs),
    /// Time forward + losses + backward + Adam (and inference) on one device; prints a table.
    Bench(bench::BenchArgs),
    /// Compare the network's outputs, loss and gradients on a device with the CPU's (same weights
    /// and batch); fails past a tolerance. Run it once on a new GPU, driver or burn version.
    Check(check::CheckArgs),
    /// Prune correspondences with a trained model: inlier mask, weights, E-hat and pose per pair.
    Prune(prune::PruneArgs),
    /// Two photographs to pruned matches and a pose: SIFT, nearest-neighbour matches, the model,
    /// the pose; a JSON result and, with `--draw`, a picture. With `--images DIR --database
    /// out.db`, a folder of photographs to a COLMAP database for `colmap mapper`.
    Match(images::MatchArgs),
    /// Prune the matches of a COLMAP database with a trained model: its two-view geometries
    /// replaced by the kept matches, E, F and the pose (in place of COLMAP's verification).
    PruneDatabase(colmap::PruneDatabaseArgs),
    /// Training data from a COLMAP model or a list of posed images, in the OANet/CLNet layout.
    Dump(images::DumpArgs),
    /// A reconstruction's relative poses against known ones: images registered, median pose
    /// error and AUC@5/10/20 over every pair of reference images.
    ComparePoses(compare::ComparePosesArgs),
    /// Write a trained model's weights as a self-contained safetensors file.
    Export(export::ExportArgs),
    /// Table of a sweep's members (overrides, final and best validation metrics, throughput),
    /// best first; also written as summary.csv and summary.md in the sweep directory.
    Summary { sweep_dir: PathBuf },
}

/// The CPU backend allocates a fresh buffer for most ops. glibc serves large ones with `mmap` and
/// unmaps them at free, so the kernel zeroes new pages for every op (30-45% of a CPU training step
/// under `perf`). Keep freed memory in the heap for reuse instead, as a GPU memory pool does
/// (measured: 4.3-9.1 s -> 3.6-3.8 s per step at B=4, N=500 on 2 cores).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// A training error that a restart can cure: a peer died, hung or was slow (anything else, such as
/// a configuration error or ranks out of step, would happen again). It comes from training
/// (a [`TrainError`]) or from the launcher's own rendezvous (a [`DistError`]).
fn restartable(e: &anyhow::Error) -> bool {
    e.chain().any(|c| match c.downcast_ref::<TrainError>() {
        Some(t) => t.is_transient(),
        None => c
            .downcast_ref::<DistError>()
            .is_some_and(DistError::is_transient),
    })
}

fn main() -> ExitCode {
    keep_freed_memory();
    logging::init();
    let cli = Cli::parse();
    let training = cli.command.is_none();
    let result = match cli.command {
        Some(Command::Info { path, set }) => commands::info(&path, &set),
        Some(Command::Eval(args)) => commands::eval(&args),
        Some(Command::Synth(args)) => commands::synth(&args),
        Some(Command::Bench(args)) => bench::run(&args),
        Some(Command::Check(args)) => check::run(&args),
        Some(Command::Prune(args)) => prune::run(&args),
        Some(Command::Match(args)) => images::run_match(&args),
        Some(Command::Dump(args)) => images::run_dump(&args),
        Some(Command::PruneDatabase(args)) => colmap::run_prune_database(&args),
        Some(Command::ComparePoses(args)) => compare::run(&args),
        Some(Command::Export(args)) => export::run(&args),
        Some(Command::Summary { sweep_dir }) => summary::run(&sweep_dir),
        None => match &cli.run.experiment {
            Some(_) => commands::train(&cli.run),
            None => Err(anyhow::anyhow!(
                "no experiment file given (try `corrmoe-launch --help`)"
            )),
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let message = format!("{e:#}");
            eprintln!("error: {message}");
            supervise::leave_error(&message);
            if training && !restartable(&e) {
                ExitCode::from(supervise::EXIT_FATAL)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rank 0 of a world whose peer died sees the dead socket inside training (a `TrainError`
    /// under the launcher's context) or in its own rendezvous (a bare `DistError`): both restart;
    /// a configuration error does not.
    #[test]
    fn a_dead_peer_restarts_wherever_it_surfaced_and_bad_input_does_not() {
        let closed = || DistError::PeerClosed {
            rank: 0,
            peer: 1,
            op: "all-reduce",
        };
        let in_training = anyhow::Error::from(TrainError::Context {
            what: "iteration 9".into(),
            source: Box::new(closed().into()),
        })
        .context("training failed");
        assert!(restartable(&in_training));
        assert!(restartable(
            &anyhow::Error::from(closed()).context("rendezvous")
        ));
        let invalid = anyhow::Error::from(TrainError::Invalid("batch too small".into()));
        assert!(!restartable(&invalid));
    }
}
