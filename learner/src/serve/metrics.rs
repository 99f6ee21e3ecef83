//! The learner's Prometheus metrics: one struct, one field per metric (the
//! closed set of names the README lists and docs/distributed.md's table
//! documents), registered in their own registry. The engine reports through
//! [`EngineObserver`]; the gRPC service counts chunks, bytes, actors and
//! rejections. The evaluation gauges and the checkpoint time are absent
//! until there is a value (an evaluation, a checkpoint): a 0 would read as
//! a result.

use std::sync::Once;
use std::time::SystemTime;

use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk};
use dialnav_common::env::stats::EvalReport;
use dialnav_proto::Rejection;
use prometheus::{
    Gauge, Histogram, HistogramOpts, IntCounter, IntCounterVec, IntGauge, Opts, Registry,
};

use crate::run::engine::EngineObserver;
use crate::train::update::UpdateStats;

/// Every learner metric.
#[derive(Debug)]
pub struct LearnerMetrics {
    /// The registry `/metrics` serves.
    pub registry: Registry,
    /// Environment steps trained on (continues from the checkpoint on resume).
    pub env_steps: IntCounter,
    /// Episodes finished in trained-on chunks.
    pub episodes: IntCounter,
    /// PPO updates (continues from the checkpoint on resume).
    pub updates: IntCounter,
    /// The current policy version.
    pub policy_version: IntGauge,
    /// Actors following the weights stream.
    pub connected_actors: IntGauge,
    /// Sync mode: env slots the batch is split into (0 in async mode).
    pub env_slots: IntGauge,
    /// Sync mode: env slots some actor holds.
    pub assigned_slots: IntGauge,
    /// Sync mode: joined actors holding no slot (waiting for one to free).
    pub idle_actors: IntGauge,
    /// Sync mode: slot groups that changed hands after their first
    /// assignment.
    pub slot_reassignments: IntCounter,
    /// Last evaluation's success rate.
    pub eval_success_rate: Gauge,
    /// Last evaluation's mean episode length.
    pub eval_episode_length: Gauge,
    /// Last evaluation's proximity rate.
    pub eval_proximity_rate: Gauge,
    /// Training env steps per second of this session.
    pub env_steps_per_second: Gauge,
    /// Seconds per PPO update.
    pub update_duration: Histogram,
    /// Seconds an actor took to collect a chunk.
    pub rollout_duration: Histogram,
    /// Versions an accepted chunk lags the learner.
    pub policy_lag: Histogram,
    /// Chunks dropped because their policy version was too old.
    pub stale_chunks: IntCounter,
    /// Chunks accepted for training.
    pub accepted_chunks: IntCounter,
    /// Chunks refused, by reason.
    pub rejected_chunks: IntCounterVec,
    /// Connections and calls a limit refused or ended, by limit.
    pub limited: IntCounterVec,
    /// Encoded trajectory bytes received.
    pub received_bytes: IntCounter,
    /// Last update's clipped surrogate loss.
    pub policy_loss: Gauge,
    /// Last update's value loss.
    pub value_loss: Gauge,
    /// Last update's policy entropy.
    pub entropy: Gauge,
    /// Last update's approximate KL.
    pub approx_kl: Gauge,
    /// Last update's clip fraction.
    pub clip_fraction: Gauge,
    /// 1 once the run has reached its total (`serve --when-done hold` keeps
    /// it scrapeable), else 0.
    pub run_done: IntGauge,
    /// When `RUN_DIR/last` was last written (Unix seconds).
    pub last_checkpoint_timestamp: Gauge,
    /// How often `RUN_DIR/last` is written at least (`--checkpoint-seconds`).
    pub checkpoint_interval: Gauge,
    eval_registered: Once,
    checkpoint_registered: Once,
}

fn counter(r: &Registry, name: &str, help: &str) -> IntCounter {
    let c = IntCounter::new(name, help).expect("valid metric");
    r.register(Box::new(c.clone())).expect("unique metric");
    c
}

fn gauge(r: &Registry, name: &str, help: &str) -> Gauge {
    let g = Gauge::new(name, help).expect("valid metric");
    r.register(Box::new(g.clone())).expect("unique metric");
    g
}

/// A gauge registered only once it has a value ([`LearnerMetrics`]).
fn unregistered_gauge(name: &str, help: &str) -> Gauge {
    Gauge::new(name, help).expect("valid metric")
}

