//! The batching thread: it owns the model and the session table, takes
//! every call waiting (up to `max_batch` turns) and answers all their turns
//! with one forward pass. A lone call is answered at once: nothing waits
//! for a batch to fill.

use std::time::Instant;

use dialnav_proto::policy::{OpenSession, Perceived};
use tokio::sync::{mpsc, oneshot};

use crate::policy_server::metrics::PolicyMetrics;
use crate::policy_server::sessions::{SessionError, SessionId, SessionTable, Turned};

/// Where a turn's outcome goes.
type ActReplyTo = oneshot::Sender<Result<Turned, SessionError>>;

/// A call for the batching thread.
#[derive(Debug)]
pub(crate) enum Call {
    Open(
        OpenSession,
        oneshot::Sender<Result<SessionId, SessionError>>,
    ),
    Act(
        String,
        Perceived,
        oneshot::Sender<Result<Turned, SessionError>>,
    ),
    Close(String, oneshot::Sender<Result<(), SessionError>>),
    /// Drop the sessions past their TTL.
    Expire,
}

/// The batching thread: owns the table, answers calls until every sender
/// is gone.
pub(crate) fn run_table(
    mut table: SessionTable,
    mut calls: mpsc::Receiver<Call>,
    max_batch: usize,
    metrics: PolicyMetrics,
) {
    while let Some(first) = calls.blocking_recv() {
        let now = Instant::now();
        let mut acts: Vec<(String, Perceived, ActReplyTo)> = Vec::new();
        let mut next = Some(first);
        while let Some(call) = next.take() {
            match call {
                Call::Open(open, reply) => {
                    let id = SessionId::random();
                    let r = table.open(id, open, now).map(|()| id);
                    match &r {
                        Ok(_) => metrics.sessions_opened.inc(),
                        Err(_) => metrics.sessions_refused.inc(),
                    }
                    let _ = reply.send(r);
                }
                Call::Act(id, p, reply) => acts.push((id, p, reply)),
                Call::Close(id, reply) => {
                    let _ = reply.send(table.close(&id));
                }
                Call::Expire => {
                    let n = table.expire(now);
                    metrics.sessions_expired.inc_by(n as u64);
                }
            }
            if acts.len() < max_batch {
                next = calls.try_recv().ok();
            }
        }
        if !acts.is_empty() {
            let requests: Vec<(&str, Perceived)> =
                acts.iter().map(|(id, p, _)| (id.as_str(), *p)).collect();
            let passes = table.forward_passes;
            let results = table.act(&requests, now);
            if table.forward_passes > passes {
                metrics
                    .batch_size
                    .observe(requests.len() as f64 / (table.forward_passes - passes) as f64);
            }
            for ((_, _, reply), r) in acts.into_iter().zip(results) {
                let _ = reply.send(r);
            }
        }
        metrics.open_sessions.set(table.len() as i64);
    }
}
