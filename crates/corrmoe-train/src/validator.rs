//! Validation every `train.val_every` steps (and at the last): every rank evaluates the model on
//! the validation split, rank 0 logs the metrics to TensorBoard and `metrics.jsonl` and reports
//! the `train.select_metric` value. The other ranks do the same work rather than wait for it: a
//! first pass on a GPU compiles kernels and can outlast `dist.collective_timeout_s`, which would
//! end a waiting rank's barrier in a false failure.

use std::io::Write;
use std::path::Path;

use burn::module::Module;
use corrmoe_config::{SelectMetric, Split};
use corrmoe_data::{EvalPairs, Source};
use corrmoe_geometry::MetricsSummary;

use crate::error::{Result, TrainError};
use crate::eval::{Evaluation, evaluate};
use crate::predict::predict;
use crate::progress::Progress;
use crate::session::Session;
use crate::tensorboard::Tensorboard;

pub struct Validator {
    pairs: Option<Source>,
    every: u64,
    metric: SelectMetric,
}

impl Validator {
    pub fn new(s: &Session) -> Result<Self> {
        let exp = s.exp();
        Ok(Self {
            pairs: s.source(Split::Val)?,
            every: exp.train.val_every.max(1),
            metric: exp.train.select_metric,
        })
    }

    /// When due, the selected metric (rank 0; `None` elsewhere and when not due). The passes of
    /// all ranks end together in a barrier. Rank 0 logs to `tb` and records the training rate
    /// of `progress` with the metrics.
    pub fn validate(
        &self,
        s: &mut Session,
        tb: Option<&mut Tensorboard>,
        progress: &Progress,
    ) -> Result<Option<f64>> {
        let it = s.state().iteration;
        if !s.due(self.every) {
            return Ok(None);
        }
        let mut metric = None;
        let start = std::time::Instant::now();
        if let Some(val) = &self.pairs {
            let model = s.model().valid();
            let pairs = EvalPairs::new(val.clone(), 2)?;
            let e = evaluate(pairs, &s.exp().eval, None, |item| {
                predict(&model, &item.batch, s.device())
            })?;
            if s.rank() == 0 {
                let value = selected_metric(&e, self.metric);
                let rate = progress.rate(it);
                if let Some(tb) = tb {
                    scalars(tb, it, &e)?;
                }
                tracing::info!("{}", record(&s.exp().run.dir, it, &e, value, rate)?);
                metric = Some(value);
            }
        }
        // The others ran the same pass and may take a good deal longer (a busy host, kernels
        // still compiling on their GPU): allow twice this rank's own pass on top of the timeout.
        let timeout = std::time::Duration::from_secs(s.exp().dist.collective_timeout_s);
        s.collective_mut()
            .barrier_within(timeout + 2 * start.elapsed())?;
        Ok(metric)
    }
}

/// The configured model-selection metric of a validation pass (percent; F of a pass without
/// labelled pairs is 0).
pub fn selected_metric(e: &Evaluation, metric: SelectMetric) -> f64 {
    let o = &e.direct.overall;
    match metric {
        SelectMetric::Auc5 => o.auc[0],
        SelectMetric::Auc10 => o.auc[1],
        SelectMetric::Auc20 => o.auc[2],
        SelectMetric::Map5 => o.map[0],
        SelectMetric::Map10 => o.map[1],
        SelectMetric::Map20 => o.map[2],
        SelectMetric::F1 => o.f1.unwrap_or(0.0),
    }
}

/// The validation metrics logged to TensorBoard, by tag (precision, recall and F1 only when some
/// validation pair carried them); also the metrics of the HParams tab (the trainer hands them to `StepLogger::new`).
pub const VAL_METRICS: [(&str, ValMetric); 9] = [
    ("val/auc5", |o| Some(o.auc[0])),
    ("val/map5", |o| Some(o.map[0])),
    ("val/auc10", |o| Some(o.auc[1])),
    ("val/map10", |o| Some(o.map[1])),
    ("val/auc20", |o| Some(o.auc[2])),
    ("val/map20", |o| Some(o.map[2])),
    ("val/precision", |o| o.precision),
    ("val/recall", |o| o.recall),
    ("val/f1", |o| o.f1),
];

/// A metric's value in a validation pass.
pub type ValMetric = fn(&MetricsSummary) -> Option<f64>;

fn scalars(tb: &mut Tensorboard, step: u64, e: &Evaluation) -> Result<()> {
    for (tag, metric) in VAL_METRICS {
        if let Some(v) = metric(&e.direct.overall) {
            tb.scalar(tag, step, v);
        }
    }
    tb.flush()?;
    Ok(())
}

/// One line of `metrics.jsonl`; returns the line for the log.
fn record(
    run_dir: &Path,
    step: u64,
    e: &Evaluation,
    metric: f64,
    iterations_per_second: f64,
) -> Result<String> {
    let o = &e.direct.overall;
    let line = serde_json::json!({
        "iteration": step,
        "selected": metric,
        "iterations_per_second": iterations_per_second,
        "val": o,
    });
    let path = run_dir.join("metrics.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(TrainError::io("opening", &path))?;
    writeln!(f, "{line}").map_err(TrainError::io("writing", &path))?;
    Ok(format!(
        "validation @ {step}: AUC@5/10/20 {:.2}/{:.2}/{:.2} | mAP@5/10/20 {:.2}/{:.2}/{:.2} | F1 {:.2}",
        o.auc[0],
        o.auc[1],
        o.auc[2],
        o.map[0],
        o.map[1],
        o.map[2],
        o.f1.unwrap_or(f64::NAN)
    ))
}
