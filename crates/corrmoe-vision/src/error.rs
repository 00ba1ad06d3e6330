//! Errors that name the image or value they concern.

use std::path::PathBuf;

pub type Result<T> = std::result::Result<T, VisionError>;

#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("{}: no such file", file.display())]
    Missing { file: PathBuf },
    #[error("{}: not an image OpenCV can read (PNG, JPEG, TIFF, ...)", file.display())]
    Unreadable { file: PathBuf },
    #[error("{}: SIFT found no features in this image", file.display())]
    NoFeatures { file: PathBuf },
    #[error("{what}")]
    OpenCv {
        what: String,
        #[source]
        source: opencv::Error,
    },
}

/// Wraps OpenCV's error with what was being done.
pub(crate) fn cv(what: impl FnOnce() -> String) -> impl FnOnce(opencv::Error) -> VisionError {
    move |source| VisionError::OpenCv {
        what: what(),
        source,
    }
}
