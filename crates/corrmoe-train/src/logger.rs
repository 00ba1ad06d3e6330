//! What a run reports as it trains: the progress bar or log line of every step, and every
//! `train.log_every` steps the losses, schedules, throughput and expert usage to TensorBoard
//! (rank 0 only; the resolved configuration is logged as text at step 0).

use std::time::Duration;

use burn::prelude::*;

use crate::device::{indices_to_host, to_host};
use crate::error::Result;
use crate::loss::Loss;
use crate::progress::{Progress, Step};
use crate::session::{Session, Stepped};
use crate::tensorboard::Tensorboard;

pub struct StepLogger {
    progress: Progress,
    /// Rank 0's TensorBoard writer.
    tb: Option<Tensorboard>,
    every: u64,
    experts: usize,
    /// Iteration and all-reduce time at the last report (for the mean all-reduce per step).
    mark: (u64, Duration),
}

impl StepLogger {
    /// `val_metrics`: the tags of the validation metrics, for TensorBoard's HParams tab.
    pub fn new(s: &Session, val_metrics: &[&str]) -> Result<Self> {
        let exp = s.exp();
        let tb = if s.rank() == 0 {
            let mut tb = Tensorboard::new(exp.run.dir.join("tb"))?;
            tb.hparams(exp, val_metrics)?;
            if s.state().iteration == 0 {
                tb.text("config", 0, &format!("```toml\n{}\n```", exp.to_toml()));
            }
            Some(tb)
        } else {
            None
        };
        Ok(Self {
            progress: Progress::new(exp.train.iterations, s.state().iteration, s.rank() != 0),
            tb,
            every: exp.train.log_every.max(1),
            experts: exp.model.experts,
            mark: (s.state().iteration, s.allreduce_busy()),
        })
    }

    /// Rank 0's TensorBoard writer and the progress (its rate), for the validation's report.
    pub fn outputs(&mut self) -> (Option<&mut Tensorboard>, &Progress) {
        (self.tb.as_mut(), &self.progress)
    }

    /// After every step: the progress bar; every `log_every` steps (and the last) a log line and
    /// TensorBoard.
    pub fn log(&mut self, s: &Session, stepped: &Stepped) -> Result<()> {
        let (it, r) = (s.state().iteration, &stepped.report);
        if !r.applied && s.rank() == 0 {
            tracing::warn!(
                "iteration {it}: non-finite loss ({}) or gradient norm² ({}); step skipped ({} so \
                 far)",
                r.loss,
                r.grad_sq,
                s.state().skipped_steps
            );
        }
        let due = s.due(self.every);
        let busy = s.allreduce_busy();
        let step = Step {
            iteration: it,
            loss: r.loss,
            lr: stepped.lr,
            p_mix: stepped.p_mix,
            epoch: stepped.epoch,
            allreduce: (s.world() > 1 || !busy.is_zero())
                .then(|| (busy - self.mark.1) / (it - self.mark.0).max(1) as u32),
        };
        self.progress.step(&step, due);
        if !due {
            return Ok(());
        }
        self.mark = (it, busy);
        let rate = self.progress.rate(it);
        let Some(tb) = self.tb.as_mut() else {
            return Ok(());
        };
        losses(tb, it, &r.terms)?;
        expert_usage(tb, it, &r.routing, self.experts)?;
        tb.scalar("train/lr", it, stepped.lr);
        tb.scalar("train/p_mix", it, stepped.p_mix);
        tb.scalar("train/iterations_per_second", it, rate);
        tb.scalar("train/skipped_steps", it, s.state().skipped_steps as f64);
        tb.scalar("train/allreduce_ms_total", it, busy.as_secs_f64() * 1e3);
        tb.flush()?;
        Ok(())
    }
}

/// Every loss term (one read-back).
fn losses(tb: &mut Tensorboard, step: u64, loss: &Loss) -> Result<()> {
    let mut terms: Vec<Tensor<1>> = loss
        .classification
        .iter()
        .map(|c| c.clone().inner())
        .collect();
    terms.push(loss.essential.clone().inner());
    terms.push(loss.total.clone().inner());
    terms.push(loss.balance.clone().inner());
    let values = to_host(Tensor::cat(terms, 0))?;
    for (i, v) in values[..5].iter().enumerate() {
        tb.scalar(&format!("loss/classification_{i}"), step, f64::from(*v));
    }
    tb.scalar("loss/essential", step, f64::from(values[5]));
    tb.scalar("loss/total", step, f64::from(values[6]));
    tb.scalar("loss/balance", step, f64::from(values[7]));
    Ok(())
}

/// The share of tokens each expert of each Bi-Fusion layer received.
fn expert_usage(
    tb: &mut Tensorboard,
    step: u64,
    routing: &[Tensor<3, Int>],
    experts: usize,
) -> Result<()> {
    let layers = routing.len() / 2;
    for (l, sel) in routing.iter().enumerate() {
        let ids = indices_to_host(sel.clone())?;
        let mut counts = vec![0usize; experts];
        for &i in &ids {
            counts[i as usize] += 1;
        }
        for (e, c) in counts.iter().enumerate() {
            let tag = format!(
                "experts/stage{}_layer{}_expert{e}",
                l / layers.max(1) + 1,
                l % layers.max(1)
            );
            tb.scalar(&tag, step, *c as f64 / ids.len().max(1) as f64);
        }
    }
    Ok(())
}
