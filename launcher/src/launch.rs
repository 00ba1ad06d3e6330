//! `corrmoe-launch <experiment>`: from the command line to training workers.
//!
//! The process model is torchrun's. A plain start (or `--nproc-per-node`/`--nnodes`) makes this
//! process the launcher of one worker per GPU of the node ([`corrmoe_dist::Mode::Spawn`]); the
//! workers are this same executable with the same arguments and the rank variables
//! (`RANK`, `LOCAL_RANK`, `WORLD_SIZE`, `MASTER_ADDR`, `MASTER_PORT`) that make them run
//! in-process ([`corrmoe_dist::Mode::InProcess`]), exactly as under torchrun or `srun`. A world of
//! one runs in this process without a rendezvous.

use std::ffi::OsString;
use std::net::TcpListener;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use corrmoe_config::{DeviceSpec, Experiment};
use corrmoe_dist::{
    LaunchFlags, LaunchPlan, Mode, RendezvousConfig, Solo, Transport, WorkerRank, plan_launch,
};
use corrmoe_train::run_lock::{OWNER_VAR, RunLock};
use corrmoe_train::trainer::{Resume, TrainOptions, TrainOutcome, train};

use crate::RunArgs;
use crate::supervise::{WorkerSpec, describe, supervise};

/// Where this node sits in a multi-process run (torchrun's flags, in its spellings with `-` or
/// `_`; the environment of torchrun or SLURM fills in what is not given).
#[derive(Args, Clone, Debug, Default)]
pub struct LaunchArgs {
    /// Number of machines.
    #[arg(long, alias = "nnodes")]
    pub nnodes: Option<usize>,
    /// This machine's index, `0..nnodes`.
    #[arg(long, alias = "node_rank")]
    pub node_rank: Option<usize>,
    /// Address of the machine of rank 0 (hosts the rendezvous store).
    #[arg(long, alias = "master_addr")]
    pub master_addr: Option<String>,
    /// Port of the rendezvous store.
    #[arg(long, alias = "master_port")]
    pub master_port: Option<u16>,
    /// Workers on this machine: a number, or `auto` (one per visible GPU, 1 on CPU; the default
    /// unless `dist.nproc_per_node` says otherwise).
    #[arg(long, alias = "nproc_per_node", value_parser = parse_nproc)]
    pub nproc_per_node: Option<Nproc>,
}

/// `--nproc-per-node`: a count, or `auto`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Nproc {
    Auto,
    Count(usize),
}

fn parse_nproc(s: &str) -> Result<Nproc, String> {
    match s {
        "auto" => Ok(Nproc::Auto),
        n => n
            .parse()
            .map(Nproc::Count)
            .map_err(|_| format!("{n:?} is neither a number of workers nor `auto`")),
    }
}

impl LaunchArgs {
    fn flags(&self, auto: usize) -> LaunchFlags {
        LaunchFlags {
            nnodes: self.nnodes,
            node_rank: self.node_rank,
            master_addr: self.master_addr.clone(),
            master_port: self.master_port,
            nproc_per_node: self.nproc_per_node.map(|n| match n {
                Nproc::Auto => auto,
                Nproc::Count(n) => n,
            }),
        }
    }
}

/// SIGTERM (SLURM's warning before the kill), SIGUSR1 and Ctrl-C (SIGINT) set the returned flag:
/// the run writes a checkpoint at the end of its step and exits 0. A second Ctrl-C ends the
/// process at once (exit status 130); a launcher's workers, whose parent-death signal is SIGKILL,
/// go with it.
pub fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    use signal_hook::consts::{SIGINT, SIGTERM, SIGUSR1};
    let stop = Arc::new(AtomicBool::new(false));
    // Registered first, so it sees the flag as it was before this signal set it.
    signal_hook::flag::register_conditional_shutdown(SIGINT, 130, Arc::clone(&stop))
        .context("installing signal handlers")?;
    for sig in [SIGINT, SIGTERM, SIGUSR1] {
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .context("installing signal handlers")?;
    }
    Ok(stop)
}

