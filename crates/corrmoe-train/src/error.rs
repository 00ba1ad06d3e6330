//! The crate's one error type. Each variant says only its own part and `source()` gives the
//! rest, so `{:#}` of an `anyhow::Error` holding it (what the launcher prints) reads
//! `context: cause: its cause`, and a caller can still match the cause under the context layers
//! ([`TrainError::root`]).

use std::fmt::Display;
use std::path::{Path, PathBuf};

use corrmoe_config::ConfigError;
use corrmoe_data::DataError;
use corrmoe_dist::{DistError, ReadBack};

use crate::checkpoint::CheckpointError;
use crate::run_lock::LOCK_FILE;

pub type Result<T, E = TrainError> = std::result::Result<T, E>;

/// What went wrong while training, evaluating, pruning or exporting.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Dist(#[from] DistError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// Float values that could not be read back from the device.
    #[error(transparent)]
    ReadBack(#[from] ReadBack),
    /// Integer values (the network's indices) that could not be read back from the device.
    #[error("reading indices back from the device")]
    Indices(#[source] burn::tensor::DataError),
    /// A file or directory of a run, an evaluation or a model (io::Error names none itself).
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done: `reading`, `creating run directory`, ...
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error(transparent)]
    Safetensors(#[from] safetensors::SafeTensorError),
    /// burn's safetensors store, collecting or applying a model's tensors.
    #[error(transparent)]
    Store(#[from] burn::store::SafetensorsStoreError),
    /// burn's record of a model (a checkpoint's model section).
    #[error(transparent)]
    Record(#[from] burn::store::RecordError),
    /// A number stored as text (a checkpoint's RNG position, a file's iteration).
    #[error(transparent)]
    Number(#[from] std::num::ParseIntError),
    /// Another process owns the run directory.
    #[error(
        "{}: run directory is in use by {holder} ({LOCK_FILE} is locked); wait for that run to \
         end or stop it, or choose another run.dir",
        dir.display()
    )]
    Locked { dir: PathBuf, holder: String },
    /// `dist.check_params_every` found a replica whose parameters are not rank 0's.
    #[error(
        "iteration {iteration}: the parameters of rank {rank} differ from rank 0's \
         (dist.check_params_every); replicas have diverged"
    )]
    Diverged { iteration: u64, rank: usize },
    /// A TensorBoard event file that failed earlier (and may end in a partial record).
    #[error("TensorBoard event file {}: logging stopped after an earlier write error", path.display())]
    LoggingStopped { path: PathBuf },
    /// Input that does not fit: a shape, key, name, size or section that is wrong or missing.
    #[error("{0}")]
    Invalid(String),
    /// What was being done (a pair, a file, an iteration) when `source` happened.
    #[error("{what}")]
    Context {
        what: String,
        #[source]
        source: Box<TrainError>,
    },
}

impl TrainError {
    /// The error under the [`TrainError::Context`] layers.
    pub fn root(&self) -> &TrainError {
        match self {
            TrainError::Context { source, .. } => source.root(),
            e => e,
        }
    }

    /// Whether a restart can cure it: a peer died, hung or was slow ([`DistError::is_transient`]);
    /// anything else would happen again.
    pub fn is_transient(&self) -> bool {
        matches!(self.root(), TrainError::Dist(e) if e.is_transient())
    }

    /// For `map_err`: an I/O error while doing `action` to `path`.
    pub(crate) fn io<'a>(
        action: &'static str,
        path: &'a Path,
    ) -> impl FnOnce(std::io::Error) -> TrainError + 'a {
        move |source| TrainError::Io {
            action,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// anyhow's `.context(..)` and `.with_context(|| ..)` for this crate: an error gains a
/// [`TrainError::Context`] layer; a missing value becomes [`TrainError::Invalid`] saying what is
/// missing.
pub trait Context<T> {
    fn context(self, what: impl Display) -> Result<T>;
    fn with_context<C: Display>(self, what: impl FnOnce() -> C) -> Result<T>;
}

impl<T, E: Into<TrainError>> Context<T> for std::result::Result<T, E> {
    fn context(self, what: impl Display) -> Result<T> {
        self.with_context(|| what)
    }

    fn with_context<C: Display>(self, what: impl FnOnce() -> C) -> Result<T> {
        self.map_err(|e| TrainError::Context {
            what: what().to_string(),
            source: Box::new(e.into()),
        })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, what: impl Display) -> Result<T> {
        self.with_context(|| what)
    }

    fn with_context<C: Display>(self, what: impl FnOnce() -> C) -> Result<T> {
        self.ok_or_else(|| TrainError::Invalid(what().to_string()))
    }
}

/// anyhow's `ensure!` for input that does not fit: [`TrainError::Invalid`] unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($message:tt)+) => {
        if !$cond {
            return Err($crate::error::TrainError::Invalid(format!($($message)+)));
        }
    };
}
pub(crate) use ensure;

#[cfg(test)]
mod tests {
    use super::*;

    fn peer_closed() -> DistError {
        DistError::PeerClosed {
            rank: 1,
            peer: 0,
            op: "all-reduce",
        }
    }

    /// The launcher restarts a worker on a transient error however deep the context put it.
    #[test]
    fn a_transient_dist_error_stays_transient_under_context() {
        let e: Result<()> = Err(peer_closed()).context("iteration 7");
        let e = e.context("training").unwrap_err();
        assert!(e.is_transient());
        let out_of_step = DistError::OutOfStep {
            rank: 1,
            peer: 0,
            op: "all-reduce",
            detail: "sizes differ".into(),
        };
        assert!(!TrainError::from(out_of_step).is_transient());
        assert!(!TrainError::Invalid("x".into()).is_transient());
    }

    /// Each layer shows its own message once; the chain is the context, then the cause.
    #[test]
    fn each_layer_says_only_its_own_part() {
        let e = Err::<(), _>(peer_closed())
            .context("iteration 7")
            .unwrap_err();
        assert_eq!(e.to_string(), "iteration 7");
        let cause = std::error::Error::source(&e).unwrap();
        assert_eq!(
            cause.to_string(),
            "rank 1: all-reduce: rank 0 closed the connection (did it exit?)"
        );
        assert!(std::error::Error::source(cause).is_none());
    }
}
