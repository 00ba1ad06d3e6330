//! Training and evaluation of CorrMoE: losses, schedules, the training loop and its components
//! (checkpoints, gradient synchronisation, logging), and the field's evaluation.
//!
//! The loop in [`trainer`] reads like torchtitan's: it calls components for data, parallelism,
//! checkpointing and metrics and keeps only the order of a step.
//!
//! The modules form layers, each importing only those below it:
//! - [`checkpoint`] (the file format), [`error`] (the crate's error type), [`state`] (what a
//!   checkpoint's header and model section hold) and [`digest`] (of a model's parameters) at the
//!   bottom, with the numerics ([`step`], [`loss`], [`adam`], [`grads`], [`schedule`], [`eval`],
//!   ...);
//! - [`inspect`] and [`export`] (trained models from checkpoints and safetensors) above them;
//! - [`session`]: a run's state and its start, resume, step and snapshot;
//! - the loop's components, each on the session (and the layers below), never on one another:
//!   [`logger`], [`validator`], [`checkpointer`], [`replicas`];
//! - [`trainer`], the loop that wires them.

pub mod adam;
pub mod checkpoint;
pub mod checkpointer;
pub mod device;
pub mod digest;
pub mod error;
pub mod eval;
pub mod export;
pub mod grads;
pub mod inspect;
pub mod logger;
pub mod loss;
pub mod predict;
pub mod progress;
pub mod prune;
pub mod replicas;
pub mod run_lock;
pub mod schedule;
pub mod session;
pub mod state;
pub mod step;
pub mod tensorboard;
pub mod trainer;
pub mod validator;

pub use error::{Result, TrainError};
pub use trainer::{Resume, TrainOptions, TrainOutcome, train};
