//! Trained weights as safetensors, so a model trained here can be used by other tools (and one
//! made elsewhere loaded here).
//!
//! Tensor names are burn's module paths joined with dots, the same paths [`param_values`] and
//! `param-digest` use (e.g. `stage1.stem_bn.running_mean`); batch-norm running statistics are
//! included. Values are f32 in burn's layouts: a linear layer's `weight` is `[d_in, d_out]`
//! (`y = x W + b`, the transpose of PyTorch's), features are channels-last. The metadata holds
//! the resolved experiment TOML under [`CONFIG_KEY`] (the file is self-contained: it says which
//! network to build) and the iteration under [`ITERATION_KEY`]. A file may store its tensors as
//! f16 ([`to_f16`]: half the size, for shipping); loading widens them to f32.
//!
//! [`param_values`]: crate::inspect::param_values

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use corrmoe_config::Experiment;
use corrmoe_model::CorrMoe;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use crate::checkpoint;
use crate::error::{Context, Result, TrainError, ensure};
use crate::inspect::load_checkpoint_model;

/// Metadata key of the resolved experiment TOML.
pub const CONFIG_KEY: &str = "corrmoe.config";
/// Metadata key of the training iteration the weights come from.
pub const ITERATION_KEY: &str = "corrmoe.iteration";

/// The safetensors bytes of `model`, with `config` (resolved TOML) and `iteration` (where known)
/// as metadata.
pub fn to_safetensors(model: &CorrMoe, config: &str, iteration: Option<u64>) -> Result<Vec<u8>> {
    let mut store = SafetensorsStore::from_bytes(None).metadata(CONFIG_KEY, config);
    if let Some(i) = iteration {
        store = store.metadata(ITERATION_KEY, i.to_string());
    }
    model
        .save_into(&mut store)
        .context("collecting the model's tensors")?;
    store.get_bytes().context("serialising safetensors")
}

/// The same safetensors file with every f32 tensor stored as f16 (round to nearest), metadata kept.
pub fn to_f16(bytes: &[u8]) -> Result<Vec<u8>> {
    convert(bytes, Dtype::F32, Dtype::F16, |b| {
        half::f16::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .to_le_bytes()
            .to_vec()
    })
}

/// f16 tensors widened to f32 (exactly), for the store that loads burn's f32 parameters.
fn widen_f16(bytes: &[u8]) -> Result<Vec<u8>> {
    convert(bytes, Dtype::F16, Dtype::F32, |b| {
        half::f16::from_le_bytes([b[0], b[1]])
            .to_f32()
            .to_le_bytes()
            .to_vec()
    })
}

/// Rewrites the tensors of dtype `from` element by element; the others and the metadata stay.
fn convert(
    bytes: &[u8],
    from: Dtype,
    to: Dtype,
    element: impl Fn(&[u8]) -> Vec<u8>,
) -> Result<Vec<u8>> {
    let (_, header) = SafeTensors::read_metadata(bytes).context("not a safetensors file")?;
    let file = SafeTensors::deserialize(bytes).context("not a safetensors file")?;
    let width = from.bitsize() / 8;
    let tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = file
        .tensors()
        .into_iter()
        .map(|(name, t)| match t.dtype() == from {
            true => {
                let data = t.data().chunks_exact(width).flat_map(&element).collect();
                (name, to, t.shape().to_vec(), data)
            }
            false => (name, t.dtype(), t.shape().to_vec(), t.data().to_vec()),
        })
        .collect();
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            Ok((name.as_str(), TensorView::new(*dtype, shape.clone(), data)?))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    Ok(safetensors::serialize(views, header.metadata().clone())?)
}

/// A model ready to run, wherever it came from.
pub struct TrainedModel {
    /// The checkpoint or safetensors file it was read from.
    pub file: PathBuf,
    /// The resolved experiment TOML it was trained with.
    pub config: String,
    pub experiment: Experiment,
    /// The training iteration; `None` for a safetensors file that does not record it.
    pub iteration: Option<u64>,
    pub model: CorrMoe,
}

/// Builds the network `bytes` (safetensors) describe and loads its tensors; `file` labels errors.
/// Every tensor of the network must be present with its shape, and no other tensor may be.
pub fn from_safetensors(bytes: Vec<u8>, file: &Path, device: &Device) -> Result<TrainedModel> {
    let f = file.display();
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{f}: not a safetensors file"))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let config = meta
        .get(CONFIG_KEY)
        .with_context(|| {
            format!("{f}: no `{CONFIG_KEY}` metadata (the experiment TOML the weights belong to)")
        })?
        .clone();
    let experiment = Experiment::from_toml_str(&config)
        .with_context(|| format!("{f}: `{CONFIG_KEY}` metadata"))?;
    let iteration = match meta.get(ITERATION_KEY) {
        Some(s) => Some(
            s.parse()
                .with_context(|| format!("{f}: `{ITERATION_KEY}` metadata {s:?}"))?,
        ),
        None => None,
    };
    let bytes = match SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{f}: not a safetensors file"))?
        .tensors()
        .iter()
        .any(|(_, t)| t.dtype() == Dtype::F16)
    {
        true => widen_f16(&bytes).with_context(|| format!("{f}: widening f16 tensors"))?,
        false => bytes,
    };
    let mut model = CorrMoe::new(&experiment.model, device);
    // checked here rather than by the store, for one short message naming the tensor
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .validate(false)
        .allow_partial(true);
    let result = model.load_from(&mut store).with_context(|| f.to_string())?;
    if let Some(e) = result.errors.first() {
        let all = result.errors.len();
        return Err(TrainError::Invalid(format!(
            "{f}: {e} ({all} problems in all)"
        )));
    }
    if let Some((path, _)) = result.missing.first() {
        let all = result.missing.len();
        return Err(TrainError::Invalid(format!(
            "{f}: no tensor `{path}` ({all} missing in all)"
        )));
    }
    ensure!(
        result.unused.is_empty(),
        "{f}: tensors the configured network does not have: {}",
        result.unused.join(", ")
    );
    Ok(TrainedModel {
        file: file.to_path_buf(),
        config,
        experiment,
        iteration,
        model,
    })
}

