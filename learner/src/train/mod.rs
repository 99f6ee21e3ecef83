//! Training's pure layer: the run config, RecurrentPPO's pieces, Adam, the
//! update on trajectory chunks, its FLOPs, and the device it runs on. It
//! knows nothing of runs, transports or the command line.
//!
//! - [`device`]: `--device auto|cpu|cuda|cuda:N` resolved to a `tch::Device`;
//!   the CPU's instruction sets;
//! - [`ppo`]: RecurrentPPO's config, schedules, GAE, V-trace and losses;
//! - [`config`]: the run config (`[env]`, `[ppo]`, `[policy]`, `[train]`)
//!   and the presets;
//! - [`optim`]: Adam with saveable moments, gradient clipping;
//! - [`update`]: the RecurrentPPO update (`Learner`);
//! - [`flops`]: the update's matrix-product FLOPs, counted.

pub mod config;
pub mod device;
pub mod flops;
pub mod optim;
pub mod ppo;
pub mod update;