fn int_gauge(r: &Registry, name: &str, help: &str) -> IntGauge {
    let g = IntGauge::new(name, help).expect("valid metric");
    r.register(Box::new(g.clone())).expect("unique metric");
    g
}

fn histogram(r: &Registry, name: &str, help: &str, buckets: Vec<f64>) -> Histogram {
    let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets))
        .expect("valid metric");
    r.register(Box::new(h.clone())).expect("unique metric");
    h
}

impl Default for LearnerMetrics {
    fn default() -> Self {
        LearnerMetrics::new()
    }
}

impl LearnerMetrics {
    /// Every metric, registered in a fresh registry.
    pub fn new() -> LearnerMetrics {
        let r = dialnav_proto::metrics_http::registry_with_process_metrics();
        let seconds = prometheus::exponential_buckets(0.01, 2.0, 14).expect("buckets");
        let rejected = IntCounterVec::new(
            Opts::new(
                "dialnav_learner_rejected_chunks_total",
                "Trajectory chunks refused, by reason.",
            ),
            &["reason"],
        )
        .expect("valid metric");
        r.register(Box::new(rejected.clone()))
            .expect("unique metric");
        for reason in Rejection::ALL {
            rejected.with_label_values(&[reason.as_str()]);
        }
        let limited = IntCounterVec::new(
            Opts::new(
                "dialnav_learner_limited_total",
                "Connections and calls a limit refused or ended, by limit.",
            ),
            &["limit"],
        )
        .expect("valid metric");
        r.register(Box::new(limited.clone()))
            .expect("unique metric");
        for limit in Limit::ALL {
            limited.with_label_values(&[limit.as_str()]);
        }
        LearnerMetrics {
            env_steps: counter(
                &r,
                "dialnav_learner_env_steps_total",
                "Environment steps trained on.",
            ),
            episodes: counter(
                &r,
                "dialnav_learner_episodes_total",
                "Episodes finished in trained-on chunks.",
            ),
            updates: counter(&r, "dialnav_learner_updates_total", "PPO updates."),
            policy_version: int_gauge(
                &r,
                "dialnav_learner_policy_version",
                "The current policy version.",
            ),
            connected_actors: int_gauge(
                &r,
                "dialnav_learner_connected_actors",
                "Actors following the weights stream.",
            ),
            env_slots: int_gauge(
                &r,
                "dialnav_learner_env_slots",
                "Sync mode: env slots the batch is split into (0 in async mode).",
            ),
            assigned_slots: int_gauge(
                &r,
                "dialnav_learner_assigned_slots",
                "Sync mode: env slots an actor holds.",
            ),
            idle_actors: int_gauge(
                &r,
                "dialnav_learner_idle_actors",
                "Sync mode: joined actors that hold no slot and wait for one.",
            ),
            slot_reassignments: counter(
                &r,
                "dialnav_learner_slot_reassignments_total",
                "Sync mode: slot groups given to another actor after their first assignment.",
            ),
            eval_success_rate: unregistered_gauge(
                "dialnav_learner_eval_success_rate",
                "Success rate of the last evaluation.",
            ),
            eval_episode_length: unregistered_gauge(
                "dialnav_learner_eval_episode_length_steps",
                "Mean episode length of the last evaluation.",
            ),
            eval_proximity_rate: unregistered_gauge(
                "dialnav_learner_eval_proximity_rate",
                "Proximity rate of the last evaluation.",
            ),
            env_steps_per_second: gauge(
                &r,
                "dialnav_learner_env_steps_per_second",
                "Training throughput of this session.",
            ),
            update_duration: histogram(
                &r,
                "dialnav_learner_update_duration_seconds",
                "Seconds per PPO update.",
                seconds.clone(),
            ),
            rollout_duration: histogram(
                &r,
                "dialnav_learner_rollout_duration_seconds",
                "Seconds an actor took to collect an accepted chunk.",
                seconds,
            ),
            policy_lag: histogram(
                &r,
                "dialnav_learner_policy_lag_versions",
                "Versions an accepted chunk lags the learner's policy.",
                vec![0.0, 1.0, 2.0, 4.0, 8.0, 16.0],
            ),
            stale_chunks: counter(
                &r,
                "dialnav_learner_stale_chunks_dropped_total",
                "Chunks dropped because their policy version was too old (at push or at dequeue).",
            ),
            accepted_chunks: counter(
                &r,
                "dialnav_learner_accepted_chunks_total",
                "Chunks the engine took into an update batch.",
            ),
            rejected_chunks: rejected,
            limited,
            received_bytes: counter(
                &r,
                "dialnav_learner_received_bytes_total",
                "Encoded trajectory bytes received.",
            ),
            policy_loss: gauge(
                &r,
                "dialnav_learner_policy_loss",
                "Clipped surrogate loss of the last update.",
            ),
            value_loss: gauge(
                &r,
                "dialnav_learner_value_loss",
                "Value loss of the last update.",
            ),
            entropy: gauge(
                &r,
                "dialnav_learner_entropy",
                "Policy entropy of the last update.",
            ),
            approx_kl: gauge(
                &r,
                "dialnav_learner_approx_kl",
                "Approximate KL of the last update.",
            ),
            clip_fraction: gauge(
                &r,
                "dialnav_learner_clip_fraction",
                "Clip fraction of the last update.",
            ),
            run_done: int_gauge(
                &r,
                "dialnav_learner_run_complete",
                "1 once the run has reached its total env steps.",
            ),
            last_checkpoint_timestamp: unregistered_gauge(
                "dialnav_learner_last_checkpoint_timestamp_seconds",
                "When RUN_DIR/last was last written (Unix time).",
            ),
            checkpoint_interval: gauge(
                &r,
                "dialnav_learner_checkpoint_interval_seconds",
                "How often RUN_DIR/last is written at least (besides evaluations).",
            ),
            eval_registered: Once::new(),
            checkpoint_registered: Once::new(),
            registry: r,
        }
    }

