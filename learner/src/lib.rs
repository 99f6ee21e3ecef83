//! dialnav-learner: the `learner` command's library, in layers that import
//! only from the layers below them (ARCHITECTURE.md lists the order;
//! `tests/tests/it/architecture.rs` checks it). Lowest first:
//!
//! - [`policies`]: the methods and policies by kind, and their display
//!   names;
//! - [`train`]: the run config, RecurrentPPO's pieces, Adam, the update, its
//!   FLOPs, the device it runs on;
//! - [`run`]: a training run — the engine both modes share, its transport,
//!   checkpoints, the run directory and TensorBoard, learned policies,
//!   local mode, the crate's error;
//! - [`report`], [`play`], [`export`]: tables, learning curves, Fig. 3,
//!   sweeps; a person as the user in the terminal; a checkpoint's actor as
//!   an ONNX model with its sidecar;
//! - [`net`]: what both gRPC servers share — listeners, TLS and tokens, the
//!   metrics HTTP task, the stop signal;
//! - [`serve`], [`policy_server`]: `learner serve` (the engine behind gRPC
//!   for remote actors) and `learner serve-policy` (a checkpoint behind gRPC
//!   for robots, and its client);
//! - [`cli`]: the command line — clap types, option validation, one handler
//!   per subcommand; `main` only parses and maps errors to exit codes.
//!
//! [`allocator`] (jemalloc as the process's malloc) stands beside them.

#[cfg(feature = "jemalloc")]
pub mod allocator;
pub mod cli;
pub mod export;
pub mod net;
pub mod play;
pub mod policies;
pub mod policy_server;
pub mod report;
pub mod run;
pub mod serve;
pub mod train;
