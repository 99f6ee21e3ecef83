//! The ingest benchmark (`learner serve --ingest-only`): in place of the
//! engine, publish version 0 once, then take batches through the same
//! intake and queue and count them until `total_steps`, never updating —
//! the learner's ingest capacity without training.

use std::sync::Arc;

use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::agent::rollout::PolicyVersion;

use crate::run::engine::RunOptions;
use crate::run::error::LearnerError;
use crate::run::run_dir::{Provenance, Summary};
use crate::run::transport::Transport;
use crate::serve::transport::GrpcTransport;

/// Runs the benchmark on the serve's transport; prints and returns the
/// summary (no run directory is written).
pub(super) fn run(mut t: GrpcTransport, opts: &RunOptions) -> Result<Summary, LearnerError> {
    let hub = t.hub.clone();
    let c = &hub.config;
    let model = ActorCritic::new_seeded(
        &c.policy,
        hub.shape.input_dim,
        hub.shape.num_actions,
        tch::Device::Cpu,
        c.train.seed,
    );
    t.publish(PolicyVersion(0), Arc::new(model.to_flat()))?;
    let start = std::time::Instant::now();
    let mut env_steps = 0;
    while env_steps < c.train.total_steps {
        let Some(batch) = t.next_chunk()? else {
            break;
        };
        hub.intake().start_batch(PolicyVersion(0));
        env_steps += batch.env_steps;
        hub.metrics.env_steps.inc_by(batch.env_steps);
    }
    let wall_seconds = start.elapsed().as_secs_f64();
    let summary = Summary {
        method: c.train.method.name().to_owned(),
        env_steps,
        complete: env_steps >= c.train.total_steps,
        updates: 0,
        wall_seconds,
        env_steps_per_second: env_steps as f64 / wall_seconds.max(1e-9),
        best: None,
        run_dir: opts.run_dir.display().to_string(),
        provenance: Provenance::here(),
    };
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summaries serialize")
    );
    Ok(summary)
}
