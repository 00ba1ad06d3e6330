//! Parity with the PyTorch reference (`../shared/tools/torch-ref`): the same weights and input
//! in evaluation mode give the same logits, kept sets and E-hat. The fixture was exported once by
//! `tools/parity/export_fixture.py` (weights already in corrmoe's names and layout).

use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use corrmoe_config::ModelConfig;
use corrmoe_model::{CorrMoe, PmixNoise};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/parity.safetensors"
);

fn reference(name: &str) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(FIXTURE).expect("parity fixture");
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("{name} in the fixture"));
    let v = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (v, t.shape().to_vec())
}

fn assert_close(name: &str, got: &[f32], want: &[f32], rel: f32) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= rel * scale.max(w.abs()),
            "{name}[{i}]: {g} vs reference {w}"
        );
    }
}

#[test]
fn matches_the_pytorch_reference_in_evaluation() {
    let device = Device::flex();
    let cfg = ModelConfig {
        channels: 16,
        width: 32,
        stack_depth: 2,
        clusters: 8,
        stem_resblocks: 1,
        ..ModelConfig::default()
    };
    let mut model = CorrMoe::new(&cfg, &device);
    let mut store = SafetensorsStore::from_file(FIXTURE).allow_partial(false);
    let applied = model.load_from(&mut store).expect("weights load");
    assert!(
        applied.missing.is_empty(),
        "not in the fixture: {:?}",
        applied.missing
    );
    assert_eq!(
        applied.applied.len(),
        450,
        "every parameter and running statistic"
    );
    let (xs, dims) = reference("input.xs");
    let (ys, _) = reference("input.ys");
    let (b, n) = (dims[0], dims[1]);
    let out = model.forward(
        Tensor::from_data(TensorData::new(xs, [b, n, 4]), &device),
        Some(Tensor::from_data(TensorData::new(ys, [b, n]), &device)),
        &PmixNoise::off(),
    );
    let host =
        |t: Tensor<2>| -> Vec<f32> { t.into_data().convert::<f32>().try_into_vec().unwrap() };
    for (i, logit) in out.logits.iter().enumerate() {
        assert_close(
            &format!("logits.{i}"),
            &host(logit.clone()),
            &reference(&format!("output.logits.{i}")).0,
            1e-4,
        );
    }
    for (i, kept) in out.kept.iter().enumerate() {
        let got: Vec<f32> = kept
            .clone()
            .float()
            .into_data()
            .convert::<f32>()
            .try_into_vec()
            .unwrap();
        assert_eq!(
            got,
            reference(&format!("output.kept{}", i + 1)).0,
            "kept set of stage {}",
            i + 1
        );
    }
    assert_close(
        "y_hat",
        &host(out.y_hat),
        &reference("output.y_hat").0,
        1e-4,
    );
    let (want, _) = reference("output.e_hat");
    let got = host(out.e_hat);
    for s in 0..b {
        let (g, w) = (&got[s * 9..s * 9 + 9], &want[s * 9..s * 9 + 9]);
        let sign = if g.iter().zip(w).map(|(a, b)| a * b).sum::<f32>() < 0.0 {
            -1.0
        } else {
            1.0
        };
        let g: Vec<f32> = g.iter().map(|v| v * sign).collect();
        assert_close(&format!("e_hat[{s}]"), &g, w, 1e-4);
    }
}