    /// Counts a connection or call a limit refused or ended.
    pub fn limited(&self, limit: Limit) {
        self.limited.with_label_values(&[limit.as_str()]).inc();
    }

    /// Counts a refused chunk.
    pub fn rejected(&self, reason: Rejection) {
        self.rejected_chunks
            .with_label_values(&[reason.as_str()])
            .inc();
    }

    /// Registers `gauges` the first time `once` runs.
    fn register_once(&self, once: &Once, gauges: &[&Gauge]) {
        once.call_once(|| {
            for g in gauges {
                self.registry
                    .register(Box::new((*g).clone()))
                    .expect("unique metric");
            }
        });
    }

    /// `RUN_DIR/last` was written at `at` (now, or a resumed checkpoint's
    /// time).
    pub fn checkpoint_written(&self, at: SystemTime) {
        let unix = at
            .duration_since(SystemTime::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        self.last_checkpoint_timestamp.set(unix);
        self.register_once(
            &self.checkpoint_registered,
            &[&self.last_checkpoint_timestamp],
        );
    }
}

/// A limit that refused or ended something, as the label of
/// `dialnav_learner_limited_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    /// A connection past `--max-connections`, closed at once.
    Connections,
    /// A connection without a complete first request within
    /// `--handshake-timeout`, closed.
    Handshake,
    /// A push stream without a frame for `--push-idle-timeout`, ended.
    PushIdle,
    /// A push that found no queue place within `--push-queue-wait`, refused
    /// with RESOURCE_EXHAUSTED.
    QueueFull,
}

impl Limit {
    /// Every limit, for registering the label values up front.
    pub const ALL: [Limit; 4] = [
        Limit::Connections,
        Limit::Handshake,
        Limit::PushIdle,
        Limit::QueueFull,
    ];

    /// The label value.
    pub fn as_str(self) -> &'static str {
        match self {
            Limit::Connections => "connections",
            Limit::Handshake => "handshake",
            Limit::PushIdle => "push_idle",
            Limit::QueueFull => "queue_full",
        }
    }
}

impl EngineObserver for LearnerMetrics {
    fn started(&self, env_steps: u64, version: PolicyVersion) {
        // Idempotent: `serve` reports a resumed run's counters before it
        // opens its ports, the engine again when it starts. A run has made
        // one update per policy version, so updates continue from it too.
        let now = self.env_steps.get();
        self.env_steps.inc_by(env_steps.saturating_sub(now));
        let now = self.updates.get();
        self.updates.inc_by(version.0.saturating_sub(now));
        self.policy_version.set(version.0 as i64);
    }

