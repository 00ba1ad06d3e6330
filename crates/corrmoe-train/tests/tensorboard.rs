//! Reads the event files back with an independent TFRecord reader (both CRCs checked with a
//! bit-by-bit CRC32C written here) and a minimal protobuf decoder, which the tests walk through
//! TensorBoard's messages by field number (event.proto, summary.proto, tensor.proto and the
//! hparams plugin's api.proto / plugin_data.proto).

use std::path::Path;

use corrmoe_train::tensorboard::Tensorboard;
use corrmoe_train::validator::VAL_METRICS;

/// CRC32C (Castagnoli, reflected polynomial 0x82F63B78), one bit at a time.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// TFRecord's masking: rotate right by 15, add a constant.
fn masked(data: &[u8]) -> u32 {
    crc32c(data).rotate_right(15).wrapping_add(0xA282_EAD8)
}

/// Every record of a TFRecord file; panics on a bad CRC or a truncated record.
fn records(path: &Path) -> Vec<Vec<u8>> {
    let bytes = std::fs::read(path).unwrap();
    let mut out = Vec::new();
    let mut at = 0;
    let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
    while at < bytes.len() {
        assert!(bytes.len() >= at + 12, "truncated header at {at}");
        let len_bytes = &bytes[at..at + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        assert_eq!(u32_at(at + 8), masked(len_bytes), "length CRC at {at}");
        let data = &bytes[at + 12..at + 12 + len];
        assert_eq!(u32_at(at + 12 + len), masked(data), "data CRC at {at}");
        out.push(data.to_vec());
        at += 12 + len + 4;
    }
    assert_eq!(at, bytes.len());
    out
}

#[derive(Debug, Clone)]
enum Wire {
    Varint(u64),
    Fixed64([u8; 8]),
    Bytes(Vec<u8>),
    Fixed32([u8; 4]),
}

fn varint(buf: &[u8], at: &mut usize) -> u64 {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = buf[*at];
        *at += 1;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return v;
        }
    }
    panic!("varint too long");
}

/// A message as its `(field number, value)` pairs, in order.
fn fields(buf: &[u8]) -> Vec<(u64, Wire)> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < buf.len() {
        let key = varint(buf, &mut at);
        let value = match key & 7 {
            0 => Wire::Varint(varint(buf, &mut at)),
            1 => {
                at += 8;
                Wire::Fixed64(buf[at - 8..at].try_into().unwrap())
            }
            2 => {
                let len = varint(buf, &mut at) as usize;
                at += len;
                Wire::Bytes(buf[at - len..at].to_vec())
            }
            5 => {
                at += 4;
                Wire::Fixed32(buf[at - 4..at].try_into().unwrap())
            }
            t => panic!("wire type {t}"),
        };
        out.push((key >> 3, value));
    }
    out
}

fn field(msg: &[(u64, Wire)], n: u64) -> Option<&Wire> {
    msg.iter().find(|(k, _)| *k == n).map(|(_, v)| v)
}

fn bytes(msg: &[(u64, Wire)], n: u64) -> Vec<u8> {
    match field(msg, n) {
        Some(Wire::Bytes(b)) => b.clone(),
        other => panic!("field {n}: {other:?}"),
    }
}

fn string(msg: &[(u64, Wire)], n: u64) -> String {
    String::from_utf8(bytes(msg, n)).unwrap()
}

/// One decoded Event.
#[derive(Debug)]
struct Event {
    wall_time: f64,
    step: i64,
    file_version: Option<String>,
    /// The Summary's values, each as its fields.
    values: Vec<Vec<(u64, Wire)>>,
}

fn events(dir: &Path) -> Vec<Event> {
    let files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_str().unwrap().to_owned();
    assert!(name.starts_with("events.out.tfevents."), "{name}");
    records(&files[0])
        .iter()
        .map(|r| {
            let ev = fields(r);
            let wall_time = match field(&ev, 1) {
                Some(Wire::Fixed64(b)) => f64::from_le_bytes(*b),
                other => panic!("wall_time: {other:?}"),
            };
            let step = match field(&ev, 2) {
                Some(Wire::Varint(v)) => *v as i64,
                None => 0,
                other => panic!("step: {other:?}"),
            };
            let file_version = field(&ev, 3).map(|_| string(&ev, 3));
            let values = match field(&ev, 5) {
                Some(Wire::Bytes(s)) => fields(s)
                    .into_iter()
                    .map(|(k, v)| {
                        assert_eq!(k, 1, "Summary has only `value` (1)");
                        match v {
                            Wire::Bytes(b) => fields(&b),
                            other => panic!("value: {other:?}"),
                        }
                    })
                    .collect(),
                None => Vec::new(),
                other => panic!("summary: {other:?}"),
            };
            Event {
                wall_time,
                step,
                file_version,
                values,
            }
        })
        .collect()
}

