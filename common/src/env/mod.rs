//! The environment of ENV_SPEC: everything a policy acts in and is measured
//! by, with no libtorch.
//!
//! - [`domain`]: the domain file and its loader (§1);
//! - [`generate`]: generated domains of N rooms in a chosen topology;
//! - [`config`]: `EnvConfig`, every probability and limit;
//! - [`sim`]: episode start, one step, observations (§2–5);
//! - [`act`]: actions and user responses, in the paper's act format (§3);
//! - [`tracker`] and [`input`]: the dialog state tracker and policy inputs (§6);
//! - [`baselines`]: the planner, RD+P and a random policy (§7);
//! - [`dialog`]: DP+P's dialog decisions and the planner macro that carries
//!   one out (§7), for training and evaluation alike;
//! - [`stats`] and [`eval`]: per-episode statistics and evaluations (§8);
//! - [`batch`]: B environments stepped into preallocated buffers;
//! - [`single`]: one environment its caller resets and steps (Gymnasium's
//!   `Env` in the Python package);
//! - [`transcript`]: an episode as text, in the paper's dialog format;
//! - [`seeds`]: disjoint evaluation and training episode seeds;
//! - [`ids`]: newtypes for rooms, entities and houses.

pub mod act;
pub mod baselines;
pub mod batch;
pub mod config;
pub mod dialog;
pub mod domain;
pub mod eval;
pub mod generate;
pub mod ids;
pub mod input;
pub mod seeds;
pub mod sim;
pub mod single;
pub mod stats;
pub mod tracker;
pub mod transcript;
