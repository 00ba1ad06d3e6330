//! The network as an evaluation method: one pair (batch 1, all N) in, E-hat and the full-size
//! distances out.

use burn::prelude::*;
use corrmoe_data::Batch;
use corrmoe_model::{CorrMoe, PmixNoise};

use crate::eval::Prediction;

fn host(t: Tensor<2>) -> anyhow::Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec()
        .map_err(|e| anyhow::anyhow!("reading a result back from the device: {e:?}"))
}

/// `model` should be a `valid()` copy (batch norm on running statistics, PMix off).
pub fn predict(model: &CorrMoe, batch: &Batch, device: &Device) -> anyhow::Result<Prediction> {
    let xs = Tensor::<3>::from_data(TensorData::new(batch.xs.clone(), [1, batch.n, 4]), device);
    let out = model.forward(xs, None, &PmixNoise::off());
    let e = host(out.e_hat)?;
    let mut e_hat = [0.0f64; 9];
    for (d, s) in e_hat.iter_mut().zip(e) {
        *d = f64::from(s);
    }
    Ok(Prediction {
        e_hat,
        y_hat: host(out.y_hat)?,
    })
}
