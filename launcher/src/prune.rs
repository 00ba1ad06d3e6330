//! `corrmoe-launch prune`: a trained model cleans correspondences for downstream tools
//! (structure from motion, localisation). Reads an OANet-layout dump or a text file of pixel
//! matches, writes per pair the inlier mask, the solver's weights, E-hat and the recovered pose,
//! as JSON or HDF5. The decisions are `eval`'s, made by `corrmoe_train::prune`: the same network
//! pass, thresholds and pose paths.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use burn::prelude::*;
use clap::Args;
use corrmoe_config::DeviceSpec;
use corrmoe_data::reconstruction::Intrinsics;
use corrmoe_data::{AtomicFile, Dump};
use corrmoe_geometry::Pose;
use corrmoe_model::CorrMoe;
use corrmoe_model::min_points;
use corrmoe_train::device::device;
use corrmoe_train::eval;
use corrmoe_train::export::{TrainedModel, load_trained};
use corrmoe_train::inspect::param_digest;
use corrmoe_train::prune::{Input, Pruned, prune};
use hdf5::types::VarLenUnicode;
use nalgebra::{Matrix3, Vector3};
use serde_json::{Value, json};

#[derive(Args)]
pub struct PruneArgs {
    /// Run directory, checkpoint file, or exported `.safetensors` of the model.
    pub model: PathBuf,
    /// Correspondences: an OANet-layout dump (`.h5`/`.hdf5`), or a text file of pixel matches
    /// `x1 y1 x2 y2`, one per line (whitespace or commas; `#` starts a comment).
    #[arg(long)]
    pub input: PathBuf,
    /// Result file: `.json`, or `.h5`/`.hdf5` (one group per pair).
    #[arg(long)]
    pub output: PathBuf,
    /// Device for the network: `cpu`, `cuda`, `cuda:<i>`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Also write the RANSAC-refined pose (as `eval --ransac` computes it).
    #[arg(long)]
    pub ransac: bool,
    /// Skip pairs with fewer matches than the network needs (with a warning) instead of failing.
    #[arg(long)]
    pub skip_invalid: bool,
    /// Use the best checkpoint of a run directory instead of the latest.
    #[arg(long)]
    pub best: bool,
    /// For text input.
    #[command(flatten)]
    pub cameras: Cameras,
    /// Most pairs per network pass (pairs with equal N share a pass).
    #[arg(long, default_value_t = 8, value_parser = crate::flags::positive)]
    pub batch: usize,
}

/// The intrinsics of the two images, in pixels (`prune`'s text input, `match`).
#[derive(Args)]
pub struct Cameras {
    /// Intrinsics of image 1.
    #[arg(long, value_name = "FX,FY,CX,CY")]
    pub k1: Option<String>,
    /// Intrinsics of image 2.
    #[arg(long, value_name = "FX,FY,CX,CY")]
    pub k2: Option<String>,
    /// Intrinsics of both images: two lines, each `fx fy cx cy` or the nine entries of K row by
    /// row. With `match --images`: a line per image, its file name, then the same numbers
    /// (one PINHOLE camera per image size and K).
    #[arg(long, conflicts_with_all = ["k1", "k2"])]
    pub cameras: Option<PathBuf>,
}

impl Cameras {
    fn given(&self) -> bool {
        self.k1.is_some() || self.k2.is_some() || self.cameras.is_some()
    }

    /// K of both images, `None` if none was given.
    pub fn intrinsics(&self) -> anyhow::Result<Option<(Matrix3<f64>, Matrix3<f64>)>> {
        intrinsics(
            self.k1.as_deref(),
            self.k2.as_deref(),
            self.cameras.as_deref(),
        )
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Json,
    Hdf5,
}

fn is_hdf5(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "h5" || e == "hdf5")
}

fn output_format(path: &Path) -> anyhow::Result<Format> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("json") => Ok(Format::Json),
        Some("h5" | "hdf5") => Ok(Format::Hdf5),
        _ => bail!(
            "--output {}: give a .json, .h5 or .hdf5 file",
            path.display()
        ),
    }
}

