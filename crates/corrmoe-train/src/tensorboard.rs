//! TensorBoard event files: scalars, a text summary and the hyper-parameters of the run with the
//! metrics to compare runs by (so a sweep's members line up in TensorBoard's HParams tab).
//!
//! The format is written here: TFRecord framing (length, masked CRC32C of the length, data,
//! masked CRC32C of the data) of protobuf `Event`s, declared in [`proto`] with only the fields
//! used. The TensorBoard crates that offer it panic on I/O errors (`tensorboard-rs`'s
//! `SummaryWriter`, inside a background thread, so a full disk would abort training) and are
//! generated with protobuf 2, which is unmaintained. Here writes are synchronous and buffered,
//! and logging never fails the training step: the first I/O error stops writing to the file and
//! [`Tensorboard::flush`] reports it.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::SystemTime;

use prost::Message;
use serde::Serialize;

use crate::error::{Context, Result, TrainError};

use proto::{
    DT_FLOAT, DT_STRING, Dim, Event, Experiment, HParamInfo, HParamsData, HParamsPluginData,
    MetricInfo, MetricName, PluginData, ProtoValue, ProtoValueKind, SessionStartInfo, Summary,
    SummaryMetadata, TensorProto, TensorShapeProto, Value, ValueKind, What,
};

/// Tags of the hparams plugin's records (`tensorboard.plugins.hparams.metadata`).
const HPARAMS_EXPERIMENT_TAG: &str = "_hparams_/experiment";
const HPARAMS_SESSION_START_TAG: &str = "_hparams_/session_start_info";

