//! The training loop, in torchtitan's shape: [`train`] sets up a [`Session`] (model, optimizer
//! state, data and schedules, resumed from the latest checkpoint if asked) and calls
//! [`Session::step`]; the components after it decide themselves when they act: the
//! [`StepLogger`], the [`Validator`], the replica check and the [`Checkpointer`].

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use corrmoe_config::Experiment;
use corrmoe_dist::Collective;

use crate::checkpointer::Checkpointer;
use crate::error::Result;
use crate::logger::StepLogger;
use crate::replicas::check_replicas;
pub use crate::session::Resume;
use crate::session::Session;
use crate::validator::{VAL_METRICS, Validator};

/// How a worker runs: resume or start, its collective, and the stop request (signals).
pub struct TrainOptions {
    pub resume: Resume,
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

/// Run (or resume) the training described by `exp`; returns after the last iteration or after a
/// requested stop, each with a checkpoint written.
pub fn train(exp: &Experiment, opts: TrainOptions) -> Result<TrainOutcome> {
    let mut s = Session::start(exp, opts.resume, opts.collective, opts.stop)?;
    let mut logger = StepLogger::new(&s, &VAL_METRICS.map(|(tag, _)| tag))?;
    let validator = Validator::new(&s)?;
    let mut checkpointer = Checkpointer::new(&s);
    while s.state().iteration < s.stop_at() {
        let stepped = s.step()?;
        logger.log(&s, &stepped)?;
        let (tb, progress) = logger.outputs();
        if let Some(metric) = validator.validate(&mut s, tb, progress)? {
            checkpointer.keep_if_best(&mut s, metric)?;
        }
        check_replicas(&mut s)?;
        checkpointer.save_if_due(&mut s, stepped.report.stop)?;
        if stepped.report.stop && s.state().iteration < s.stop_at() {
            if s.rank() == 0 {
                tracing::info!(
                    "stop requested; checkpoint written at iteration {}",
                    s.state().iteration
                );
            }
            break;
        }
    }
    Ok(TrainOutcome {
        run_dir: s.exp().run.dir.clone(),
        rank: s.rank(),
        iteration: s.state().iteration,
        interrupted: s.state().iteration < s.exp().train.iterations,
        last_checkpoint: checkpointer.last,
    })
}