/// The one summary value tagged `tag`, with its event's step.
fn value<'a>(events: &'a [Event], tag: &str) -> (i64, &'a [(u64, Wire)]) {
    let found: Vec<_> = events
        .iter()
        .flat_map(|e| e.values.iter().map(move |v| (e.step, v.as_slice())))
        .filter(|(_, v)| string(v, 1) == tag)
        .collect();
    assert_eq!(found.len(), 1, "values tagged {tag}");
    found[0]
}

/// The plugin name and content of a value's metadata.
fn plugin_data(value: &[(u64, Wire)]) -> (String, Vec<u8>) {
    let plugin = fields(&bytes(&fields(&bytes(value, 9)), 1));
    let content = field(&plugin, 2).map_or(Vec::new(), |_| bytes(&plugin, 2));
    (string(&plugin, 1), content)
}

/// Every value of repeated field `n`, each decoded as a message.
fn messages(msg: &[(u64, Wire)], n: u64) -> Vec<Vec<(u64, Wire)>> {
    msg.iter()
        .filter(|(k, _)| *k == n)
        .map(|(_, v)| match v {
            Wire::Bytes(b) => fields(b),
            other => panic!("field {n}: {other:?}"),
        })
        .collect()
}

fn scalars(events: &[Event]) -> Vec<(String, i64, f32)> {
    events
        .iter()
        .flat_map(|e| e.values.iter().map(move |v| (e.step, v)))
        .filter_map(|(step, v)| match field(v, 2) {
            Some(Wire::Fixed32(b)) => Some((string(v, 1), step, f32::from_le_bytes(*b))),
            _ => None,
        })
        .collect()
}

#[test]
fn crc32c_reference_vector() {
    assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    assert_eq!(crc32c(b""), 0);
}

#[test]
fn scalars_read_back_with_tags_steps_and_values() {
    let dir = tempfile::tempdir().unwrap();
    let logdir = dir.path().join("tb");
    let mut tb = Tensorboard::new(&logdir).unwrap();
    let mut want = Vec::new();
    for step in 0..50u64 {
        let loss = 1.0 / (step as f64 + 1.0);
        tb.scalar("train/loss", step * 100, loss);
        want.push(("train/loss".to_string(), (step * 100) as i64, loss as f32));
        if step % 10 == 0 {
            tb.scalar("val/auc5", step * 100, 12.5 + step as f64);
            want.push((
                "val/auc5".to_string(),
                (step * 100) as i64,
                12.5 + step as f32,
            ));
        }
    }
    tb.scalar("train/lr", 1 << 40, 1e-4);
    want.push(("train/lr".to_string(), 1 << 40, 1e-4));
    tb.flush().unwrap();
    // Flushed records are readable while the writer is still open.
    let evs = events(&logdir);
    assert_eq!(evs[0].file_version.as_deref(), Some("brain.Event:2"));
    assert!(evs[0].values.is_empty());
    assert_eq!(scalars(&evs), want);
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    assert!(evs.iter().all(|e| (now - e.wall_time).abs() < 600.0));
    drop(tb);
    assert_eq!(scalars(&events(&logdir)), want);
}

#[test]
fn text_and_hparams_summaries_carry_their_plugin_data() {
    #[derive(serde::Serialize)]
    struct Model {
        experts: usize,
        gate: String,
        pmix: Pmix,
    }
    #[derive(serde::Serialize)]
    struct Pmix {
        alpha: f64,
        enabled: bool,
        stop: Option<u64>,
        sizes: Vec<u32>,
    }
    let dir = tempfile::tempdir().unwrap();
    let mut tb = Tensorboard::new(dir.path()).unwrap();
    let config = Model {
        experts: 3,
        gate: "top1".into(),
        pmix: Pmix {
            alpha: 0.1,
            enabled: true,
            stop: None,
            sizes: vec![2000, 1000],
        },
    };
    tb.hparams(&config, &["val/auc5"]).unwrap();
    tb.text("config", 0, "```toml\n[model]\nexperts = 3\n```");
    tb.scalar("train/loss", 1, 0.5);
    tb.flush().unwrap();
    let evs = events(dir.path());
    // Version, experiment, session start, text, scalar.
    assert_eq!(evs.len(), 5);

    // hparams: Value{tag, metadata{plugin_data{plugin_name "hparams", content}}}.
    let (step, v) = value(&evs, "_hparams_/session_start_info");
    assert_eq!(step, 0);
    let (plugin, content) = plugin_data(v);
    assert_eq!(plugin, "hparams");
    // HParamsPluginData{session_start_info = 3 {hparams = 1: map<string, google.protobuf.Value>}}.
    let start = fields(&bytes(&fields(&content), 3));
    let mut hp: Vec<(String, Vec<(u64, Wire)>)> = messages(&start, 1)
        .iter()
        .map(|entry| (string(entry, 1), fields(&bytes(entry, 2))))
        .collect();
    hp.sort_by(|a, b| a.0.cmp(&b.0));
    let keys: Vec<&str> = hp.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "experts",
            "gate",
            "pmix.alpha",
            "pmix.enabled",
            "pmix.sizes"
        ]
    );
    let number = |v: &[(u64, Wire)]| match field(v, 2) {
        Some(Wire::Fixed64(b)) => f64::from_le_bytes(*b),
        other => panic!("{other:?}"),
    };
    assert_eq!(number(&hp[0].1), 3.0);
    assert_eq!(string(&hp[1].1, 3), "top1");
    assert_eq!(number(&hp[2].1), 0.1);
    assert!(matches!(field(&hp[3].1, 4), Some(Wire::Varint(1))));
    assert_eq!(string(&hp[4].1, 3), "[2000,1000]");

    // text: plugin "text", tensor{dtype DT_STRING = 7, shape [1], string_val}.
    let (_, v) = value(&evs, "config");
    assert_eq!(plugin_data(v).0, "text");
    let tensor = fields(&bytes(v, 8));
    assert!(matches!(field(&tensor, 1), Some(Wire::Varint(7))));
    let dim = fields(&bytes(&fields(&bytes(&tensor, 2)), 2));
    assert!(matches!(field(&dim, 1), Some(Wire::Varint(1))));
    assert_eq!(string(&tensor, 8), "```toml\n[model]\nexperts = 3\n```");

    assert_eq!(scalars(&evs), [("train/loss".to_string(), 1, 0.5)]);
}

