//! dialnav-common: the real-estate agent domain of "Learning Joint Policies
//! for Human-Robot Dialog and Co-Navigation", exactly as `ENV_SPEC.md` pins it
//! down, and the learned agent that acts in it.
//!
//! - [`env`]: the environment — domain, simulator, tracker, policy inputs,
//!   baselines, batches, evaluation and its statistics. Pure Rust, no
//!   libtorch.
//! - [`agent`] (default feature `agent`, which pulls tch): the recurrent
//!   actor-critic, exact recurrent runs over sequences, rollout workers and
//!   trajectory chunks, and a learned policy as an evaluation agent.
//!
//! This crate knows nothing of gRPC, Prometheus or the command line.
//! `cargo test -p dialnav-common --no-default-features` tests the
//! environment without linking libtorch.

#[cfg(feature = "agent")]
pub mod agent;
pub mod env;
