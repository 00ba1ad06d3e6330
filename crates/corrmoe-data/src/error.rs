//! One error type for the crate. Every data error names the file (or `<memory>` for an
//! in-memory set), and where it concerns one pair, the pair index and the HDF5 group, so a bad
//! pair in a 500k-pair training dump can be found without a debugger.

use std::path::PathBuf;

/// Errors of reading, writing, generating and batching two-view data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{}: no such file", file.display())]
    NotFound { file: PathBuf },
    #[error("{}: cannot open as an HDF5 dump", file.display())]
    Open {
        file: PathBuf,
        #[source]
        source: hdf5::Error,
    },
    #[error("{}: missing group `{group}`", file.display())]
    MissingGroup { file: PathBuf, group: &'static str },
    #[error("{}: group `{group}` holds {found} datasets but `xs` holds {expected}", file.display())]
    CountMismatch {
        file: PathBuf,
        group: &'static str,
        found: usize,
        expected: usize,
    },
    #[error("{}: pair {pair}: missing dataset `{group}/{pair}`", file.display())]
    MissingDataset {
        file: PathBuf,
        pair: usize,
        group: &'static str,
    },
    #[error("{}: pair {pair}: `{group}/{pair}` has shape {found:?}, expected {expected}", file.display())]
    Shape {
        file: PathBuf,
        pair: usize,
        group: &'static str,
        found: Vec<usize>,
        expected: String,
    },
    #[error("{}: pair {pair}: `{group}/{pair}` holds the non-finite value {value} at element {element}", file.display())]
    NonFinite {
        file: PathBuf,
        pair: usize,
        group: &'static str,
        element: usize,
        value: f32,
    },
    #[error("{}: pair {pair}: only {n} correspondences, fewer than the required {min}", file.display())]
    TooFewPoints {
        file: PathBuf,
        pair: usize,
        n: usize,
        min: usize,
    },
    #[error("{}: pair {pair}: reading `{group}/{pair}` failed", file.display())]
    Read {
        file: PathBuf,
        pair: usize,
        group: &'static str,
        #[source]
        source: hdf5::Error,
    },
    #[error("{}: reading `{name}` failed: {reason}", file.display())]
    Names {
        file: PathBuf,
        name: &'static str,
        reason: String,
    },
    #[error("{}: pair {pair} is out of range: the set holds {len} pairs", file.display())]
    OutOfRange {
        file: PathBuf,
        pair: usize,
        len: usize,
    },
    #[error("{}: pair {pair}: {reason}", file.display())]
    InvalidPair {
        file: PathBuf,
        pair: usize,
        reason: String,
    },
    #[error("{}: writing {what} failed", file.display())]
    Write {
        file: PathBuf,
        what: String,
        #[source]
        source: hdf5::Error,
    },
    #[error("{}", file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {reason}", file.display())]
    Reconstruction { file: PathBuf, reason: String },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("cannot start the prefetch thread: {0}")]
    Spawn(#[source] std::io::Error),
    #[error("the prefetch thread stopped without reporting an error (it panicked)")]
    WorkerStopped,
}

/// Shorthand for results of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