#[test]
fn hparams_experiment_lists_the_validation_metrics_only() {
    #[derive(serde::Serialize)]
    struct Config {
        lr: f64,
        gate: String,
        fused: bool,
    }
    let dir = tempfile::tempdir().unwrap();
    let mut tb = Tensorboard::new(dir.path()).unwrap();
    let config = Config {
        lr: 1e-3,
        gate: "top1".into(),
        fused: false,
    };
    tb.hparams(&config, &VAL_METRICS.map(|(tag, _)| tag))
        .unwrap();
    tb.scalar("train/loss", 1, 0.5);
    tb.scalar("experts/stage1_layer0_expert0", 1, 0.25);
    tb.scalar("val/auc5", 1, 12.5);
    tb.flush().unwrap();
    let evs = events(dir.path());

    // Value{tag "_hparams_/experiment", metadata{plugin "hparams"}, tensor: empty DT_FLOAT = 1}.
    let (step, v) = value(&evs, "_hparams_/experiment");
    assert_eq!(step, 0);
    let (plugin, content) = plugin_data(v);
    assert_eq!(plugin, "hparams");
    let tensor = fields(&bytes(v, 8));
    assert!(matches!(field(&tensor, 1), Some(Wire::Varint(1))));
    // HParamsPluginData{version = 1 (0, so absent), experiment = 2}.
    let data = fields(&content);
    assert!(field(&data, 1).is_none());
    let experiment = fields(&bytes(&data, 2));

    // Experiment.metric_infos = 5: MetricInfo{name = 1: MetricName{group = 1, tag = 2}}, the
    // group (the run, relative to this one) empty.
    let metrics: Vec<String> = messages(&experiment, 5)
        .iter()
        .map(|info| {
            let name = fields(&bytes(info, 1));
            assert!(field(&name, 1).is_none(), "group: {name:?}");
            string(&name, 2)
        })
        .collect();
    assert_eq!(
        metrics,
        [
            "val/auc5",
            "val/map5",
            "val/auc10",
            "val/map10",
            "val/auc20",
            "val/map20",
            "val/precision",
            "val/recall",
            "val/f1"
        ]
    );

    // Experiment.hparam_infos = 4: HParamInfo{name = 1, type = 4}, the session start's keys
    // with DATA_TYPE_BOOL = 2 / FLOAT64 = 3 / STRING = 1.
    let hparams: Vec<(String, u64)> = messages(&experiment, 4)
        .iter()
        .map(|info| match field(info, 4) {
            Some(Wire::Varint(t)) => (string(info, 1), *t),
            other => panic!("type: {other:?}"),
        })
        .collect();
    assert_eq!(
        hparams,
        [
            ("fused".to_string(), 2),
            ("gate".to_string(), 1),
            ("lr".to_string(), 3)
        ]
    );
    let (_, start) = value(&evs, "_hparams_/session_start_info");
    let start = fields(&bytes(&fields(&plugin_data(start).1), 3));
    let keys: Vec<String> = messages(&start, 1)
        .iter()
        .map(|entry| string(entry, 1))
        .collect();
    assert_eq!(keys, ["fused", "gate", "lr"]);
}

#[test]
fn every_writer_gets_its_own_file() {
    let dir = tempfile::tempdir().unwrap();
    let a = Tensorboard::new(dir.path()).unwrap();
    let b = Tensorboard::new(dir.path()).unwrap();
    assert_ne!(a.path(), b.path());
    assert_eq!(a.path().parent().unwrap(), dir.path());
}

#[test]
fn an_unusable_directory_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, "x").unwrap();
    let logdir = file.join("tb");
    let msg = Tensorboard::new(&logdir).err().unwrap().to_string();
    assert!(msg.contains(&logdir.display().to_string()), "{msg}");
}
