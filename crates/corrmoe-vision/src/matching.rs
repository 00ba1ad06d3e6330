//! Nearest-neighbour matching as OANet's `feature_match.py` does it: every keypoint of image 1
//! is matched to its nearest descriptor in image 2 (L2), with Lowe's ratio and the mutual check
//! kept as side information, not used as filters.

use opencv::core::{DMatch, Vector};
use opencv::features2d::BFMatcher;
use opencv::prelude::*;

use crate::error::{Result, cv};
use crate::features::Features;

/// One correspondence per keypoint of image 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Matches {
    /// Index into image 2's keypoints of each image-1 keypoint's nearest neighbour.
    pub nearest: Vec<usize>,
    /// `d1 / d2`: the nearest over the second-nearest descriptor distance (1 where image 2 has
    /// a single keypoint).
    pub ratio: Vec<f32>,
    /// Image-1 keypoint `i` is also the nearest neighbour of `nearest[i]` in image 1.
    pub mutual: Vec<bool>,
}

impl Matches {
    pub fn len(&self) -> usize {
        self.nearest.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nearest.is_empty()
    }

    /// `[x1, y1, x2, y2]` in pixels of each correspondence between `a` and `b`.
    pub fn pixels(&self, a: &Features, b: &Features) -> Vec<[f32; 4]> {
        a.keypoints
            .iter()
            .zip(&self.nearest)
            .map(|(p, &j)| [p.x, p.y, b.keypoints[j].x, b.keypoints[j].y])
            .collect()
    }
}

/// Brute-force L2 nearest neighbours from `a` to `b` (and back, for the mutual check).
pub fn nearest_neighbours(a: &Features, b: &Features) -> Result<Matches> {
    let at = || "matching descriptors".to_string();
    let matcher = BFMatcher::new(opencv::core::NORM_L2, false).map_err(cv(at))?;
    let knn = |query: &Features, train: &Features, k: i32| -> Result<Vector<Vector<DMatch>>> {
        let mut out = Vector::new();
        matcher
            .knn_train_match(
                &query.descriptors,
                &train.descriptors,
                &mut out,
                k,
                &opencv::core::no_array(),
                false,
            )
            .map_err(cv(at))?;
        Ok(out)
    };
    let forward = knn(a, b, 2)?;
    let backward = knn(b, a, 1)?;
    // The image-1 keypoint nearest to each keypoint of image 2.
    let back: Vec<usize> = backward
        .iter()
        .map(|m| m.get(0).map_or(usize::MAX, |d| d.train_idx as usize))
        .collect();
    let mut matches = Matches {
        nearest: Vec::with_capacity(a.len()),
        ratio: Vec::with_capacity(a.len()),
        mutual: Vec::with_capacity(a.len()),
    };
    for (i, m) in forward.iter().enumerate() {
        let first = m.get(0).map_err(cv(at))?;
        let j = first.train_idx as usize;
        let ratio = match m.get(1) {
            Ok(second) => first.distance / second.distance.max(1e-10),
            Err(_) => 1.0,
        };
        matches.nearest.push(j);
        matches.ratio.push(ratio);
        matches.mutual.push(back[j] == i);
    }
    Ok(matches)
}
