//! A training run: the engine both modes share and what it writes.
//!
//! - [`error`]: `LearnerError`, the crate's error and its exit code;
//! - [`transport`]: the engine's interface to its rollout workers;
//! - [`checkpoint`]: atomic checkpoints that resume exactly;
//! - [`tensorboard`]: the logs' rows as TensorBoard scalars;
//! - [`run_dir`]: the run directory's logs and `summary.json`;
//! - [`learned`]: loading a learned policy from a checkpoint, evaluating
//!   one;
//! - [`engine`]: the engine's steps and the loop over them;
//! - [`local`]: local mode — one in-process worker thread.

pub mod checkpoint;
pub mod engine;
pub mod error;
pub mod learned;
pub mod local;
pub mod run_dir;
pub mod tensorboard;
pub mod transport;
