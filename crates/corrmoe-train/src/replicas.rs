//! `dist.check_params_every`: every rank compares the digest of its parameters (running
//! statistics included) with rank 0's, and all stop together when a replica has diverged.

use crate::digest::param_digest;
use crate::error::{Result, TrainError};
use crate::session::Session;

/// When due, the comparison; an error names the first rank whose parameters differ.
pub fn check_replicas(s: &mut Session) -> Result<()> {
    let (every, iteration) = (s.exp().dist.check_params_every, s.state().iteration);
    if every == 0 || s.world() == 1 || iteration % every != 0 {
        return Ok(());
    }
    let mine = param_digest(s.model());
    let collective = s.collective_mut();
    let reference = collective.broadcast_bytes(0, mine.clone().into_bytes())?;
    let same = u8::from(reference == mine.as_bytes());
    // Every rank learns every verdict, so all stop together.
    let verdicts: Vec<u8> = (0..collective.world_size())
        .map(|r| collective.broadcast_bytes(r, vec![same]).map(|v| v[0]))
        .collect::<Result<_, _>>()?;
    if let Some(bad) = verdicts.iter().position(|&v| v == 0) {
        return Err(TrainError::Diverged {
            iteration,
            rank: bad,
        });
    }
    if s.rank() == 0 {
        tracing::info!(
            "parameters identical on all {} ranks at iteration {iteration}",
            s.world()
        );
    }
    Ok(())
}
