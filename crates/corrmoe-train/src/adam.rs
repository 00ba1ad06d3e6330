//! Adam (Kingma & Ba 2015) on the gradient buckets of [`crate::grads::Buckets`].
//!
//! The moments are flat tensors, one per bucket, on the worker's device: a step is a few fused
//! element-wise kernels over the buckets instead of a dozen per parameter, and the state is saved
//! and restored on a device the caller names (burn's optimizer record loads onto the default
//! device, which is CUDA in a CUDA build, even for a CPU run). The update is burn's `Adam`'s:
//! `m / (1 - b1^t) / (sqrt(v / (1 - b2^t)) + eps)`.

use burn::prelude::*;

use crate::device::to_host;
use crate::error::{Context, Result, ensure};

const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;

pub struct Adam {
    epsilon: f32,
    /// Steps taken.
    time: u64,
    /// First and second moments, one tensor per bucket (`None` before the first step).
    moments: Option<(Vec<Tensor<1>>, Vec<Tensor<1>>)>,
}

impl Adam {
    pub fn new(epsilon: f64) -> Self {
        Self {
            epsilon: epsilon as f32,
            time: 0,
            moments: None,
        }
    }

    /// Updates the moments with `grads` and returns each bucket's parameter delta, `lr * update`.
    pub fn step(&mut self, lr: f64, grads: &[Tensor<1>]) -> Vec<Tensor<1>> {
        self.time += 1;
        // Zero moments before the first step: one update (and one set of fused kernels on a GPU)
        // for every step; the first step no longer compiles kernels the second does not use.
        let (m, v) = self.moments.take().unwrap_or_else(|| {
            let zeros = |g: &Tensor<1>| Tensor::zeros(g.dims(), &g.device());
            (
                grads.iter().map(zeros).collect(),
                grads.iter().map(zeros).collect(),
            )
        });
        let m: Vec<_> = m
            .into_iter()
            .zip(grads)
            .map(|(m, g)| m * BETA_1 + g.clone() * (1.0 - BETA_1))
            .collect();
        let v: Vec<_> = v
            .into_iter()
            .zip(grads)
            .map(|(v, g)| v * BETA_2 + g.clone().square() * (1.0 - BETA_2))
            .collect();
        let t = self.time.min(i32::MAX as u64) as i32;
        let correction_2 = (1.0 - BETA_2.powi(t)).sqrt();
        let factor = correction_2 / (1.0 - BETA_1.powi(t)) * lr as f32;
        let eps = self.epsilon * correction_2;
        let deltas = m
            .iter()
            .zip(&v)
            .map(|(m, v)| m.clone() * factor / (v.clone().sqrt() + eps))
            .collect();
        self.moments = Some((m, v));
        deltas
    }

    /// The state as bytes: the step count, then both moments as little-endian f32 in bucket order
    /// (independent of the bucket size, so a resume may change `dist.bucket_mb`).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = self.time.to_le_bytes().to_vec();
        if let Some((m, v)) = &self.moments {
            for t in m.iter().chain(v) {
                for x in to_host(t.clone())? {
                    out.extend_from_slice(&x.to_le_bytes());
                }
            }
        }
        Ok(out)
    }

    /// Replaces the state with that of [`Self::to_bytes`], for buckets of `sizes` elements, on
    /// `device`.
    pub fn load(&mut self, bytes: &[u8], sizes: &[usize], device: &Device) -> Result<()> {
        let (time, rest) = bytes.split_first_chunk::<8>().context("truncated")?;
        self.time = u64::from_le_bytes(*time);
        self.moments = None;
        if rest.is_empty() {
            return Ok(());
        }
        let total: usize = sizes.iter().sum();
        ensure!(
            rest.len() == 2 * 4 * total,
            "optimizer state holds {} values, the model has {} parameters (x2 moments)",
            rest.len() / 4,
            total
        );
        let values: Vec<f32> = rest
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        let (m, v) = values.split_at(total);
        let split = |flat: &[f32]| {
            let mut at = 0;
            sizes
                .iter()
                .map(|&n| {
                    at += n;
                    Tensor::from_data(TensorData::new(flat[at - n..at].to_vec(), [n]), device)
                })
                .collect()
        };
        self.moments = Some((split(m), split(v)));
        Ok(())
    }
}