/// One event file in a log directory (one TensorBoard "run").
pub struct Tensorboard {
    path: PathBuf,
    writer: BufWriter<File>,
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
            .map_err(TrainError::io("creating the TensorBoard directory", dir))?;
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
            .map_err(TrainError::io("creating the TensorBoard event file", &path))?;
        let mut tb = Self {
            path,
            writer: BufWriter::new(file),
            error: None,
            failed: false,
        };
        tb.write(&Event {
            wall_time: wall,
            step: 0,
            what: Some(What::FileVersion("brain.Event:2".into())),
        });
        tb.flush()?;
        Ok(tb)
    }

    /// The event file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Logs a scalar (stored as TensorBoard's 32-bit `simple_value`).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) {
        self.summary(
            step,
            Value {
                tag: tag.into(),
                metadata: None,
                value: Some(ValueKind::SimpleValue(value as f32)),
            },
        );
    }

    /// Logs a text summary (the Text tab renders it as Markdown: wrap a configuration file in
    /// a fenced code block to keep its layout), e.g. the resolved configuration at step 0.
    pub fn text(&mut self, tag: &str, step: u64, text: &str) {
        let tensor = TensorProto {
            dtype: DT_STRING,
            tensor_shape: Some(TensorShapeProto {
                dim: vec![Dim { size: 1 }],
            }),
            string_val: vec![text.as_bytes().to_vec()],
        };
        self.summary(
            step,
            Value {
                tag: tag.into(),
                // Empty content = TextPluginData { version: 0 }.
                metadata: Some(plugin_metadata("text", Vec::new())),
                value: Some(ValueKind::Tensor(tensor)),
            },
        );
    }

    /// Records the run's hyper-parameters and the scalar tags to compare runs by, for the
    /// HParams tab. `config` (any serialisable value, e.g. the whole experiment) is flattened to
    /// dotted keys (`model.experts`, `train.lr`, …); numbers, strings and booleans are kept as
    /// such, lists become their JSON text, nulls are left out.
    ///
    /// Written as the hparams plugin's two records, as `hparams_config_pb` and `hparams_pb` of
    /// TensorBoard's `summary_v2` write them: the experiment (the hparams' names and types and
    /// `metrics` as the columns; without it TensorBoard takes every scalar of every run, per-expert
    /// usage included, as a metric) and the session start (this run's values). TensorBoard shows
    /// the experiment of any one run, so every member of a sweep writes the same one. With an
    /// experiment record TensorBoard no longer works out which hparams differ between runs.
    pub fn hparams(&mut self, config: &impl Serialize, metrics: &[&str]) -> Result<()> {
        let value = serde_json::to_value(config).context("serialising the hyper-parameters")?;
        let mut flat = Vec::new();
        flatten(String::new(), &value, &mut flat);
        let mut hparams = BTreeMap::new();
        for (key, v) in flat {
            let kind = match v {
                serde_json::Value::Bool(b) => ProtoValueKind::Bool(*b),
                serde_json::Value::Number(n) => {
                    ProtoValueKind::Number(n.as_f64().unwrap_or(f64::NAN))
                }
                serde_json::Value::String(s) => ProtoValueKind::String(s.clone()),
                other => ProtoValueKind::String(other.to_string()),
            };
            let name = if key.is_empty() { "value".into() } else { key };
            hparams.insert(name, ProtoValue { kind: Some(kind) });
        }
        let hparam_infos = hparams
            .iter()
            .map(|(name, v)| HParamInfo {
                name: name.clone(),
                data_type: match v.kind {
                    Some(ProtoValueKind::Bool(_)) => proto::DATA_TYPE_BOOL,
                    Some(ProtoValueKind::Number(_)) => proto::DATA_TYPE_FLOAT64,
                    _ => proto::DATA_TYPE_STRING,
                },
            })
            .collect();
        let metric_infos = metrics
            .iter()
            .map(|tag| MetricInfo {
                // The group is the metric's run relative to this one: the same run.
                name: Some(MetricName {
                    group: String::new(),
                    tag: (*tag).into(),
                }),
            })
            .collect();
        let time = now();
        self.hparams_record(
            HPARAMS_EXPERIMENT_TAG,
            HParamsData::Experiment(Experiment {
                time_created_secs: time,
                hparam_infos,
                metric_infos,
            }),
        );
        self.hparams_record(
            HPARAMS_SESSION_START_TAG,
            HParamsData::SessionStartInfo(SessionStartInfo {
                hparams,
                start_time_secs: time,
            }),
        );
        Ok(())
    }

    /// Hands the buffered records to the OS (TensorBoard sees them from then on). Reports a
    /// write error, naming the file; once one happened, every later call reports that logging
    /// to this file has stopped.
    pub fn flush(&mut self) -> Result<()> {
        let writing = TrainError::io("writing the TensorBoard event file", &self.path);
        if let Some(e) = self.error.take() {
            return Err(writing(e));
        }
        if self.failed {
            return Err(TrainError::LoggingStopped {
                path: self.path.clone(),
            });
        }
        let flushed = self.writer.flush();
        self.failed = flushed.is_err();
        flushed.map_err(writing)
    }

    /// An hparams plugin record at step 0. TensorBoard reads these as tensor time series, so
    /// the value carries an empty float tensor, as `summary_v2` writes it.
    fn hparams_record(&mut self, tag: &str, data: HParamsData) {
        let content = HParamsPluginData {
            version: 0,
            data: Some(data),
        }
        .encode_to_vec();
        let empty = TensorProto {
            dtype: DT_FLOAT,
            tensor_shape: Some(TensorShapeProto {
                dim: vec![Dim { size: 0 }],
            }),
            string_val: Vec::new(),
        };
        self.summary(
            0,
            Value {
                tag: tag.into(),
                metadata: Some(plugin_metadata("hparams", content)),
                value: Some(ValueKind::Tensor(empty)),
            },
        );
    }

    fn summary(&mut self, step: u64, value: Value) {
        self.write(&Event {
            wall_time: now(),
            step: step as i64,
            what: Some(What::Summary(Summary { value: vec![value] })),
        });
    }

    fn write(&mut self, event: &Event) {
        if self.failed {
            return;
        }
        if let Err(e) = write_record(&mut self.writer, &event.encode_to_vec()) {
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

/// One TFRecord: length, masked CRC32C of the length, data, masked CRC32C of the data.
fn write_record(w: &mut impl Write, data: &[u8]) -> io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    w.write_all(&len)?;
    w.write_all(&masked_crc(&len).to_le_bytes())?;
    w.write_all(data)?;
    w.write_all(&masked_crc(data).to_le_bytes())
}

/// TFRecord's CRC32C, rotated and offset (TensorFlow masks CRCs stored alongside data that may
/// itself contain CRCs).
fn masked_crc(data: &[u8]) -> u32 {
    crc32c::crc32c(data)
        .rotate_right(15)
        .wrapping_add(0xa282_ead8)
}

fn plugin_metadata(plugin: &str, content: Vec<u8>) -> SummaryMetadata {
    SummaryMetadata {
        plugin_data: Some(PluginData {
            plugin_name: plugin.into(),
            content,
        }),
    }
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

/// TensorBoard's protobuf messages, with only the fields written here. Names and field numbers
/// are those of tensorboard/compat/proto/{event,summary,tensor,tensor_shape,types}.proto,
/// tensorboard/plugins/hparams/{api,plugin_data}.proto and google/protobuf/struct.proto.
mod proto {
    use std::collections::BTreeMap;

    /// `tensorflow.DataType`.
    pub const DT_FLOAT: i32 = 1;
    pub const DT_STRING: i32 = 7;
    /// `tensorboard.hparams.DataType`.
    pub const DATA_TYPE_STRING: i32 = 1;
    pub const DATA_TYPE_BOOL: i32 = 2;
    pub const DATA_TYPE_FLOAT64: i32 = 3;

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(oneof = "What", tags = "3, 5")]
        pub what: Option<What>,
    }

    /// `Event.what`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum What {
        #[prost(string, tag = "3")]
        FileVersion(String),
        #[prost(message, tag = "5")]
        Summary(Summary),
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }

    /// `Summary.Value`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        #[prost(string, tag = "1")]
        pub tag: String,
        #[prost(message, optional, tag = "9")]
        pub metadata: Option<SummaryMetadata>,
        #[prost(oneof = "ValueKind", tags = "2, 8")]
        pub value: Option<ValueKind>,
    }

    /// `Summary.Value.value`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum ValueKind {
        #[prost(float, tag = "2")]
        SimpleValue(f32),
        #[prost(message, tag = "8")]
        Tensor(TensorProto),
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SummaryMetadata {
        #[prost(message, optional, tag = "1")]
        pub plugin_data: Option<PluginData>,
    }

    /// `SummaryMetadata.PluginData`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct PluginData {
        #[prost(string, tag = "1")]
        pub plugin_name: String,
        #[prost(bytes = "vec", tag = "2")]
        pub content: Vec<u8>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int32, tag = "1")]
        pub dtype: i32,
        #[prost(message, optional, tag = "2")]
        pub tensor_shape: Option<TensorShapeProto>,
        #[prost(bytes = "vec", repeated, tag = "8")]
        pub string_val: Vec<Vec<u8>>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "2")]
        pub dim: Vec<Dim>,
    }

    /// `TensorShapeProto.Dim`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dim {
        #[prost(int64, tag = "1")]
        pub size: i64,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct HParamsPluginData {
        #[prost(int32, tag = "1")]
        pub version: i32,
        #[prost(oneof = "HParamsData", tags = "2, 3")]
        pub data: Option<HParamsData>,
    }

    /// `HParamsPluginData.data`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum HParamsData {
        #[prost(message, tag = "2")]
        Experiment(Experiment),
        #[prost(message, tag = "3")]
        SessionStartInfo(SessionStartInfo),
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Experiment {
        #[prost(double, tag = "3")]
        pub time_created_secs: f64,
        #[prost(message, repeated, tag = "4")]
        pub hparam_infos: Vec<HParamInfo>,
        #[prost(message, repeated, tag = "5")]
        pub metric_infos: Vec<MetricInfo>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct HParamInfo {
        #[prost(string, tag = "1")]
        pub name: String,
        /// `type`.
        #[prost(int32, tag = "4")]
        pub data_type: i32,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct MetricInfo {
        #[prost(message, optional, tag = "1")]
        pub name: Option<MetricName>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct MetricName {
        #[prost(string, tag = "1")]
        pub group: String,
        #[prost(string, tag = "2")]
        pub tag: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SessionStartInfo {
        #[prost(btree_map = "string, message", tag = "1")]
        pub hparams: BTreeMap<String, ProtoValue>,
        #[prost(double, tag = "5")]
        pub start_time_secs: f64,
    }

    /// `google.protobuf.Value`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ProtoValue {
        #[prost(oneof = "ProtoValueKind", tags = "2, 3, 4")]
        pub kind: Option<ProtoValueKind>,
    }

    /// `google.protobuf.Value.kind`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum ProtoValueKind {
        #[prost(double, tag = "2")]
        Number(f64),
        #[prost(string, tag = "3")]
        String(String),
        #[prost(bool, tag = "4")]
        Bool(bool),
    }
}
