//! TensorBoard event files: scalars, a text summary and the hyper-parameters of the run (so a
//! sweep's members line up in TensorBoard's HParams tab).
//!
//! Built from `tensorboard-rs`'s pieces rather than its `SummaryWriter`: the record framing
//! (`RecordWriter`: length, masked CRC32C of the length, data, masked CRC32C of the data) and
//! the generated protobuf messages (`tensorboard-proto`). Its `SummaryWriter` is not used because
//! it panics on any I/O error (inside a background thread, so a full disk would abort training),
//! its `flush` returns before the data is written, and it has no text or hparams support.
//! Here writes are synchronous and buffered, and logging never fails the training step: the
//! first I/O error stops writing to the file and [`Tensorboard::flush`] reports it.

use std::collections::HashMap;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::SystemTime;

use anyhow::{Context, Result};
use protobuf::Message;
use protobuf::well_known_types::Value as ProtoValue;
use serde::Serialize;
use tensorboard_proto::event::Event;
use tensorboard_proto::plugin_hparams::{HParamsPluginData, SessionStartInfo};
use tensorboard_proto::summary::{
    Summary, Summary_Value, SummaryMetadata, SummaryMetadata_PluginData,
};
use tensorboard_proto::tensor::TensorProto;
use tensorboard_proto::tensor_shape::{TensorShapeProto, TensorShapeProto_Dim};
use tensorboard_proto::types::DataType;
use tensorboard_rs::record_writer::RecordWriter;

/// Tag of the hparams plugin's per-run record (`tensorboard.plugins.hparams.metadata`).
const HPARAMS_SESSION_START_TAG: &str = "_hparams_/session_start_info";

