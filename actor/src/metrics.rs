//! The actor's Prometheus metrics: one field per metric (the README lists
//! them, docs/distributed.md's table documents each), in their own
//! registry; and the rollout watchdog that the same endpoint's `/healthz`
//! answers by.

use std::sync::Arc;
use std::time::Duration;

use dialnav_proto::metrics_http::Watchdog;
use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};

/// How long one rollout may run before `/healthz` calls the actor stalled
/// (`--stall-timeout`; far longer than the fraction of a second a chunk of
/// the paper's size takes).
pub const DEFAULT_STALL_TIMEOUT: Duration = Duration::from_secs(300);

/// Every actor metric.
#[derive(Debug)]
pub struct ActorMetrics {
    /// The registry `/metrics` serves.
    pub registry: Registry,
    /// Environment steps collected.
    pub env_steps: IntCounter,
    /// Episodes finished.
    pub episodes: IntCounter,
    /// Chunks the learner accepted.
    pub chunks_accepted: IntCounter,
    /// Chunks the learner dropped as stale.
    pub chunks_stale: IntCounter,
    /// Encoded trajectory bytes sent.
    pub sent_bytes: IntCounter,
    /// Seconds to collect one chunk.
    pub rollout_duration: Histogram,
    /// The policy version acting now.
    pub policy_version: IntGauge,
    /// 1 while joined to a learner, else 0.
    pub connected: IntGauge,
    /// Sessions that ended in a failure and were retried.
    pub reconnects: IntCounter,
    /// Busy while a rollout runs (`/healthz`).
    pub rollout_watchdog: Arc<Watchdog>,
}

fn counter(r: &Registry, name: &str, help: &str) -> IntCounter {
    let c = IntCounter::new(name, help).expect("valid metric");
    r.register(Box::new(c.clone())).expect("unique metric");
    c
}

fn int_gauge(r: &Registry, name: &str, help: &str) -> IntGauge {
    let g = IntGauge::new(name, help).expect("valid metric");
    r.register(Box::new(g.clone())).expect("unique metric");
    g
}

impl Default for ActorMetrics {
    fn default() -> Self {
        ActorMetrics::new()
    }
}

impl ActorMetrics {
    /// Every metric, registered in a fresh registry; the watchdog's limit
    /// [`DEFAULT_STALL_TIMEOUT`].
    pub fn new() -> ActorMetrics {
        ActorMetrics::with_stall_timeout(DEFAULT_STALL_TIMEOUT)
    }

    /// Every metric, and a watchdog that calls a rollout past `limit` stalled.
    pub fn with_stall_timeout(limit: Duration) -> ActorMetrics {
        let r = dialnav_proto::metrics_http::registry_with_process_metrics();
        let rollout = Histogram::with_opts(
            HistogramOpts::new(
                "dialnav_actor_rollout_duration_seconds",
                "Seconds to collect one trajectory chunk.",
            )
            .buckets(prometheus::exponential_buckets(0.01, 2.0, 14).expect("buckets")),
        )
        .expect("valid metric");
        r.register(Box::new(rollout.clone()))
            .expect("unique metric");
        ActorMetrics {
            env_steps: counter(
                &r,
                "dialnav_actor_env_steps_total",
                "Environment steps collected.",
            ),
            episodes: counter(&r, "dialnav_actor_episodes_total", "Episodes finished."),
            chunks_accepted: counter(
                &r,
                "dialnav_actor_chunks_accepted_total",
                "Chunks the learner accepted.",
            ),
            chunks_stale: counter(
                &r,
                "dialnav_actor_chunks_stale_total",
                "Chunks the learner dropped as stale.",
            ),
            sent_bytes: counter(
                &r,
                "dialnav_actor_sent_bytes_total",
                "Encoded trajectory bytes sent.",
            ),
            rollout_duration: rollout,
            policy_version: int_gauge(
                &r,
                "dialnav_actor_policy_version",
                "The policy version acting now.",
            ),
            connected: int_gauge(
                &r,
                "dialnav_actor_connected",
                "1 while joined to a learner.",
            ),
            reconnects: counter(
                &r,
                "dialnav_actor_reconnects_total",
                "Sessions that failed and were retried.",
            ),
            rollout_watchdog: Arc::new(Watchdog::new(limit)),
            registry: r,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_conventions_and_the_readme_documents_each() {
        let m = ActorMetrics::new();
        m.rollout_duration.observe(0.1);
        let readme = include_str!("../../README.md");
        for family in m.registry.gather() {
            let name = family.name();
            assert!(
                name.starts_with("dialnav_actor_")
                    || name.starts_with("process_")
                    || name == "dialnav_build_info",
                "{name}"
            );
            assert!(
                readme.contains(&format!("`{name}`")),
                "README's metric table lacks {name}"
            );
        }
    }
}
