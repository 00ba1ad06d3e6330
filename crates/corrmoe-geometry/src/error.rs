use thiserror::Error;

/// Errors of the geometry routines.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GeometryError {
    /// The two point lists (or a point list and its mask) differ in length.
    #[error("length mismatch: {what} has {got} entries, expected {expected}")]
    LengthMismatch {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    /// Fewer correspondences than the estimator needs.
    #[error("need at least {needed} correspondences, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    /// The input matrix or points contain NaN or infinity.
    #[error("non-finite input")]
    NonFinite,
    /// A weight is negative or not finite.
    #[error("weight {index} is {value}; weights are finite and non-negative")]
    InvalidWeight { index: usize, value: f64 },
    /// No model could be found (every sample was degenerate).
    #[error("no model found")]
    NoModel,
}
