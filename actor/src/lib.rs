//! dialnav-actor: the `actor` command's library.
//!
//! - [`connect`]: `actor --connect URL`, a stateless actor that joins a
//!   learner, follows its weights and streams trajectory chunks to it;
//! - [`metrics`]: the actor's Prometheus metrics;
//! - [`bench`]: `actor bench`, simulator throughput on this core;
//! - [`env_pipe`]: `actor env-pipe`, environments stepped over stdin and
//!   stdout for another RL library;
//! - [`ActorError`]: why the actor stopped, with its exit code.

pub mod connect;
pub mod env_pipe;
pub mod metrics;

use std::sync::Arc;
use std::time::Instant;

use dialnav_common::env::batch::EnvBatch;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::sim::Sim;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;

/// Why the actor stopped instead of retrying (or a subcommand failed).
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The learner refused the handshake or the token.
    #[error("the learner refused: {0}")]
    Refused(String),
    /// The learner's run cannot be run here.
    #[error("cannot run the learner's configuration: {0}")]
    Incompatible(String),
    /// The options are unusable (bad input).
    #[error("{0}")]
    Options(String),
    /// The process itself failed (the async runtime, a listener).
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The I/O error.
        source: std::io::Error,
    },
}

impl ActorError {
    /// The process exit code: 2 for bad input (options, usage), 1 otherwise
    /// (a learner's refusal, an incompatible run, a failure).
    pub fn exit_code(&self) -> u8 {
        match self {
            ActorError::Options(_) => 2,
            ActorError::Refused(_) | ActorError::Incompatible(_) | ActorError::Io { .. } => 1,
        }
    }
}

/// What one `actor bench` run measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    /// Environments stepped together.
    pub envs: usize,
    /// Batch steps taken.
    pub batch_steps: u64,
    /// Environment steps taken (`envs × batch_steps`).
    pub env_steps: u64,
    /// Episodes that ended.
    pub episodes: u64,
    /// Wall-clock seconds.
    pub wall_seconds: f64,
    /// Environment steps per second.
    pub env_steps_per_second: f64,
}

/// Steps `envs` environments of `sim` with uniformly random actions for
/// `batch_steps` batch steps (tracker and joint input included) and times it.
pub fn bench(sim: Arc<Sim>, envs: usize, batch_steps: u64, seed: u64) -> BenchReport {
    let num_actions = sim.actions().len() as u32;
    let mut batch = EnvBatch::new(sim, InputKind::Joint, envs, seed);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut actions = vec![0u32; envs];
    let mut episodes = 0u64;
    let start = Instant::now();
    for _ in 0..batch_steps {
        for a in &mut actions {
            *a = rng.random_range(0..num_actions);
        }
        batch.step(&actions).expect("actions are drawn below A");
        episodes += batch.finished().len() as u64;
    }
    let wall_seconds = start.elapsed().as_secs_f64();
    let env_steps = batch_steps * envs as u64;
    BenchReport {
        envs,
        batch_steps,
        env_steps,
        episodes,
        wall_seconds,
        env_steps_per_second: env_steps as f64 / wall_seconds.max(1e-9),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_input_exits_2_everything_else_1() {
        assert_eq!(ActorError::Options("--envs".into()).exit_code(), 2);
        assert_eq!(ActorError::Refused("token".into()).exit_code(), 1);
        assert_eq!(ActorError::Incompatible("sizes".into()).exit_code(), 1);
        let io = ActorError::Io {
            what: "starting the async runtime",
            source: std::io::Error::other("no threads"),
        };
        assert_eq!(io.exit_code(), 1);
        assert_eq!(io.to_string(), "starting the async runtime: no threads");
    }

    #[test]
    fn bench_counts_steps_and_episodes() {
        let r = bench(Arc::new(Sim::paper()), 8, 500, 1);
        assert_eq!(r.env_steps, 4000);
        // Random actions report with probability 1/20: episodes end often.
        assert!(r.episodes > 50, "{r:?}");
        assert!(r.env_steps_per_second > 0.0);
    }
}
