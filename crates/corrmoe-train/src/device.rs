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
            configure_gpu(spec);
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
            configure_gpu(spec);
            Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
        }
        #[cfg(not(feature = "wgpu"))]
        DeviceSpec::Wgpu => Err(TrainError::Invalid(
            "run.device = \"wgpu\" but this corrmoe was built without the `wgpu` feature".into(),
        )),
    }
}

/// burn's and cubecl's configuration, set before the device's first use, and the first steps
/// announced once per process, since a run's first steps on a GPU are silent for minutes otherwise
/// (on an H200 the first step at B=32, N=2000 spent over 260 s tuning matrix products).
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn configure_gpu(spec: &DeviceSpec) {
    configure_fusion();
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

/// How many independent blocks burn-fusion's search keeps open at once (burn's default is 5).
/// A GPU training step waits on fusion's server thread, which after each block it runs matches
/// every operation still pending against its cached plans again; more open blocks keep more
/// operations pending. At 2 an H200's step took 673-758 ms rather than 895 ms, and over lavapipe
/// the server worked 423 ms a step rather than 623 ms, run after run (docs/performance.md).
pub const FUSION_MAX_BLOCKS: usize = 2;

/// Sets burn's configuration (see [`fusion_config`]). Like cubecl's, it is read once, at the
/// first device use; a later call changes nothing.
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn configure_fusion() {
    use burn::BurnConfig;
    use cubecl_runtime::config::RuntimeConfig;
    let file = std::env::current_dir().is_ok_and(|cwd| burn_toml_above(&cwd));
    let found = file.then(BurnConfig::from_current_dir);
    BurnConfig::try_set(fusion_config(found).override_from_env());
}

/// Whether `dir` or a parent holds a file burn reads its configuration from.
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn burn_toml_above(dir: &std::path::Path) -> bool {
    use cubecl_runtime::config::RuntimeConfig;
    let names = burn::BurnConfig::file_names();
    dir.ancestors()
        .any(|d| names.iter().any(|name| d.join(name).is_file()))
}

/// burn's configuration as a `burn.toml` (in the working directory or a parent) gives it, or,
/// where there is none (`None`), burn's default with [`FUSION_MAX_BLOCKS`].
#[cfg(any(feature = "cuda", feature = "wgpu"))]
fn fusion_config(found: Option<burn::BurnConfig>) -> burn::BurnConfig {
    found.unwrap_or_else(|| {
        serde_json::from_value(serde_json::json!({
            "fusion": { "beam_search": { "max_blocks": FUSION_MAX_BLOCKS } }
        }))
        .expect("burn's configuration takes a partial fusion section")
    })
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
    use super::{
        FUSION_MAX_BLOCKS, burn_toml_above, configure_cubecl, configure_fusion, fusion_config,
    };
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

    /// burn-fusion searches with corrmoe's number of open blocks (no burn.toml above the crate).
    #[test]
    fn fusion_searches_with_corrmoes_open_blocks() {
        configure_fusion();
        let config = burn::runtime_config();
        assert_eq!(config.fusion().beam_search.max_blocks, FUSION_MAX_BLOCKS);
    }

    /// A burn.toml is kept as burn reads it, whatever it sets.
    #[test]
    fn a_burn_toml_keeps_burns_own_reading() {
        let file = |v: serde_json::Value| serde_json::from_value::<burn::BurnConfig>(v).unwrap();
        let blocks = |c: burn::BurnConfig| c.fusion().beam_search.max_blocks;
        let five = file(serde_json::json!({"fusion": {"beam_search": {"max_blocks": 5}}}));
        assert_eq!(blocks(fusion_config(Some(five))), 5);
        let other = file(serde_json::json!({"fusion": {"growth_patience": 8}}));
        assert_eq!(blocks(fusion_config(Some(other))), 5);
        assert_eq!(blocks(fusion_config(None)), FUSION_MAX_BLOCKS);
        // found in the working directory or any parent, as burn looks for it
        let tmp = tempfile::tempdir().unwrap();
        let below = tmp.path().join("runs/a");
        std::fs::create_dir_all(&below).unwrap();
        assert!(!burn_toml_above(&below));
        std::fs::write(tmp.path().join("burn.toml"), "[fusion]\n").unwrap();
        assert!(burn_toml_above(&below) && burn_toml_above(tmp.path()));
    }
}