/// One event file in a log directory (one TensorBoard "run").
pub struct Tensorboard {
    path: PathBuf,
    writer: RecordWriter<BufWriter<File>>,
    /// First write error, until `flush` reports it.
    error: Option<io::Error>,
    /// Set by the first write error: the file may end in a partial record, so nothing more is
    /// appended (a reader would lose sync), and every later `flush` says so.
    failed: bool,
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl Tensorboard {
    /// Creates `dir` if needed and a new event file in it named as TensorFlow names them
    /// (`events.out.tfevents.<secs>.<host>.<pid>.<n>`; TensorBoard picks up any file with
    /// `tfevents` in its name), starting with the `brain.Event:2` version record. A new file
    /// per call, so a restarted run never appends to a file a dead process left half-written.
    pub fn new(dir: impl AsRef<Path>) -> Result<Self> {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let dir = dir.as_ref();
        fs::create_dir_all(dir)
            .with_context(|| format!("creating the TensorBoard directory {}", dir.display()))?;
        let host: String = gethostname::gethostname()
            .to_string_lossy()
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let wall = now();
        let path = dir.join(format!(
            "events.out.tfevents.{:010}.{}.{}.{}",
            wall as u64,
            if host.is_empty() { "localhost" } else { &host },
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .with_context(|| format!("creating the TensorBoard event file {}", path.display()))?;
        let mut tb = Self {
            path,
            writer: RecordWriter::new(BufWriter::new(file)),
            error: None,
            failed: false,
        };
        let mut event = Event::new();
        event.set_wall_time(wall);
        event.set_file_version("brain.Event:2".into());
        tb.write(&event);
        tb.flush()?;
        Ok(tb)
    }

    /// The event file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Logs a scalar (stored as TensorBoard's 32-bit `simple_value`).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) {
        let mut v = Summary_Value::new();
        v.set_tag(tag.into());
        v.set_simple_value(value as f32);
        self.summary(step, v);
    }

    /// Logs a text summary (the Text tab renders it as Markdown: wrap a configuration file in
    /// a fenced code block to keep its layout), e.g. the resolved configuration at step 0.
    pub fn text(&mut self, tag: &str, step: u64, text: &str) {
        let mut tensor = TensorProto::new();
        tensor.set_dtype(DataType::DT_STRING);
        let mut dim = TensorShapeProto_Dim::new();
        dim.set_size(1);
        let mut shape = TensorShapeProto::new();
        shape.mut_dim().push(dim);
        tensor.set_tensor_shape(shape);
        tensor.mut_string_val().push(text.as_bytes().to_vec());
        let mut v = Summary_Value::new();
        v.set_tag(tag.into());
        // Empty content = TextPluginData { version: 0 }.
        v.set_metadata(plugin_metadata("text", Vec::new()));
        v.set_tensor(tensor);
        self.summary(step, v);
    }

    /// Records the run's hyper-parameters for the HParams tab: `config` (any serialisable
    /// value, e.g. the whole experiment) is flattened to dotted keys (`model.experts`,
    /// `train.lr`, …); numbers, strings and booleans are kept as such, lists become their JSON
    /// text, nulls are left out. Written as the hparams plugin's session-start record; with no
    /// experiment record TensorBoard builds the table from all runs' records, taking the runs'
    /// scalars as the metrics, so every member of a sweep shows as one row.
    pub fn hparams(&mut self, config: &impl Serialize) -> Result<()> {
        let value = serde_json::to_value(config).context("serialising the hyper-parameters")?;
        let mut flat = Vec::new();
        flatten(String::new(), &value, &mut flat);
        let mut hparams = HashMap::new();
        for (key, v) in flat {
            let mut pv = ProtoValue::new();
            match v {
                serde_json::Value::Bool(b) => pv.set_bool_value(*b),
                serde_json::Value::Number(n) => pv.set_number_value(n.as_f64().unwrap_or(f64::NAN)),
                serde_json::Value::String(s) => pv.set_string_value(s.clone()),
                other => pv.set_string_value(other.to_string()),
            }
            hparams.insert(if key.is_empty() { "value".into() } else { key }, pv);
        }
        let mut start = SessionStartInfo::new();
        start.set_hparams(hparams);
        start.set_start_time_secs(now());
        let mut data = HParamsPluginData::new();
        data.set_session_start_info(start);
        let content = data
            .write_to_bytes()
            .context("encoding the hparams record")?;
        let mut v = Summary_Value::new();
        v.set_tag(HPARAMS_SESSION_START_TAG.into());
        v.set_metadata(plugin_metadata("hparams", content));
        self.summary(0, v);
        Ok(())
    }

    /// Hands the buffered records to the OS (TensorBoard sees them from then on). Reports a
    /// write error, naming the file; once one happened, every later call reports that logging
    /// to this file has stopped.
    pub fn flush(&mut self) -> Result<()> {
        if let Some(e) = self.error.take() {
            return Err(e).with_context(|| {
                format!("writing the TensorBoard event file {}", self.path.display())
            });
        }
        if self.failed {
            anyhow::bail!(
                "TensorBoard event file {}: logging stopped after an earlier write error",
                self.path.display()
            );
        }
        let flushed = self.writer.flush();
        self.failed = flushed.is_err();
        flushed
            .with_context(|| format!("writing the TensorBoard event file {}", self.path.display()))
    }

    fn summary(&mut self, step: u64, value: Summary_Value) {
        let mut summary = Summary::new();
        summary.mut_value().push(value);
        let mut event = Event::new();
        event.set_wall_time(now());
        event.set_step(step as i64);
        event.set_summary(summary);
        self.write(&event);
    }

    fn write(&mut self, event: &Event) {
        if self.failed {
            return;
        }
        let result = event
            .write_to_bytes()
            .map_err(io::Error::other)
            .and_then(|bytes| self.writer.write(&bytes));
        if let Err(e) = result {
            self.error = Some(e);
            self.failed = true;
        }
    }
}

impl Drop for Tensorboard {
    fn drop(&mut self) {
        // Best effort: a drop cannot report, and `flush` is where errors are surfaced.
        if !self.failed {
            let _ = self.writer.flush();
        }
    }
}

fn plugin_metadata(plugin: &str, content: Vec<u8>) -> SummaryMetadata {
    let mut data = SummaryMetadata_PluginData::new();
    data.set_plugin_name(plugin.into());
    data.set_content(content);
    let mut meta = SummaryMetadata::new();
    meta.set_plugin_data(data);
    meta
}

/// Leaves of a JSON value with dotted paths; nulls dropped.
fn flatten<'a>(
    prefix: String,
    v: &'a serde_json::Value,
    out: &mut Vec<(String, &'a serde_json::Value)>,
) {
    match v {
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(key, v, out);
            }
        }
        serde_json::Value::Null => {}
        leaf => out.push((prefix, leaf)),
    }
}
