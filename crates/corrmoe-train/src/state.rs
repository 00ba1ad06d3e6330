//! What a checkpoint holds besides the records: the trainer's state in its header, and the model
//! section's format (burn's record bytes), shared by the session that writes and resumes
//! checkpoints and by [`crate::inspect`], which reads them.

use std::path::Path;

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use corrmoe_data::LoaderState;
use corrmoe_model::CorrMoe;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Context, Result};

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
    pub(crate) fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }
    pub(crate) fn restore(&self) -> Result<ChaCha8Rng> {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_word_pos(
            self.word_pos
                .parse()
                .context("checkpoint rng word position")?,
        );
        Ok(rng)
    }
}

/// Apply a model section of a checkpoint.
pub fn load_model(model: CorrMoe, bytes: &[u8], path: &Path) -> Result<CorrMoe> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .with_context(|| format!("{}: model record", path.display()))?;
    model
        .try_load_record(record)
        .with_context(|| format!("{}: model does not match the configuration", path.display()))
}