pub fn run(args: &PruneArgs) -> anyhow::Result<()> {
    let format = output_format(&args.output)?;
    let dev = device(&args.device.parse::<DeviceSpec>()?)?;
    let trained = load_trained(&args.model, args.best, &dev)?;
    let min = min_points(&trained.experiment.model);
    let (pairs, skipped) = read_input(args, min)?;
    let model = trained.model.valid();
    let cfg = &trained.experiment.eval;
    let pruned = prune(&model, &pairs, cfg, args.ransac, args.batch, &dev)?;

    let header = header(&trained, &model, json!(args.input.display().to_string()));
    commit(&args.output, |tmp| match format {
        Format::Json => write_json(tmp, header, &pairs, &pruned, &skipped),
        Format::Hdf5 => write_hdf5(tmp, &header, &pairs, &pruned, &skipped),
    })?;
    let inliers: usize = pruned
        .iter()
        .map(|p| p.mask.iter().filter(|&&m| m).count())
        .sum();
    eprintln!(
        "pruned {} pairs ({} skipped, {} of {} matches kept as inliers); wrote {}",
        pruned.len(),
        skipped.len(),
        inliers,
        pairs.iter().map(Input::n).sum::<usize>(),
        args.output.display()
    );
    Ok(())
}

/// What every result file says first: the model, its weights' digest, the input, the thresholds.
pub fn header(trained: &TrainedModel, model: &CorrMoe, input: Value) -> Value {
    let cfg = &trained.experiment.eval;
    json!({
        "model": trained.file.display().to_string(),
        "iteration": trained.iteration,
        "param_digest": param_digest(model),
        "input": input,
        "pose_threshold": cfg.pose_threshold,
        "inlier_threshold": cfg.inlier_threshold,
        "ransac_threshold": eval::ransac_threshold_label(cfg),
        "ransac_guided": cfg.ransac_guided,
    })
}

/// A pair left out under `--skip-invalid`.
pub struct Skipped {
    index: usize,
    name: Option<String>,
    n: usize,
}

/// The pairs to prune and those skipped; every pair's size is checked before the network runs.
fn read_input(args: &PruneArgs, min: usize) -> anyhow::Result<(Vec<Input>, Vec<Skipped>)> {
    let file = args.input.display();
    let mut pairs = Vec::new();
    let mut skipped = Vec::new();
    let mut check = |input: Input| -> anyhow::Result<()> {
        let n = input.n();
        if n >= min {
            pairs.push(input);
            return Ok(());
        }
        let what = format!(
            "{file}: {}: only {n} matches, the network needs at least {min}",
            input.label()
        );
        ensure!(args.skip_invalid, "{what} (pass --skip-invalid to skip it)");
        eprintln!("warning: {what}; skipped");
        skipped.push(Skipped {
            index: input.index,
            name: input.name,
            n,
        });
        Ok(())
    };
    if is_hdf5(&args.input) {
        ensure!(
            !args.cameras.given(),
            "{file}: a dump holds normalised coordinates; --k1, --k2 and --cameras are for text input"
        );
        let dump = Dump::open(&args.input, 0)?;
        for index in 0..dump.len() {
            let pair = dump.read_pair(index)?;
            check(Input {
                index,
                intrinsics: pair.cameras(),
                name: pair.name,
                scene: pair.scene,
                xs: pair.xs.into_iter().flatten().collect(),
            })?;
        }
    } else {
        let (k1, k2) = args.cameras.intrinsics()?
            .with_context(|| {
                format!(
                    "{file}: pixel matches need the intrinsics of both images: --k1 and --k2, or --cameras"
                )
            })?;
        let (inv1, inv2) = (inverse(&k1, "image 1")?, inverse(&k2, "image 2")?);
        let xs = read_matches(&args.input)?
            .into_iter()
            .flat_map(|[x1, y1, x2, y2]| {
                let a = inv1 * Vector3::new(x1, y1, 1.0);
                let b = inv2 * Vector3::new(x2, y2, 1.0);
                [a.x, a.y, b.x, b.y].map(|v| v as f32)
            })
            .collect();
        check(Input {
            index: 0,
            name: args
                .input
                .file_name()
                .map(|n| n.to_string_lossy().into_owned()),
            scene: None,
            xs,
            intrinsics: Some((k1, k2)),
        })?;
    }
    ensure!(!pairs.is_empty() || !skipped.is_empty(), "{file}: no pairs");
    Ok((pairs, skipped))
}

/// The numbers of a text line (whitespace or commas), up to a `#`.
pub fn numbers(line: &str, at: &str) -> anyhow::Result<Vec<f64>> {
    let text = line.split('#').next().unwrap_or("");
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .map(|s| match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => bail!("{at}: {s:?} is not a finite number"),
        })
        .collect()
}

