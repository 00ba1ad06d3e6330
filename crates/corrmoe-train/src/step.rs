//! One training step, the same for `train`, `bench` and `check`: forward, losses, backward,
//! gradients into buckets, the all-reduce (which also carries the batch-norm running statistics,
//! the loss and the stop request), the finiteness check and Adam. One read-back from the device
//! per step.

use burn::optim::GradientsParams;
use burn::prelude::*;
use corrmoe_config::Experiment;
use corrmoe_data::Batch;
use corrmoe_dist::Collective;
use corrmoe_model::{Choices, CorrMoe, Output, PmixNoise};

use crate::adam::Adam;
use crate::device::to_host;
use crate::error::{Context, Result};
use crate::grads::{Buckets, squared_norm};
use crate::loss::{Loss, LossConfig};

/// A batch's inputs on `device`: correspondences `[B, N, 4]`, GT distances `[B, N]` and virtual
/// correspondences `[B, V, 4]`.
pub fn batch_tensors(batch: &Batch, device: &Device) -> (Tensor<3>, Tensor<2>, Tensor<3>) {
    let (b, n) = (batch.b, batch.n);
    (
        Tensor::from_data(TensorData::new(batch.xs.clone(), [b, n, 4]), device),
        Tensor::from_data(TensorData::new(batch.ys.clone(), [b, n]), device),
        Tensor::from_data(
            TensorData::new(batch.virt.clone(), [b, batch.virt.len() / (4 * b), 4]),
            device,
        ),
    )
}

/// What a step reports.
pub struct StepReport {
    /// The loss, averaged over all ranks.
    pub loss: f32,
    /// Squared norm of the averaged gradient.
    pub grad_sq: f32,
    /// Some rank asked to stop (a signal): every rank learns it at the same step.
    pub stop: bool,
    /// False when the loss or the gradient was not finite and the update was skipped.
    pub applied: bool,
    /// This rank's loss terms, still on the device (read back only when logged).
    pub terms: Loss,
    /// This rank's expert choices per Bi-Fusion layer (for logging).
    pub routing: Vec<Tensor<3, Int>>,
}

/// What [`TrainStep::gradients`] computes on one rank, for [`TrainStep::update`].
pub struct Gradients {
    pub out: Output,
    pub loss: Loss,
    pub buckets: Vec<Tensor<1>>,
    /// Pairs in this rank's share of the batch.
    pairs: usize,
}

/// The training step's fixed parts: loss hyper-parameters, the bucket layout and Adam.
pub struct TrainStep {
    loss: LossConfig,
    /// `train.batch_size`, the global batch of a world of several ranks.
    global_batch: usize,
    buckets: Buckets,
    adam: Adam,
    /// The worker's device without autodiff (gradients, buckets and Adam live there).
    device: Device,
}

impl TrainStep {
    pub fn new(exp: &Experiment, model: &CorrMoe, device: &Device) -> Self {
        let bucket_elems = exp.dist.bucket_mb.max(1) * (1 << 20) / 4;
        Self {
            loss: LossConfig::new(&exp.train),
            global_batch: exp.train.batch_size,
            buckets: Buckets::new(model, bucket_elems),
            adam: Adam::new(exp.train.adam_eps),
            device: device.clone(),
        }
    }

    /// Forward, losses and backward on this rank: the gradients as buckets (not yet reduced).
    /// `given`: the forward's choices, from another pass over the batch (`check` compares two
    /// devices so); else the network makes its own.
    pub fn gradients(
        &self,
        model: &CorrMoe,
        batch: &Batch,
        noise: &PmixNoise,
        iteration: u64,
        given: Option<&Choices>,
    ) -> Gradients {
        let (xs, ys, virt) = batch_tensors(batch, &self.device.clone().autodiff());
        let out = match given {
            Some(choices) => model.forward_following(xs, Some(ys), noise, choices),
            None => model.forward(xs, Some(ys), noise),
        };
        let loss = self.loss.loss(&out, virt, iteration);
        let mut grads = GradientsParams::from_grads(loss.total.backward(), model);
        let buckets = self.buckets.flatten(&mut grads, &self.device);
        Gradients {
            out,
            loss,
            buckets,
            pairs: batch.b,
        }
    }

    /// One optimizer step at learning rate `lr`. `stop` is this rank's stop request.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        model: CorrMoe,
        batch: &Batch,
        noise: &PmixNoise,
        iteration: u64,
        lr: f64,
        stop: bool,
        collective: &mut dyn Collective,
    ) -> Result<(CorrMoe, StepReport)> {
        let grads = self.gradients(&model, batch, noise, iteration, None);
        self.update(model, grads, lr, stop, collective)
    }

    /// The second half of [`Self::run`]: all-reduce, checks and Adam on what
    /// [`Self::gradients`] returned.
    pub fn update(
        &mut self,
        model: CorrMoe,
        grads: Gradients,
        lr: f64,
        stop: bool,
        collective: &mut dyn Collective,
    ) -> Result<(CorrMoe, StepReport)> {
        let Gradients {
            out,
            loss: terms,
            mut buckets,
            pairs,
        } = grads;
        // Each rank's loss is a mean over its share; when shares differ (a batch that does not
        // split evenly), weighting them makes the average over ranks the mean over the batch.
        let world = collective.world_size();
        let weight = (world > 1 && pairs * world != self.global_batch)
            .then(|| (pairs * world) as f32 / self.global_batch as f32);
        let mut total = terms.total.clone().inner();
        if let Some(w) = weight {
            buckets = buckets.into_iter().map(|b| b * w).collect();
            total = total * w;
        }
        // The batch-norm running statistics travel too: averaged, they keep the replicas equal.
        let stats = (world > 1)
            .then(|| self.buckets.running_stats(&model, &self.device))
            .flatten();
        let has_stats = stats.is_some();
        buckets.extend(stats);
        let flag = Tensor::<1>::from_floats([if stop { 1.0 } else { 0.0 }], &self.device);
        buckets.push(Tensor::cat(vec![total, flag], 0));
        let mut buckets = collective.all_reduce_mean(buckets)?;
        let shared = buckets.pop().expect("loss and stop flag");
        let model = match has_stats {
            true => {
                let stats = buckets.pop().expect("running statistics");
                self.buckets.set_running_stats(model, stats)
            }
            false => model,
        };
        let checks = Tensor::cat(vec![shared, squared_norm(&buckets).expect("gradients")], 0);
        let [loss, stop_flag, grad_sq]: [f32; 3] =
            to_host(checks)?.try_into().expect("three scalars");
        let applied = loss.is_finite() && grad_sq.is_finite();
        let model = if applied {
            let deltas = self.adam.step(lr, &buckets);
            self.buckets.apply(model, deltas)
        } else {
            model
        };
        let report = StepReport {
            loss,
            grad_sq,
            stop: stop_flag > 0.0,
            applied,
            terms,
            routing: out.routing,
        };
        Ok((model, report))
    }

    /// Adam's state, for a checkpoint.
    pub fn optimizer_bytes(&self) -> Result<Vec<u8>> {
        self.adam.to_bytes()
    }

    /// Adam's state from a checkpoint, on this step's device.
    pub fn restore_optimizer(&mut self, bytes: &[u8]) -> Result<()> {
        self.adam
            .load(bytes, &self.buckets.sizes(), &self.device)
            .context("optimizer state")
    }
}
