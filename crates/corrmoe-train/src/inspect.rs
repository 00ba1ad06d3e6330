//! Looking into checkpoints: the model they hold and a digest of its parameters, so two runs
//! (or a resumed and an uninterrupted one) can be compared by one line.

use std::path::Path;

use burn::prelude::*;
use corrmoe_config::Experiment;
use corrmoe_model::CorrMoe;

use crate::checkpoint;
pub use crate::digest::{param_digest, param_values};
use crate::error::{Context, Result};
use crate::state::{TrainerState, load_model};

/// The trainer state and the model of a checkpoint file, built on `device`.
pub fn load_checkpoint_model(file: &Path, device: &Device) -> Result<(TrainerState, CorrMoe)> {
    let ck = checkpoint::load::<TrainerState>(file)?;
    let exp = Experiment::from_toml_str(&ck.state.config)
        .with_context(|| format!("{}: stored configuration", file.display()))?;
    let model = CorrMoe::new(&exp.model, device);
    let model = load_model(
        model,
        ck.section("model").context("checkpoint has no model")?,
        file,
    )?;
    Ok((ck.state, model))
}
