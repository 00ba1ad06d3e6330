//! The one error type. Every variant names the experiment file, and all but the I/O and TOML
//! syntax ones name the dotted key, so a user can fix the config without reading code.

use std::path::{Path, PathBuf};

/// Why an experiment could not be loaded, validated or expanded.
///
/// `file` is the experiment file (or a `<...>` placeholder for configs built in memory);
/// `origin` says which layer supplied the offending value: `the file`, `environment variable
/// CORRMOE_...`, `--set ...`, `sweep member ...` or `default`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    #[error("{}: cannot read the experiment file", file.display())]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: invalid TOML: {message}", file.display())]
    Syntax { file: PathBuf, message: String },
    #[error("{}: cannot use override `{arg}` ({origin}): {reason}", file.display())]
    Override {
        file: PathBuf,
        origin: String,
        arg: String,
        reason: String,
    },
    #[error("{}: unknown key `{key}` ({origin}); known keys there: {}", file.display(), known.join(", "))]
    UnknownKey {
        file: PathBuf,
        key: String,
        origin: String,
        known: Vec<String>,
    },
    #[error("{}: `{key}` = {value} ({origin}): {reason}", file.display())]
    Invalid {
        file: PathBuf,
        key: String,
        value: String,
        origin: String,
        reason: String,
    },
    #[error("{}: sweep key `{key}`: {reason}", file.display())]
    Sweep {
        file: PathBuf,
        key: String,
        reason: String,
    },
}

impl ConfigError {
    /// The dotted key at fault, when there is one.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Read { .. } | ConfigError::Syntax { .. } => None,
            ConfigError::Override { arg, .. } => Some(arg.split('=').next().unwrap_or(arg).trim()),
            ConfigError::UnknownKey { key, .. }
            | ConfigError::Invalid { key, .. }
            | ConfigError::Sweep { key, .. } => Some(key),
        }
    }

    /// The experiment file the error belongs to.
    pub fn file(&self) -> &Path {
        match self {
            ConfigError::Read { file, .. }
            | ConfigError::Syntax { file, .. }
            | ConfigError::Override { file, .. }
            | ConfigError::UnknownKey { file, .. }
            | ConfigError::Invalid { file, .. }
            | ConfigError::Sweep { file, .. } => file,
        }
    }

    /// Re-labels errors raised without a file (e.g. by [`crate::SweepConfig::expand`]).
    pub(crate) fn in_file(mut self, path: &Path) -> Self {
        match &mut self {
            ConfigError::Read { file, .. }
            | ConfigError::Syntax { file, .. }
            | ConfigError::Override { file, .. }
            | ConfigError::UnknownKey { file, .. }
            | ConfigError::Invalid { file, .. }
            | ConfigError::Sweep { file, .. } => *file = path.to_path_buf(),
        }
        self
    }
}

/// Placeholder `file` for configs that were not read from a file.
pub(crate) const IN_MEMORY: &str = "<in-memory config>";
