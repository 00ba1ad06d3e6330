//! Which image pairs a dump holds.

use rand::seq::SliceRandom;

use super::Reconstruction;
use crate::rng::{Purpose, keyed};

/// Every `i < j` whose relative rotation lies in `rotation_deg`, whose views share at least
/// `min_covisible` 3D points (where the reconstruction knows them) and whose baseline is not
/// degenerate (`‖dt‖ > 1e-5`, OANet's test); of those, a seeded sample of at most `pairs`.
#[derive(Debug, Clone, PartialEq)]
pub struct PairSelection {
    pub rotation_deg: (f64, f64),
    pub min_covisible: usize,
    pub pairs: usize,
    pub seed: u64,
}

impl Reconstruction {
    /// The chosen pairs, in `(i, j)` order.
    pub fn select_pairs(&self, s: &PairSelection) -> Vec<(usize, usize)> {
        let n = self.views.len();
        let mut chosen: Vec<(usize, usize)> = (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .filter(|&(i, j)| {
                let (dr, dt) = self.relative_pose(i, j);
                let angle = ((dr.trace() - 1.0) / 2.0)
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees();
                let covisible = !self.has_points || self.covisible(i, j) >= s.min_covisible;
                (s.rotation_deg.0..=s.rotation_deg.1).contains(&angle)
                    && covisible
                    && dt.norm() > 1e-5
            })
            .collect();
        if chosen.len() > s.pairs {
            chosen.shuffle(&mut keyed(Purpose::Pairs, s.seed, 0, 0));
            chosen.truncate(s.pairs);
            chosen.sort_unstable();
        }
        chosen
    }
}
