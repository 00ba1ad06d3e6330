//! The step-decay learning rate and the epoch-driven PMix probability (spec 2.6, 5).

use corrmoe_config::{ModelConfig, TrainConfig};

/// `lr * decay^floor(step / every)`.
pub fn learning_rate(train: &TrainConfig, step: u64) -> f64 {
    train.lr
        * train
            .lr_decay
            .powi((step / train.lr_decay_every.max(1)) as i32)
}

/// The PMix probability, constant within an epoch: `p_start + (t / T)(p_end - p_start)`.
#[derive(Clone, Debug, PartialEq)]
pub struct PmixSchedule {
    pub p_start: f64,
    pub p_end: f64,
    /// `T = round(iterations * batch / train_pairs)`, at least 1.
    pub total_epochs: u64,
}

impl PmixSchedule {
    pub fn new(model: &ModelConfig, train: &TrainConfig, train_pairs: usize) -> Self {
        let samples = train.iterations as f64 * train.batch_size as f64;
        let total_epochs = ((samples / train_pairs.max(1) as f64).round() as u64).max(1);
        Self {
            p_start: model.pmix.p_start,
            p_end: model.pmix.p_end,
            total_epochs,
        }
    }

    pub fn probability(&self, epoch: u64) -> f64 {
        let t = epoch.min(self.total_epochs) as f64 / self.total_epochs as f64;
        self.p_start + t * (self.p_end - self.p_start)
    }
}
