//! `corrmoe-launch summary <sweep dir>`: one row per member (its overrides, status, final and
//! best validation metrics, throughput), best first; printed, and written as `summary.csv` and
//! `summary.md` next to the manifest.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::Value;

use crate::sweep::{Entry, Manifest, Status};

/// The validation records of a run (`metrics.jsonl`), one per iteration (the last written wins,
/// so that records a crashed segment wrote past its checkpoint give way to the resumed ones).
fn validations(run_dir: &Path) -> anyhow::Result<Vec<Value>> {
    let path = run_dir.join("metrics.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(Vec::new());
    };
    let mut by_iteration = std::collections::BTreeMap::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: Value = serde_json::from_str(line)
            .with_context(|| format!("{}:{}: not a JSON record", path.display(), i + 1))?;
        let it = v["iteration"].as_u64().unwrap_or(0);
        by_iteration.insert(it, v);
    }
    Ok(by_iteration.into_values().collect())
}

struct Row {
    entry: Entry,
    metric: String,
    best: Option<(f64, u64)>,
    last: Option<Value>,
}

impl Row {
    fn cells(&self) -> Vec<String> {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
        let last = self.last.as_ref();
        let val = |k: &str, i: Option<usize>| {
            last.and_then(|v| match i {
                Some(i) => v["val"][k][i].as_f64(),
                None => v["val"][k].as_f64(),
            })
        };
        vec![
            self.entry.name.clone(),
            self.entry.overrides.join(" "),
            format!("{:?}", self.entry.status).to_lowercase(),
            self.best
                .map_or("-".into(), |(m, it)| format!("{m:.2} @{it}")),
            last.and_then(|v| v["iteration"].as_u64())
                .map_or("-".into(), |i| i.to_string()),
            f(val("auc", Some(0))),
            f(val("auc", Some(1))),
            f(val("auc", Some(2))),
            f(val("f1", None)),
            f(last.and_then(|v| v["iterations_per_second"].as_f64())),
        ]
    }
}

const HEADER: [&str; 10] = [
    "member",
    "overrides",
    "status",
    "best",
    "final iter",
    "AUC@5",
    "AUC@10",
    "AUC@20",
    "F1",
    "it/s",
];

pub fn run(dir: &Path) -> anyhow::Result<()> {
    let manifest = Manifest::read(dir)?;
    let mut rows = Vec::new();
    for entry in manifest.members {
        let records = validations(&entry.run_dir)?;
        let metric = std::fs::read_to_string(entry.run_dir.join("config.resolved.toml"))
            .ok()
            .and_then(|t| corrmoe_config::Experiment::from_toml_str(&t).ok())
            .map_or("selected".into(), |e| e.train.select_metric.to_string());
        let best = records
            .iter()
            .filter_map(|v| Some((v["selected"].as_f64()?, v["iteration"].as_u64()?)))
            .max_by(|a, b| a.0.total_cmp(&b.0));
        rows.push(Row {
            entry,
            metric,
            best,
            last: records.into_iter().last(),
        });
    }
    rows.sort_by(|a, b| {
        let key = |r: &Row| r.best.map_or(f64::NEG_INFINITY, |b| b.0);
        key(b).total_cmp(&key(a))
    });
    let metrics: Vec<&str> = rows.iter().map(|r| r.metric.as_str()).collect();
    let table: Vec<Vec<String>> = rows.iter().map(Row::cells).collect();

    let mut header: Vec<String> = HEADER.iter().map(|s| s.to_string()).collect();
    if let Some(m) = metrics.first().filter(|m| metrics.iter().all(|x| x == *m)) {
        header[3] = format!("best {m}");
    }
    print!("{}", text_table(&header, &table));
    let csv_path = dir.join("summary.csv");
    let md_path = dir.join("summary.md");
    write(&csv_path, &csv(&header, &table))?;
    write(&md_path, &markdown(&header, &table))?;
    let finished = rows
        .iter()
        .filter(|r| r.entry.status == Status::Finished)
        .count();
    eprintln!(
        "{} members ({finished} finished); wrote {} and {}; tensorboard --logdir {}",
        rows.len(),
        csv_path.display(),
        md_path.display(),
        dir.display()
    );
    Ok(())
}

fn write(path: &PathBuf, text: &str) -> anyhow::Result<()> {
    corrmoe_data::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

fn text_table(header: &[String], rows: &[Vec<String>]) -> String {
    let widths: Vec<usize> = (0..header.len())
        .map(|c| {
            rows.iter()
                .map(|r| r[c].len())
                .chain([header[c].len()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |cells: &[String]| {
        let parts: Vec<String> = cells
            .iter()
            .zip(&widths)
            .map(|(c, w)| format!("{c:<w$}"))
            .collect();
        format!("{}\n", parts.join("  ").trim_end())
    };
    let mut out = line(header);
    for r in rows {
        out += &line(r);
    }
    out
}

fn csv(header: &[String], rows: &[Vec<String>]) -> String {
    let quote = |c: &String| {
        if c.contains([',', '"', '\n']) {
            format!("\"{}\"", c.replace('"', "\"\""))
        } else {
            c.clone()
        }
    };
    std::iter::once(header)
        .chain(rows.iter().map(Vec::as_slice))
        .map(|r| r.iter().map(quote).collect::<Vec<_>>().join(",") + "\n")
        .collect()
}

fn markdown(header: &[String], rows: &[Vec<String>]) -> String {
    let row = |r: &[String]| format!("| {} |\n", r.join(" | ").replace('\n', " "));
    let mut out = row(header);
    out += &row(&vec!["---".to_string(); header.len()]);
    for r in rows {
        out += &row(r);
    }
    out
}
