//! dialnav's cross-crate tests, one binary (one link against libtorch
//! instead of one per file). The environment's tests need only
//! `dialnav-common`'s environment and also build with
//! `--no-default-features`; the rest need the agent, the learner and the
//! wire (feature `agent`, the default).

mod architecture;
mod baselines_exact;
/// `scripts/build-against`'s table and manifest rewrite.
mod build_against;
mod linking;
mod properties;
mod rules;
mod statistics;
mod wire_fields;

#[cfg(feature = "agent")]
mod distributed;
#[cfg(feature = "agent")]
mod faults;
/// The GPU check bundle's own logic (`deploy/gpu-bundle/gpu_check.py`).
#[cfg(feature = "agent")]
mod gpu_check;
#[cfg(feature = "agent")]
mod local_signal;
/// Runs the release binaries in network namespaces (root; skips elsewhere).
#[cfg(feature = "agent")]
mod netns;
/// `learner export` checked by ONNX Runtime (the test venv).
#[cfg(feature = "agent")]
mod onnx;
#[cfg(feature = "agent")]
mod policy_server;
#[cfg(feature = "agent")]
mod recurrent;
#[cfg(feature = "agent")]
mod support;
/// `scripts/time-to` against a stand-in learner (reads its JSON with serde_json).
#[cfg(feature = "agent")]
mod time_to;
#[cfg(feature = "agent")]
mod wire;
