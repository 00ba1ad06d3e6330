//! The CorrMoE network (spec sections 2-3) as burn modules.
//!
//! Layout: per-point features are channels-last tokens `[B, N, C]` and neighbour graphs
//! `[B, N, k, C]`, so every "1x1 convolution" of the peers is a plain [`burn::nn::Linear`] (one
//! GEMM) and the annular convolution is a linear map over groups of three neighbour slots. The
//! normalisations keep the peers' semantics (instance norm over points, batch norm over batch and
//! points). The model knows nothing of training schedules, data files or processes: PMix
//! randomness comes in from outside ([`pmix::PmixNoise`]), so the trainer owns every RNG.

pub mod eight_point;
pub mod flow_attention;
pub mod kernels;
pub mod knn;
pub mod layers;
pub mod mdab;
pub mod moe;
pub mod network;
pub mod order_aware;
pub mod pmix;
pub mod rows;
pub mod stage;
pub mod top_k;

pub use eight_point::{episym, weighted_eight_point};
// Where the shared kernels lived before they had a module of their own.
pub use kernels::{affine, gelu};
pub use network::{Choices, CorrMoe, Output, min_points};
pub use pmix::{PmixNoise, PmixSampler};

pub use corrmoe_config::{Gate, ModelConfig};
