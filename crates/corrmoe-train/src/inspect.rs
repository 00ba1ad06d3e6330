//! Looking into checkpoints: the model they hold and a digest of its parameters, so two runs
//! (or a resumed and an uninterrupted one) can be compared by one line.

use std::path::Path;

use anyhow::Context;
use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use corrmoe_config::Experiment;
use corrmoe_model::CorrMoe;
use sha2::{Digest, Sha256};

use crate::checkpoint;
use crate::trainer::{TrainerState, load_model};

/// SHA-256 over every parameter and running statistic (module path, shape, f32 values), in
/// module order.
pub fn param_digest<M: Module>(model: &M) -> String {
    struct Hash(Sha256, Vec<String>);
    impl ModuleVisitor for Hash {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.1.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.1.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let values: Vec<f32> = param
                .val()
                .into_data()
                .convert::<f32>()
                .try_into_vec()
                .expect("f32");
            self.0.update(self.1.join(".").as_bytes());
            for d in param.shape().to_vec() {
                self.0.update((d as u64).to_le_bytes());
            }
            for v in values {
                self.0.update(v.to_le_bytes());
            }
        }
    }
    let mut h = Hash(Sha256::new(), Vec::new());
    model.visit(&mut h);
    h.0.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The trainer state and the model of a checkpoint file, built on `device`.
pub fn load_checkpoint_model(
    file: &Path,
    device: &Device,
) -> anyhow::Result<(TrainerState, CorrMoe)> {
    let ck = checkpoint::load::<TrainerState>(file)?;
    let exp = Experiment::from_toml_str(&ck.state.config)
        .with_context(|| format!("{}: stored configuration", file.display()))?;
    let model = CorrMoe::new(&exp.model, device);
    let model = load_model(
        model,
        ck.section("model").context("checkpoint has no model")?,
        file,
    )?;
    Ok((ck.state, model))
}