/// Trains `exp` as `args` asks: in this process, as one worker of a group, or as the launcher of
/// this node's workers. `None` when this process was a launcher (the workers report).
pub fn run(
    exp: &Experiment,
    args: &RunArgs,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<Option<TrainOutcome>> {
    let spec = exp.run.device_spec()?;
    let gpus = match spec {
        DeviceSpec::Cpu | DeviceSpec::Wgpu => 1,
        DeviceSpec::Cuda(first) => corrmoe_dist::visible_gpus().saturating_sub(first).max(1),
    };
    let default_nproc = exp.dist.nproc_per_node.unwrap_or(gpus);
    let env = |k: &str| std::env::var(k).ok();
    let flags = args.launch.flags(gpus);
    let mut plan = plan_launch(&flags, env, default_nproc)?;
    match plan.mode {
        Mode::InProcess => {
            // Under torchrun or srun rank 0 owns the run; under our launcher, the launcher does.
            let _lock = (plan.workers[0].rank == 0 && env(OWNER_VAR).is_none())
                .then(|| RunLock::acquire(&exp.run.dir))
                .transpose()?;
            // Where the world came from: what a user checks first when ranks do not meet.
            if plan.workers[0].rank == 0 && env(OWNER_VAR).is_none() {
                tracing::info!(
                    "world size {} from {}, store at {}",
                    plan.world_size,
                    plan.source,
                    plan.master()
                );
            }
            // A group torchrun restarted continues from the latest checkpoint.
            let restarted = env("TORCHELASTIC_RESTART_COUNT").is_some_and(|n| n.trim() != "0");
            let resume = match args.resume() {
                Resume::No if restarted => Resume::Latest,
                r => r,
            };
            worker(exp, resume, &plan, plan.workers[0], stop).map(Some)
        }
        Mode::Spawn if plan.world_size == 1 && flags.nproc_per_node.is_none() => {
            let _lock = RunLock::acquire(&exp.run.dir)?;
            let opts = TrainOptions {
                resume: args.resume(),
                collective: Box::new(Solo),
                stop,
            };
            Ok(Some(train(exp, opts)?))
        }
        Mode::Spawn => {
            let _lock = (plan.node_rank == 0)
                .then(|| RunLock::acquire(&exp.run.dir))
                .transpose()?;
            if plan.nnodes == 1 && args.launch.master_port.is_none() && env("MASTER_PORT").is_none()
            {
                plan.master_port = free_port()?;
            }
            tracing::info!(
                "{} workers on this node (node {} of {}), world size {}, store at {}",
                plan.workers.len(),
                plan.node_rank,
                plan.nnodes,
                plan.world_size,
                plan.master()
            );
            let worker = WorkerSpec {
                restart_args: vec!["--resume".into()],
                env: vec![(OWNER_VAR.into(), std::process::id().to_string().into())],
                stop,
                ..WorkerSpec::current_exe(worker_args(args))?
            };
            let log = exp
                .run
                .dir
                .join(format!("launcher-node{}.log", plan.node_rank));
            let ended = supervise(&worker, &plan, exp.dist.max_restarts, &log)?;
            if !ended.status.success() {
                match ended.error {
                    Some(error) => bail!("training failed: {error} (log: {})", log.display()),
                    None => bail!(
                        "training failed: a worker {}; see {}",
                        describe(ended.status),
                        log.display()
                    ),
                }
            }
            Ok(None)
        }
    }
}

/// One rank: its GPU (`run.device` shifted by the local rank), the rendezvous, the collective
/// (NCCL on CUDA, even in a world of one; the TCP ring on CPU), then the training loop.
fn worker(
    exp: &Experiment,
    resume: Resume,
    plan: &LaunchPlan,
    me: WorkerRank,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<TrainOutcome> {
    let device = exp.run.device_spec()?.for_local_rank(me.local_rank);
    let mut exp = exp.clone();
    exp.run.device = device.to_string();
    let rendezvous = RendezvousConfig::for_worker(
        plan,
        &me,
        Duration::from_secs(exp.dist.rendezvous_timeout_s),
    );
    let timeout = Duration::from_secs(exp.dist.collective_timeout_s);
    let transport = match device {
        #[cfg(feature = "cuda")]
        DeviceSpec::Cuda(device_index) => Transport::Nccl { device_index },
        // (without CUDA a `cuda` device fails when the model is built, with its own message)
        _ => Transport::Tcp,
    };
    let collective = corrmoe_dist::connect(rendezvous, transport, timeout)?;
    let options = TrainOptions {
        resume,
        collective,
        stop,
    };
    Ok(train(&exp, options)?)
}

/// The worker's command line: the launcher's, less the flags that would make it a launcher.
fn worker_args(args: &RunArgs) -> Vec<OsString> {
    let mut out: Vec<OsString> = vec![args.experiment.clone().expect("checked").into()];
    out.extend(args.overrides_as_args());
    out.extend(args.resume_as_arg());
    out
}

/// A port free on this machine now, for a single-node run's store (as torchrun's standalone
/// mode does), so that two runs on one machine do not collide.
fn free_port() -> anyhow::Result<u16> {
    let listener = TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(listener.local_addr()?.port())
}
