//! The policy server's Prometheus metrics: one struct, one field per
//! metric, registered in their own registry.

use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};

/// The policy server's Prometheus metrics.
#[derive(Debug, Clone)]
pub struct PolicyMetrics {
    /// The registry `/metrics` serves.
    pub registry: Registry,
    /// Sessions open.
    pub open_sessions: IntGauge,
    /// Sessions opened.
    pub sessions_opened: IntCounter,
    /// Sessions refused at the cap.
    pub sessions_refused: IntCounter,
    /// Sessions dropped after their TTL.
    pub sessions_expired: IntCounter,
    /// Turns answered.
    pub acts: IntCounter,
    /// Seconds from an `Act` call's arrival to its answer.
    pub act_duration: Histogram,
    /// Turns per forward pass.
    pub batch_size: Histogram,
}

impl PolicyMetrics {
    /// Every metric, registered in a fresh registry.
    pub fn new() -> PolicyMetrics {
        let r = dialnav_proto::metrics_http::registry_with_process_metrics();
        let int_gauge = |name: &str, help: &str| {
            let g = IntGauge::new(name, help).expect("valid metric");
            r.register(Box::new(g.clone())).expect("unique metric");
            g
        };
        let counter = |name: &str, help: &str| {
            let c = IntCounter::new(name, help).expect("valid metric");
            r.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let histogram = |name: &str, help: &str, buckets: Vec<f64>| {
            let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets))
                .expect("valid metric");
            r.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        PolicyMetrics {
            open_sessions: int_gauge("dialnav_policy_open_sessions", "Sessions open."),
            sessions_opened: counter("dialnav_policy_sessions_opened_total", "Sessions opened."),
            sessions_refused: counter(
                "dialnav_policy_sessions_refused_total",
                "OpenSession calls refused at --max-sessions.",
            ),
            sessions_expired: counter(
                "dialnav_policy_sessions_expired_total",
                "Sessions dropped after --session-ttl idle.",
            ),
            acts: counter("dialnav_policy_acts_total", "Turns answered."),
            act_duration: histogram(
                "dialnav_policy_act_seconds",
                "Seconds from an Act call's arrival to its answer.",
                prometheus::exponential_buckets(0.0001, 2.0, 16).expect("buckets"),
            ),
            batch_size: histogram(
                "dialnav_policy_batch_size",
                "Turns decided per forward pass.",
                prometheus::exponential_buckets(1.0, 2.0, 8).expect("buckets"),
            ),
            registry: r,
        }
    }
}

impl Default for PolicyMetrics {
    fn default() -> Self {
        PolicyMetrics::new()
    }
}
