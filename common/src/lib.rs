//! dialnav-common: the real-estate agent domain of "Learning Joint Policies
//! for Human-Robot Dialog and Co-Navigation", exactly as `ENV_SPEC.md` pins it
//! down.
//!
//! - [`domain`]: the domain file and its loader (§1);
//! - [`config`]: `EnvConfig`, every probability and limit;
//! - [`sim`]: episode start, one step, observations (§2–5);
//! - [`act`]: actions and user responses, in the paper's act format (§3);
//! - [`tracker`] and [`input`]: the dialog state tracker and policy inputs (§6);
//! - [`baselines`]: the planner, RD+P and a random policy (§7);
//! - [`metrics`] and [`eval`]: per-episode metrics and evaluations (§8);
//! - [`policy`]: the recurrent actor-critic network (tch);
//! - [`sequence`]: exact recurrent runs over sequences with episode starts;
//! - [`rollout`]: rollout workers and trajectory chunks;
//! - [`batch`]: B environments stepped into preallocated buffers;
//! - [`seeds`]: disjoint evaluation and training episode seeds.
//!
//! This crate knows nothing of gRPC, Prometheus or the command line.

pub mod act;
pub mod baselines;
pub mod batch;
pub mod config;
pub mod domain;
pub mod eval;
pub mod ids;
pub mod input;
pub mod metrics;
pub mod policy;
pub mod rollout;
pub mod seeds;
pub mod sequence;
pub mod sim;
pub mod tracker;
