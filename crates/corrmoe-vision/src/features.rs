//! SIFT keypoints and descriptors, as OANet's `extract_feature.py` computes them.

use std::path::Path;

use opencv::core::{Mat, Ptr, Vector};
use opencv::features2d::SIFT;
use opencv::imgcodecs;
use opencv::prelude::*;

use crate::error::{Result, VisionError, cv};

/// One keypoint in pixels (OpenCV's convention: origin at the top-left pixel's centre).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    /// Diameter of the described region (px).
    pub size: f32,
    /// Orientation in degrees.
    pub angle: f32,
}

/// The features of one image.
pub struct Features {
    pub keypoints: Vec<Keypoint>,
    /// One 128-float row per keypoint.
    pub(crate) descriptors: Mat,
    /// Image width and height in pixels.
    pub size: (u32, u32),
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// The descriptors as bytes, one row of 128 per keypoint (COLMAP's layout). OpenCV's SIFT
    /// values are whole numbers in 0..=255 held as floats, so the bytes lose nothing.
    pub fn descriptor_bytes(&self) -> Result<Vec<u8>> {
        let values = self
            .descriptors
            .data_typed::<f32>()
            .map_err(cv(|| "reading SIFT descriptors".to_string()))?;
        Ok(values
            .iter()
            .map(|v| v.round().clamp(0.0, 255.0) as u8)
            .collect())
    }
}

/// SIFT settings: the dumps' (OANet: 2,000 features, contrast threshold 1e-5, OpenCV's defaults
/// otherwise), so that a model meets at inference the matches it was trained on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sift {
    pub features: usize,
    pub contrast_threshold: f64,
}

impl Default for Sift {
    fn default() -> Self {
        Self {
            features: 2000,
            contrast_threshold: 1e-5,
        }
    }
}

impl Sift {
    /// Detects and describes the features of the image at `path` (read in colour, as
    /// `cv2.imread` does; SIFT works on its grey levels).
    pub fn detect(&self, path: &Path) -> Result<Features> {
        let image = read(path)?;
        let size = (image.cols() as u32, image.rows() as u32);
        let at = || format!("{}: SIFT", path.display());
        let mut sift: Ptr<SIFT> = SIFT::create(
            i32::try_from(self.features).unwrap_or(i32::MAX),
            3,
            self.contrast_threshold,
            10.0,
            1.6,
        )
        .map_err(cv(at))?;
        let mut keypoints = Vector::new();
        let mut descriptors = Mat::default();
        sift.detect_and_compute(
            &image,
            &opencv::core::no_array(),
            &mut keypoints,
            &mut descriptors,
            false,
        )
        .map_err(cv(at))?;
        if keypoints.is_empty() {
            return Err(VisionError::NoFeatures {
                file: path.to_path_buf(),
            });
        }
        let keypoints = keypoints
            .iter()
            .map(|k| Keypoint {
                x: k.pt().x,
                y: k.pt().y,
                size: k.size(),
                angle: k.angle(),
            })
            .collect();
        Ok(Features {
            keypoints,
            descriptors,
            size,
        })
    }
}

/// The image in colour (BGR); a missing or undecodable file is named.
pub(crate) fn read(path: &Path) -> Result<Mat> {
    if !path.is_file() {
        return Err(VisionError::Missing {
            file: path.to_path_buf(),
        });
    }
    let image = imgcodecs::imread(path, imgcodecs::IMREAD_COLOR)
        .map_err(cv(|| format!("{}: reading", path.display())))?;
    if image.empty() {
        return Err(VisionError::Unreadable {
            file: path.to_path_buf(),
        });
    }
    Ok(image)
}