    fn updated(&self, _env_steps: u64, chunk: &TrajectoryChunk, stats: &UpdateStats, sps: f64) {
        self.env_steps.inc_by(chunk.env_steps);
        self.episodes.inc_by(chunk.episodes.len() as u64);
        self.updates.inc();
        self.policy_version.set(stats.policy_version as i64);
        self.env_steps_per_second.set(sps);
        self.update_duration.observe(stats.update_seconds);
        self.policy_loss.set(stats.policy_loss);
        self.value_loss.set(stats.value_loss);
        self.entropy.set(stats.entropy);
        self.approx_kl.set(stats.approx_kl);
        self.clip_fraction.set(stats.clip_fraction);
    }

    fn evaluated(&self, report: &EvalReport) {
        self.eval_success_rate.set(report.success_rate);
        self.eval_episode_length.set(report.episode_length);
        self.eval_proximity_rate.set(report.proximity_rate);
        self.register_once(
            &self.eval_registered,
            &[
                &self.eval_success_rate,
                &self.eval_episode_length,
                &self.eval_proximity_rate,
            ],
        );
    }

    fn checkpointed(&self) {
        self.checkpoint_written(SystemTime::now());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_run_continues_its_update_count() {
        let m = LearnerMetrics::new();
        // `serve` reports a resumed run's counters, then the engine again.
        m.started(8192, PolicyVersion(2));
        m.started(8192, PolicyVersion(2));
        assert_eq!(m.updates.get(), 2);
        assert_eq!(m.env_steps.get(), 8192);
        assert_eq!(m.policy_version.get(), 2);
        let mut chunk = TrajectoryChunk::with_capacity(PolicyVersion(2), 1, 1, 1);
        chunk.env_steps = 4096;
        let stats = UpdateStats {
            policy_version: 3,
            policy_loss: 0.0,
            value_loss: 0.0,
            entropy: 0.0,
            approx_kl: 0.0,
            clip_fraction: 0.0,
            explained_variance: 0.0,
            epochs: 10,
            optimizer_steps: 10,
            grad_norm: 0.0,
            update_seconds: 0.0,
            learning_rate: 0.0,
            ent_coef: 0.0,
            phases: Default::default(),
        };
        m.updated(8192 + 4096, &chunk, &stats, 0.0);
        assert_eq!(m.updates.get(), 3);
        assert_eq!(m.env_steps.get(), 8192 + 4096);
        assert_eq!(m.policy_version.get(), 3);
    }

    fn names(m: &LearnerMetrics) -> Vec<String> {
        m.registry
            .gather()
            .iter()
            .map(|f| f.name().to_owned())
            .collect()
    }

    fn report() -> EvalReport {
        EvalReport {
            policy: "joint".into(),
            episodes: 10,
            success_rate: 0.5,
            success_se: 0.1,
            episode_length: 12.0,
            length_se: 1.0,
            proximity_rate: 0.75,
            proximity_se: 0.05,
        }
    }

    #[test]
    fn evaluation_and_checkpoint_gauges_are_absent_until_they_have_a_value() {
        let m = LearnerMetrics::new();
        let lazy = [
            "dialnav_learner_eval_success_rate",
            "dialnav_learner_eval_episode_length_steps",
            "dialnav_learner_eval_proximity_rate",
            "dialnav_learner_last_checkpoint_timestamp_seconds",
        ];
        let before = names(&m);
        for name in lazy {
            assert!(!before.iter().any(|n| n == name), "{name} before a value");
        }
        m.evaluated(&report());
        m.evaluated(&report());
        m.checkpointed();
        let after = names(&m);
        for name in lazy {
            assert_eq!(after.iter().filter(|n| *n == name).count(), 1, "{name}");
        }
        assert_eq!(m.eval_success_rate.get(), 0.5);
        let now = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64();
        assert!((now - m.last_checkpoint_timestamp.get()).abs() < 60.0);
    }

    #[test]
    fn names_follow_the_conventions_and_the_readme_documents_each() {
        let m = LearnerMetrics::new();
        m.evaluated(&report());
        m.checkpointed();
        let readme = include_str!("../../../README.md");
        for family in m.registry.gather() {
            let name = family.name();
            assert!(
                name.starts_with("dialnav_learner_")
                    || name.starts_with("process_")
                    || name == "dialnav_build_info",
                "{name}"
            );
            if family.get_field_type() == prometheus::proto::MetricType::COUNTER {
                assert!(name.ends_with("_total"), "counter {name} lacks _total");
            }
            assert!(
                readme.contains(&format!("`{name}`")),
                "README's metric table lacks {name}"
            );
        }
    }
}
