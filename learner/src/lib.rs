//! dialnav-learner: the `learner` command's library. Each subcommand is a
//! function that takes parsed, validated options; `main` only parses
//! arguments and maps errors to exit codes.
//!
//! - [`allocator`]: jemalloc as the process's malloc, and its options;
//! - [`cli`]: the command-line types (clap);
//! - [`config`]: the run config (`[env]`, `[ppo]`, `[policy]`, `[train]`);
//! - [`device`]: `--device`, resolved to the device the update runs on;
//! - [`engine`]: the training engine both modes share, its `Transport` and
//!   observer interfaces, `RunOptions`;
//! - [`flops`]: the arithmetic of one update, counted (benchmarks);
//! - [`run_dir`]: the run directory's logs and `summary.json`;
//! - [`tensorboard`]: the logs' rows as TensorBoard scalars in `RUN_DIR/tb/`;
//! - [`local`]: local mode — the in-process transport and `run_local`;
//! - [`serve`]: `learner serve`, the engine behind gRPC for remote actors;
//! - [`policy_server`]: `learner serve-policy`, a checkpoint behind gRPC for
//!   a robot (sessions, batching), and its client for `eval --policy-server`;
//! - [`learned`]: loading a learned policy from a checkpoint, evaluating one;
//! - [`metrics`]: the learner's Prometheus metrics;
//! - [`checkpoint`]: atomic checkpoints that resume exactly;
//! - [`commands`]: `eval`, `baselines`, `transcript`, `info`;
//! - [`optim`]: Adam with saveable moments, gradient clipping;
//! - [`ppo`]: RecurrentPPO's config, GAE and losses;
//! - [`train`]: the RecurrentPPO update on trajectory chunks;
//! - [`play`]: `learner play`, a person as the user in the terminal;
//! - [`plot`]: learning curves as SVG;
//! - [`sweep`]: a checkpoint and the baselines as one `[env]` probability varies;
//! - [`bar_charts`]: the paper's Fig. 3 (three bar charts) from baselines results;
//! - [`report`]: tables, JSON and CSV of evaluation reports.

#[cfg(feature = "jemalloc")]
pub mod allocator;
pub mod bar_charts;
pub mod checkpoint;
pub mod cli;
pub mod commands;
pub mod config;
pub mod device;
pub mod engine;
pub mod flops;
pub mod learned;
pub mod local;
pub mod metrics;
pub mod optim;
pub mod play;
pub mod plot;
pub mod policy_server;
pub mod ppo;
pub mod report;
pub mod run_dir;
pub mod serve;
pub mod sweep;
pub mod tensorboard;
pub mod train;

use std::path::PathBuf;

use dialnav_common::env::config::ConfigError;
use dialnav_common::env::domain::DomainError;

/// Why a learner command failed.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A domain file was refused.
    #[error(transparent)]
    Domain(#[from] DomainError),
    /// A config file was refused.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// `--device` names a device this machine does not have.
    #[error("option --device: {0}")]
    Device(#[from] device::DeviceError),
    /// A TLS file (`--tls-cert`, `--tls-key`, `--tls-client-ca`) cannot be
    /// used.
    #[error(transparent)]
    Tls(#[from] dialnav_proto::tls::TlsError),
    /// An option's value is out of range.
    #[error("option {option}: {message}")]
    Option {
        /// The option, e.g. `--episodes`.
        option: &'static str,
        /// What is wrong.
        message: String,
    },
    /// Writing an output failed.
    #[error("writing {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Writing to standard output failed.
    #[error("writing output: {0}")]
    Output(#[from] std::io::Error),
    /// A checkpoint could not be written or read.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The rollout transport failed.
    #[error(transparent)]
    Worker(#[from] engine::TransportError),
    /// `serve`'s engine did not stop in time after a stop request.
    #[error("the engine did not stop within {seconds} s of the stop request")]
    EngineStuck {
        /// The bound waited.
        seconds: u64,
    },
    /// `serve`'s engine thread panicked.
    #[error("the engine thread panicked")]
    EnginePanicked,
    /// A call to a policy server (`eval --policy-server`) failed.
    #[error("policy server {url}: {message}")]
    PolicyServer {
        /// The server's URL.
        url: String,
        /// The call and what went wrong.
        message: String,
    },
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

impl LearnerError {
    /// The process exit status: 2 for bad input (the user can fix it), 1
    /// for anything else.
    pub fn exit_code(&self) -> u8 {
        match self {
            LearnerError::Domain(_)
            | LearnerError::Config(_)
            | LearnerError::Device(_)
            | LearnerError::Tls(_)
            | LearnerError::Option { .. } => 2,
            LearnerError::Checkpoint(
                checkpoint::CheckpointError::Invalid { .. }
                | checkpoint::CheckpointError::Optimizer { .. },
            ) => 2,
            LearnerError::Checkpoint(checkpoint::CheckpointError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                2
            }
            LearnerError::Checkpoint(_)
            | LearnerError::Worker(_)
            | LearnerError::EngineStuck { .. }
            | LearnerError::EnginePanicked
            | LearnerError::PolicyServer { .. }
            | LearnerError::Write { .. }
            | LearnerError::Output(_)
            | LearnerError::Torch(_) => 1,
        }
    }
}
