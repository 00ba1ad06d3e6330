//! Parsing of `run.device`.

use std::fmt;
use std::str::FromStr;

use crate::error::{ConfigError, IN_MEMORY};
use crate::schema::RunConfig;

/// A parsed `run.device`. `"cuda"` means `"cuda:0"`; with several workers on a node, worker
/// `r` uses the GPU `index + r` (see [`DeviceSpec::for_local_rank`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
    /// burn's wgpu backend (a build with the `wgpu` feature): the same kernel generator and
    /// fusion as CUDA, so with Mesa's lavapipe it checks the GPU path on a machine without a GPU.
    Wgpu,
}

impl DeviceSpec {
    /// The device of the worker with node-local rank `local_rank`.
    pub fn for_local_rank(self, local_rank: usize) -> DeviceSpec {
        match self {
            DeviceSpec::Cpu => DeviceSpec::Cpu,
            DeviceSpec::Cuda(i) => DeviceSpec::Cuda(i + local_rank),
            DeviceSpec::Wgpu => DeviceSpec::Wgpu,
        }
    }
}

impl FromStr for DeviceSpec {
    type Err = ConfigError;

    fn from_str(s: &str) -> Result<Self, ConfigError> {
        let t = s.trim().to_ascii_lowercase();
        let parsed = match t.as_str() {
            "cpu" => Some(DeviceSpec::Cpu),
            "cuda" => Some(DeviceSpec::Cuda(0)),
            "wgpu" => Some(DeviceSpec::Wgpu),
            _ => t
                .strip_prefix("cuda:")
                .and_then(|i| i.parse().ok())
                .map(DeviceSpec::Cuda),
        };
        parsed.ok_or_else(|| ConfigError::Invalid {
            file: IN_MEMORY.into(),
            key: "run.device".into(),
            value: format!("{s:?}"),
            origin: "parsed".into(),
            reason: "expected \"cpu\", \"cuda\", \"cuda:<index>\" or \"wgpu\"".into(),
        })
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Cpu => f.write_str("cpu"),
            DeviceSpec::Cuda(i) => write!(f, "cuda:{i}"),
            DeviceSpec::Wgpu => f.write_str("wgpu"),
        }
    }
}

impl RunConfig {
    /// `run.device` parsed (always succeeds on a validated config).
    pub fn device_spec(&self) -> Result<DeviceSpec, ConfigError> {
        self.device.parse()
    }
}
