//! `LearnerError`: why a learner command failed, and its exit code (2 for
//! input the user can fix, 1 otherwise) — the one exit-code rule.

use std::path::{Path, PathBuf};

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
    Device(#[from] crate::train::device::DeviceError),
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
    Checkpoint(#[from] crate::run::checkpoint::CheckpointError),
    /// The rollout transport failed.
    #[error(transparent)]
    Worker(#[from] crate::run::transport::TransportError),
    /// A fresh run's directory holds another run's files.
    #[error("{} is not empty; resume the run there, start it over, or choose another directory", dir.display())]
    RunDirNotEmpty {
        /// The run directory.
        dir: PathBuf,
    },
    /// A fresh run cannot start from the weights of a checkpoint.
    #[error("initial weights {}: {message}", checkpoint.display())]
    InitFrom {
        /// The checkpoint directory given.
        checkpoint: PathBuf,
        /// Why not.
        message: String,
    },
    /// An input other than a run's was refused (the command line names the
    /// flag that gave it).
    #[error("{input}: {message}")]
    Invalid {
        /// What was refused.
        input: Input,
        /// Why.
        message: String,
    },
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
            | LearnerError::Option { .. }
            | LearnerError::RunDirNotEmpty { .. }
            | LearnerError::InitFrom { .. }
            | LearnerError::Invalid { .. } => 2,
            LearnerError::Checkpoint(
                crate::run::checkpoint::CheckpointError::Invalid { .. }
                | crate::run::checkpoint::CheckpointError::Optimizer { .. },
            ) => 2,
            LearnerError::Checkpoint(crate::run::checkpoint::CheckpointError::Io {
                source,
                ..
            }) if source.kind() == std::io::ErrorKind::NotFound => 2,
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

/// An input the layers below the command line refuse, by what it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    /// A policy server's URL, or the server it reaches.
    PolicyServer,
    /// A value of a sweep's parameter.
    SweepValue,
    /// Runs to group learning curves by.
    CurveGroups,
    /// A directory of `learner baselines --out` results.
    BaselinesDir,
    /// A run directory's logs.
    RunDir,
    /// A checkpoint the command does not cover (`learner export`).
    Checkpoint,
}

impl std::fmt::Display for Input {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Input::PolicyServer => "policy server",
            Input::SweepValue => "sweep value",
            Input::CurveGroups => "curve groups",
            Input::BaselinesDir => "baselines directory",
            Input::RunDir => "run directory",
            Input::Checkpoint => "checkpoint",
        })
    }
}

/// A `LearnerError::Write` for `path`.
pub fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + use<> {
    let path = path.to_path_buf();
    move |source| LearnerError::Write { path, source }
}