/// The non-empty lines of a text file as numbers, each with its `file:line` label.
pub fn number_lines(path: &Path) -> anyhow::Result<Vec<(String, Vec<f64>)>> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let at = format!("{}:{}", path.display(), i + 1);
        let values = numbers(line, &at)?;
        if !values.is_empty() {
            lines.push((at, values));
        }
    }
    Ok(lines)
}

fn read_matches(path: &Path) -> anyhow::Result<Vec<[f64; 4]>> {
    number_lines(path)?
        .into_iter()
        .map(|(at, v)| {
            <[f64; 4]>::try_from(v.as_slice()).map_err(|_| {
                anyhow::anyhow!("{at}: expected 4 numbers `x1 y1 x2 y2`, found {}", v.len())
            })
        })
        .collect()
}

/// K from `fx fy cx cy` or its nine entries row by row ([`Intrinsics`]); `at` names the source.
pub fn camera(v: &[f64], at: &str) -> anyhow::Result<Matrix3<f64>> {
    let Some(intrinsics) = Intrinsics::from_numbers(v) else {
        bail!(
            "{at}: expected `fx,fy,cx,cy` or the 9 entries of K, found {} numbers",
            v.len()
        );
    };
    Ok(Matrix3::from_row_slice(intrinsics.k().as_flattened()))
}

/// The intrinsics given by `--cameras` (two lines) or by `--k1` and `--k2`; `None` if neither.
fn intrinsics(
    k1: Option<&str>,
    k2: Option<&str>,
    cameras: Option<&Path>,
) -> anyhow::Result<Option<(Matrix3<f64>, Matrix3<f64>)>> {
    if let Some(path) = cameras {
        let lines = number_lines(path)?;
        ensure!(
            lines.len() == 2,
            "{}: expected two cameras (lines), found {}",
            path.display(),
            lines.len()
        );
        return Ok(Some((
            camera(&lines[0].1, &lines[0].0)?,
            camera(&lines[1].1, &lines[1].0)?,
        )));
    }
    match (k1, k2) {
        (Some(k1), Some(k2)) => Ok(Some((
            camera(&numbers(k1, "--k1")?, "--k1")?,
            camera(&numbers(k2, "--k2")?, "--k2")?,
        ))),
        (None, None) => Ok(None),
        (Some(_), None) => bail!("--k1 is given without --k2: give the intrinsics of both images"),
        (None, Some(_)) => bail!("--k2 is given without --k1: give the intrinsics of both images"),
    }
}

/// K^-1, so `K^-1 [x y 1]` normalises a pixel as the training dumps are normalised.
pub fn inverse(k: &Matrix3<f64>, which: &str) -> anyhow::Result<Matrix3<f64>> {
    ensure!(
        k[(2, 0)] == 0.0 && k[(2, 1)] == 0.0 && k[(2, 2)] == 1.0,
        "the intrinsics of {which} must end in the row `0 0 1`"
    );
    k.try_inverse()
        .with_context(|| format!("the intrinsics of {which} are singular"))
}

/// Writes `path` through `write` into an [`AtomicFile`]: a failure leaves nothing behind.
pub fn commit(path: &Path, write: impl FnOnce(&Path) -> anyhow::Result<()>) -> anyhow::Result<()> {
    let file = AtomicFile::new(path)?;
    write(file.tmp())
        .and_then(|()| Ok(file.commit()?))
        .with_context(|| format!("writing {}", path.display()))
}

fn matrix_json(m: &Matrix3<f64>) -> Value {
    json!(
        (0..3)
            .map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]])
            .collect::<Vec<_>>()
    )
}

pub fn pose_json(pose: &Option<Pose>) -> Value {
    match pose {
        Some(p) => json!({"r": matrix_json(&p.r), "t": [p.t.x, p.t.y, p.t.z]}),
        None => Value::Null,
    }
}

fn write_json(
    path: &Path,
    doc: Value,
    pairs: &[Input],
    pruned: &[Pruned],
    skipped: &[Skipped],
) -> anyhow::Result<()> {
    write_json_value(path, &json_doc(doc, pairs, pruned, skipped))
}

/// Pretty JSON with a final newline.
pub fn write_json_value(path: &Path, doc: &Value) -> anyhow::Result<()> {
    let mut text = serde_json::to_string_pretty(doc)?;
    text.push('\n');
    Ok(fs::write(path, text)?)
}