/// A `.safetensors` file, a checkpoint file, or a run directory (its latest checkpoint, or
/// `best`), built on `device`.
pub fn load_trained(path: &Path, best: bool, device: &Device) -> Result<TrainedModel> {
    if path.extension().is_some_and(|e| e == "safetensors") {
        let bytes = std::fs::read(path).map_err(TrainError::io("reading", path))?;
        return from_safetensors(bytes, path, device);
    }
    let file = checkpoint::resolve(path, best)?;
    let (state, model) = load_checkpoint_model(&file, device)?;
    let experiment = Experiment::from_toml_str(&state.config)
        .with_context(|| format!("{}: stored configuration", file.display()))?;
    Ok(TrainedModel {
        file,
        config: state.config,
        experiment,
        iteration: Some(state.iteration),
        model,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inspect::{param_digest, param_values};

    fn tiny() -> (String, CorrMoe) {
        let exp = corrmoe_config::Loader::default()
            .set(&corrmoe_config::TINY_MODEL)
            .load_str("<string>", "")
            .unwrap();
        let model = CorrMoe::new(&exp.model, &Device::flex());
        (exp.to_toml(), model)
    }

    #[test]
    fn export_then_import_gives_the_same_parameters_under_the_documented_names() {
        let (config, model) = tiny();
        let bytes = to_safetensors(&model, &config, Some(17)).unwrap();

        let file = SafeTensors::deserialize(&bytes).unwrap();
        let mut names: Vec<(String, Vec<usize>)> = file
            .tensors()
            .into_iter()
            .map(|(n, t)| (n, t.shape().to_vec()))
            .collect();
        names.sort();
        let mut expected: Vec<(String, Vec<usize>)> = param_values(&model)
            .into_iter()
            .map(|(p, s, _)| (p, s))
            .collect();
        expected.sort();
        assert_eq!(names, expected);
        assert!(
            names
                .iter()
                .any(|(n, _)| n == "stage1.stem_bn.running_mean")
        );

        // a fresh network has other random weights; the import replaces all of them
        assert_ne!(param_digest(&tiny().1), param_digest(&model));
        let back = from_safetensors(bytes, Path::new("m.safetensors"), &Device::flex()).unwrap();
        assert_eq!(param_digest(&back.model), param_digest(&model));
        assert_eq!(back.iteration, Some(17));
        assert_eq!(back.config, config);
    }

    #[test]
    fn an_f16_file_holds_half_the_bytes_and_loads_the_rounded_weights() {
        let (config, model) = tiny();
        let bytes = to_safetensors(&model, &config, Some(3)).unwrap();
        let small = to_f16(&bytes).unwrap();
        let file = SafeTensors::deserialize(&small).unwrap();
        assert!(file.tensors().iter().all(|(_, t)| t.dtype() == Dtype::F16));
        let data = |b: &[u8]| -> usize {
            let f = SafeTensors::deserialize(b).unwrap();
            f.tensors().iter().map(|(_, t)| t.data().len()).sum()
        };
        assert_eq!(2 * data(&small), data(&bytes));

        let back = from_safetensors(small, Path::new("m.safetensors"), &Device::flex()).unwrap();
        assert_eq!(
            (back.iteration, back.config.as_str()),
            (Some(3), config.as_str())
        );
        let (before, after) = (param_values(&model), param_values(&back.model));
        assert_eq!(before.len(), after.len());
        for ((name, _, a), (_, _, b)) in before.iter().zip(&after) {
            for (x, y) in a.iter().zip(b) {
                let rounded = half::f16::from_f32(*x).to_f32();
                assert_eq!(rounded, *y, "{name}: {x} widened back as {y}");
            }
        }
    }

    #[test]
    fn a_file_for_another_network_or_without_its_configuration_is_refused() {
        let (config, model) = tiny();
        let wider = config.replace("width = 16", "width = 32");
        assert_ne!(wider, config);
        let bytes = to_safetensors(&model, &wider, None).unwrap();
        let err = from_safetensors(bytes, Path::new("m.safetensors"), &Device::flex())
            .err()
            .unwrap();
        let text = err.to_string();
        assert!(
            text.starts_with("m.safetensors: Shape mismatch for '"),
            "{text}"
        );

        let mut store = SafetensorsStore::from_bytes(None);
        model.save_into(&mut store).unwrap();
        let err = from_safetensors(
            store.get_bytes().unwrap(),
            Path::new("m.safetensors"),
            &Device::flex(),
        )
        .err()
        .unwrap();
        assert!(err.to_string().contains(CONFIG_KEY), "{err}");
    }
}
