//! From the configuration's device string to a burn device.

use burn::prelude::{Device, Int, Tensor};
use corrmoe_config::DeviceSpec;

use crate::error::{Result, TrainError};

/// `cpu` is burn's flex backend; `cuda:i` and `wgpu` need builds with those features.
pub fn device(spec: &DeviceSpec) -> Result<Device> {
    match spec {
        DeviceSpec::Cpu => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        DeviceSpec::Cuda(i) => {
            let gpus = corrmoe_dist::visible_gpus();
            crate::error::ensure!(
                *i < gpus,
                "run.device = \"cuda:{i}\" but this machine has {gpus} CUDA devices{}; pass \
                 `--device cpu` to run on the CPU",
                if gpus == 0 {
                    " (no CUDA driver library, libcuda.so, on the library path, or no GPU)"
                } else {
                    ""
                }
            );
            announce_first_steps(spec);
            Ok(Device::cuda(*i))
        }
        #[cfg(not(feature = "cuda"))]
        DeviceSpec::Cuda(i) => Err(TrainError::Invalid(format!(
            "run.device = \"cuda:{i}\" but this corrmoe was built without CUDA support; \
             rebuild with `--features cuda` or pass `--device cpu`"
        ))),
        // wgpu's own choice of adapter; `CUBECL_WGPU_DEFAULT_DEVICE=Cpu` picks lavapipe
        #[cfg(feature = "wgpu")]
        DeviceSpec::Wgpu => {
            announce_first_steps(spec);
            Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
        }
        #[cfg(not(feature = "wgpu"))]
        DeviceSpec::Wgpu => Err(TrainError::Invalid(
            "run.device = \"wgpu\" but this corrmoe was built without the `wgpu` feature".into(),
        )),
    }
}

/// Said once per process, since a run's first steps on a GPU are silent for minutes otherwise (on
/// an H200 the first step at B=32, N=2000 spent over 260 s tuning matrix products).
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn announce_first_steps(spec: &DeviceSpec) {
    if configure_cubecl(|_| ()).is_some() {
        let what = if cfg!(feature = "autotune") {
            "compile and autotune this GPU's kernels, minutes on a cold cache"
        } else {
            "compile this GPU's kernels (a build without the `autotune` feature)"
        };
        tracing::info!(
            "{spec}: the first steps {what} (README: Building with CUDA); later runs on \
             this machine read the cache"
        );
    }
}

/// Sets cubecl's configuration, as cubecl itself would read it (`cubecl.toml` in the working
/// directory or a parent, `CUBECL_*`), with the compiled-kernel cache on: cubecl's default keeps
/// only autotune results, so every run would compile every kernel again with NVRTC, most of a cold
/// first step. `edit` changes it further before it is set. cubecl reads its configuration once,
/// at the first device use: `None` when that has happened (the configuration in force is kept),
/// else what `edit` returned.
#[cfg(any(feature = "cuda", feature = "wgpu"))]
pub fn configure_cubecl<T>(
    edit: impl FnOnce(&mut cubecl_runtime::config::CubeClRuntimeConfig) -> T,
) -> Option<T> {
    use cubecl_runtime::config::{CubeClRuntimeConfig, RuntimeConfig};
    let mut config = CubeClRuntimeConfig::from_current_dir().override_from_env();
    config.compilation.cache = true;
    let edited = edit(&mut config);
    CubeClRuntimeConfig::try_set(config).then_some(edited)
}

pub use corrmoe_dist::to_host;

/// An integer tensor's values on the host (the network's indices and expert choices): one
/// read-back from the device.
pub fn indices_to_host<const D: usize>(t: Tensor<D, Int>) -> Result<Vec<i64>> {
    t.into_data()
        .convert::<i64>()
        .try_into_vec()
        .map_err(TrainError::Indices)
}

#[cfg(all(test, any(feature = "cuda", feature = "wgpu")))]
mod tests {
    use super::configure_cubecl;
    use cubecl_runtime::config::{CubeClRuntimeConfig, RuntimeConfig};

    /// The configuration is set once, before any device use, with the kernel cache on; a later
    /// call (the device after `bench` set its loggers) keeps it.
    #[test]
    fn cubecl_is_configured_once_with_the_kernel_cache_on() {
        let logged = configure_cubecl(|c| {
            c.autotune.logger.append = true;
            c.compilation.cache
        });
        assert_eq!(logged, Some(true));
        assert_eq!(configure_cubecl(|_| ()), None);
        let config = CubeClRuntimeConfig::get();
        assert!(config.compilation.cache && config.autotune.logger.append);
    }
}
