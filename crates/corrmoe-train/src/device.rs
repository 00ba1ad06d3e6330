//! From the configuration's device string to a burn device.

use burn::prelude::{Device, Tensor};
use corrmoe_config::DeviceSpec;

/// `cpu` is burn's flex backend; `cuda:i` and `wgpu` need builds with those features.
pub fn device(spec: &DeviceSpec) -> anyhow::Result<Device> {
    match spec {
        DeviceSpec::Cpu => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        DeviceSpec::Cuda(i) => Ok(Device::cuda(*i)),
        #[cfg(not(feature = "cuda"))]
        DeviceSpec::Cuda(i) => anyhow::bail!(
            "run.device = \"cuda:{i}\" but this corrmoe was built without CUDA support; \
             rebuild with `--features cuda` or pass `--device cpu`"
        ),
        // wgpu's own choice of adapter; `CUBECL_WGPU_DEFAULT_DEVICE=Cpu` picks lavapipe
        #[cfg(feature = "wgpu")]
        DeviceSpec::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        DeviceSpec::Wgpu => anyhow::bail!(
            "run.device = \"wgpu\" but this corrmoe was built without the `wgpu` feature"
        ),
    }
}

/// A float tensor's values on the host, as f32: one read-back from the device.
pub fn to_host<const D: usize>(t: Tensor<D>) -> anyhow::Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec()
        .map_err(|e| anyhow::anyhow!("reading values back from the device: {e:?}"))
}
