//! The result as JSON, written atomically.

use std::fs;
use std::path::Path;

use super::Evaluation;
use crate::error::{Context, Result, TrainError};

impl Evaluation {
    /// Writes the JSON atomically: a temporary file in the same directory, fsync, rename over
    /// `path`, fsync of the directory. A reader (or a crash) never sees a half-written result;
    /// on failure the temporary file is removed.
    pub fn write_json(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut text =
            serde_json::to_string_pretty(self).context("serialising the evaluation result")?;
        text.push('\n');
        corrmoe_data::write_atomic(path, text.as_bytes())
            .map_err(TrainError::io("writing the evaluation result to", path))
    }

    /// Reads a result written by [`Self::write_json`].
    pub fn read_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = fs::read_to_string(path)
            .map_err(TrainError::io("reading the evaluation result", path))?;
        serde_json::from_str(&text)
            .with_context(|| format!("parsing the evaluation result {}", path.display()))
    }
}
