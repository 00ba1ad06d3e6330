//! Writes a run's checkpoints when they are due: every `train.checkpoint_every` steps, at the
//! last step and when a stop was requested (every rank takes part: rank 0 gathers the RNG
//! positions and writes); and the model of the best validation to `best.corrmoe`.

use std::path::PathBuf;

use crate::checkpoint::Checkpoints;
use crate::error::Result;
use crate::session::Session;

pub struct Checkpointer {
    checkpoints: Checkpoints,
    every: u64,
    /// The newest checkpoint of this run.
    pub last: Option<PathBuf>,
}

impl Checkpointer {
    pub fn new(s: &Session) -> Self {
        let t = &s.exp().train;
        Self {
            checkpoints: Checkpoints::new(&s.exp().run.dir, t.keep_last),
            every: t.checkpoint_every.max(1),
            last: s.resumed_from().map(PathBuf::from),
        }
    }

    pub fn save_if_due(&mut self, s: &mut Session, stop: bool) -> Result<()> {
        if !s.due(self.every) && !stop {
            return Ok(());
        }
        s.snapshot();
        s.gather_rng_states()?;
        if s.rank() == 0 {
            let sections = s.sections()?;
            let refs = borrowed(&sections);
            self.last = Some(
                self.checkpoints
                    .save(s.state().iteration, s.state(), &refs)?,
            );
        }
        s.collective_mut().barrier()?;
        Ok(())
    }

    /// On rank 0 after a validation: `metric` better than the best so far writes `best.corrmoe`.
    pub fn keep_if_best(&mut self, s: &mut Session, metric: f64) -> Result<()> {
        if s.state().best.is_some_and(|(best, _)| metric <= best) {
            return Ok(());
        }
        s.set_best(metric);
        s.snapshot();
        let sections = s.sections()?;
        self.checkpoints
            .save_best(s.state(), &borrowed(&sections))?;
        tracing::info!(
            "new best {} = {metric:.2} at iteration {}",
            s.exp().train.select_metric,
            s.state().iteration
        );
        Ok(())
    }
}

/// The sections as [`Checkpoints`] takes them.
fn borrowed<'a>(sections: &'a [(&'static str, Vec<u8>)]) -> Vec<(&'a str, &'a [u8])> {
    sections.iter().map(|(n, b)| (*n, &b[..])).collect()
}