/// The result document: the header's keys, `pairs` (one object per pruned pair, input order) and
/// `skipped`.
pub fn json_doc(mut doc: Value, pairs: &[Input], pruned: &[Pruned], skipped: &[Skipped]) -> Value {
    let results: Vec<Value> = pairs
        .iter()
        .zip(pruned)
        .map(|(input, p)| {
            let mut pair = json!({
                "index": input.index,
                "name": input.name,
                "scene": input.scene,
                "n": input.n(),
                "inliers": p.mask.iter().filter(|&&m| m).count(),
                "mask": p.mask,
                "weights": p.weights,
                "y_hat": p.y_hat,
                "e_hat": matrix_json(&Matrix3::from_row_slice(&p.e_hat)),
                "pose": pose_json(&p.pose),
            });
            if let Some(r) = &p.ransac {
                pair["ransac_pose"] = pose_json(r);
            }
            pair
        })
        .collect();
    doc["pairs"] = json!(results);
    doc["skipped"] = json!(
        skipped
            .iter()
            .map(|s| json!({"index": s.index, "name": s.name, "n": s.n}))
            .collect::<Vec<_>>()
    );
    doc
}

fn str_attr(loc: &hdf5::Location, key: &str, value: &str) -> anyhow::Result<()> {
    let v: VarLenUnicode = value
        .parse()
        .map_err(|e| anyhow::anyhow!("attribute `{key}`: {e}"))?;
    loc.new_attr::<VarLenUnicode>()
        .create(key)
        .and_then(|a| a.write_scalar(&v))
        .with_context(|| format!("attribute `{key}`"))
}

fn dataset<T: hdf5::H5Type>(
    g: &hdf5::Group,
    key: &str,
    shape: &[usize],
    data: &[T],
) -> anyhow::Result<()> {
    g.new_dataset::<T>()
        .shape(shape)
        .create(key)
        .and_then(|ds| ds.write_raw(data))
        .with_context(|| format!("dataset `{}/{key}`", g.name()))
}

fn pose_datasets(g: &hdf5::Group, suffix: &str, pose: &Option<Pose>) -> anyhow::Result<()> {
    if let Some(p) = pose {
        let r: Vec<f64> = (0..9).map(|k| p.r[(k / 3, k % 3)]).collect();
        dataset(g, &format!("R{suffix}"), &[3, 3], &r)?;
        dataset(g, &format!("t{suffix}"), &[3], p.t.as_slice())?;
    }
    Ok(())
}

/// HDF5: the header as root attributes, a root `skipped` dataset of pair indices, and one group
/// per pruned pair named by its input index (see the README for the datasets).
fn write_hdf5(
    path: &Path,
    header: &Value,
    pairs: &[Input],
    pruned: &[Pruned],
    skipped: &[Skipped],
) -> anyhow::Result<()> {
    let file = hdf5::File::create(path)?;
    for (key, value) in header.as_object().expect("an object") {
        match value {
            Value::String(s) => str_attr(&file, key, s)?,
            Value::Number(x) => file
                .new_attr::<f64>()
                .create(key.as_str())
                .and_then(|a| a.write_scalar(&x.as_f64().expect("a number")))
                .with_context(|| format!("attribute `{key}`"))?,
            Value::Bool(b) => file
                .new_attr::<u8>()
                .create(key.as_str())
                .and_then(|a| a.write_scalar(&u8::from(*b)))
                .with_context(|| format!("attribute `{key}`"))?,
            _ => {} // an unknown iteration
        }
    }
    let skipped: Vec<u64> = skipped.iter().map(|s| s.index as u64).collect();
    file.new_dataset::<u64>()
        .shape([skipped.len()])
        .create("skipped")
        .and_then(|ds| ds.write_raw(&skipped))
        .context("dataset `skipped`")?;
    for (input, p) in pairs.iter().zip(pruned) {
        let n = input.n();
        let g = file
            .create_group(&input.index.to_string())
            .with_context(|| format!("group of {}", input.label()))?;
        for (key, value) in [("name", &input.name), ("scene", &input.scene)] {
            if let Some(v) = value {
                str_attr(&g, key, v)?;
            }
        }
        let mask: Vec<u8> = p.mask.iter().map(|&m| u8::from(m)).collect();
        dataset(&g, "mask", &[n], &mask)?;
        dataset(&g, "weights", &[n], &p.weights)?;
        dataset(&g, "y_hat", &[n], &p.y_hat)?;
        dataset(&g, "e_hat", &[3, 3], &p.e_hat)?;
        pose_datasets(&g, "", &p.pose)?;
        if let Some(r) = &p.ransac {
            pose_datasets(&g, "_ransac", r)?;
        }
    }
    Ok(file.close()?)
}
