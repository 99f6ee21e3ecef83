//! The tonic service `dialnav.v1.Learner`: `Join` (the handshake; in sync
//! mode it hands out env slots), `Weights` (every policy version to each
//! actor, in pieces, and in sync mode the actor's slot assignment whenever
//! it changes) and `PushTrajectories` (chunks through the wire checks, the
//! intake's decision and the queue).

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::Arc;

use dialnav_common::agent::rollout::{HeldGroup, PolicyVersion, StalenessPolicy};
use dialnav_common::env::seeds::mix64;
use dialnav_proto::Rejection;
use dialnav_proto::join::{JoinGrant, JoinTerms, SlotGrant, check_join, grant_to_wire};
use dialnav_proto::pb::learner_server::Learner as LearnerRpc;
use dialnav_proto::pb::{self};
use dialnav_proto::trajectory::{
    ChunkIds, PushOutcome, collect_seconds, push_reply_to_wire, trajectory_from_wire,
};
use dialnav_proto::weights::{assignment_update, piece_update, weights_request_run_id};
use futures_util::Stream;
use prost::Message;
use tokio::sync::watch;
use tonic::{Request, Response, Status, Streaming};

use crate::serve::hub::{Hub, Published, Queued};
use crate::serve::intake::Decision;
use crate::serve::metrics::Limit;

/// The gRPC service.
#[derive(Clone)]
pub(super) struct Service {
    pub(super) hub: Arc<Hub>,
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<pb::WeightsUpdate, Status>> + Send>>;

struct WeightsState {
    rx: watch::Receiver<Option<Arc<Published>>>,
    stop: watch::Receiver<bool>,
    /// Sync mode: the slot table changed.
    slots: watch::Receiver<u64>,
    /// Sync mode: the assignment last sent (`None`: none yet).
    sent: Option<Vec<HeldGroup>>,
    /// The version last sent.
    sent_weights: Option<Arc<Published>>,
    pending: VecDeque<pb::WeightsUpdate>,
    complete: bool,
    connected: Connected,
}

/// Counts an actor on the weights stream while it lives; when the stream
/// ends (the actor left), its env slots go back to the pool.
struct Connected {
    hub: Arc<Hub>,
    run_id: u64,
}

impl Connected {
    fn new(hub: Arc<Hub>, run_id: u64) -> Connected {
        hub.connected.send_modify(|n| *n += 1);
        hub.metrics.connected_actors.inc();
        Connected { hub, run_id }
    }
}

impl Drop for Connected {
    fn drop(&mut self) {
        let hub = &self.hub;
        {
            let mut intake = hub.intake();
            if let Some(t) = intake.slots_mut() {
                let held = t.leave(self.run_id);
                if !held.is_empty() {
                    tracing::info!(
                        run_id = self.run_id,
                        groups = held.len(),
                        "actor left; its env slots are free"
                    );
                }
                hub.slots_changed(&intake);
            }
        }
        hub.connected.send_modify(|n| *n = n.saturating_sub(1));
        hub.metrics.connected_actors.dec();
    }
}

/// A frame the stream could not hand over: counted by reason, answered with
/// a message that names the message type.
fn refuse_frame(hub: &Hub, status: Status) -> Status {
    match status.code() {
        tonic::Code::OutOfRange => {
            hub.metrics.rejected(Rejection::Oversized);
            tracing::warn!(error = %status.message(), "oversized trajectory frame refused");
            Status::out_of_range(format!(
                "Trajectory: the frame exceeds the decoding limit of {} bytes ({})",
                hub.options.max_message_bytes,
                status.message()
            ))
        }
        tonic::Code::Internal => {
            hub.metrics.rejected(Rejection::Undecodable);
            tracing::warn!(error = %status.message(), "undecodable trajectory frame refused");
            Status::invalid_argument(format!(
                "Trajectory: the frame does not decode ({})",
                status.message()
            ))
        }
        // The actor went away or cancelled: nothing to count.
        _ => status,
    }
}

/// A push after the stop request (or once the queue has closed).
fn stopping() -> Status {
    Status::unavailable("PushTrajectories: the learner is stopping")
}

/// The chunk must come from a run this incarnation of the learner gave out.
fn check_run(hub: &Hub, ids: ChunkIds) -> Result<(), Status> {
    if ids.incarnation != hub.incarnation {
        return Err(Status::invalid_argument(format!(
            "Trajectory.incarnation: {}, the learner's is {} (it restarted); join again",
            ids.incarnation, hub.incarnation
        )));
    }
    if !hub.intake().knows(ids.run_id) {
        return Err(Status::invalid_argument(format!(
            "Trajectory.run_id: {} is not a run of this learner; join again",
            ids.run_id
        )));
    }
    Ok(())
}

#[tonic::async_trait]
impl LearnerRpc for Service {
    async fn join(
        &self,
        request: Request<pb::JoinRequest>,
    ) -> Result<Response<pb::JoinResponse>, Status> {
        let hub = &self.hub;
        let terms = JoinTerms {
            shape: hub.shape,
            max_envs: hub.spec.max_envs,
        };
        let ask = check_join(request.into_inner(), &terms)?;
        let batch = hub.config.ppo.num_envs;
        // An actor that names no width runs the batch's (sync mode: an equal
        // share among --min-actors), within what a chunk may hold
        // (check_join refused a named width beyond it).
        let num_envs = ask.num_envs.unwrap_or_else(|| {
            let share = match hub.options.staleness {
                StalenessPolicy::Sync => batch.div_ceil(hub.options.min_actors.max(1)),
                StalenessPolicy::Async { .. } => batch,
            };
            share.min(hub.spec.max_envs)
        });
        let (index, version, slots) = {
            let mut intake = hub.intake();
            let index = intake.join(ask.run_id);
            let version = intake.current();
            let slots = intake.slots_mut().map(|t| SlotGrant {
                env_slots: t.num_slots(),
                held: t.join(ask.run_id, num_envs, std::time::Instant::now()),
            });
            hub.slots_changed(&intake);
            (index, version, slots)
        };
        let seed = match &slots {
            // The learner owns the slots' seed streams.
            Some(_) => hub.slot_seed,
            None => ask.seed.unwrap_or_else(|| {
                if index == 0 && !hub.resumed {
                    hub.config.train.seed
                } else {
                    mix64(hub.config.train.seed ^ mix64(hub.incarnation ^ index))
                }
            }),
        };
        let actor = &ask.actor_id;
        match &slots {
            Some(s) => {
                let held: usize = s.held.iter().map(|h| h.group.count).sum();
                if ask.seed.is_some() {
                    tracing::info!(%actor, "the actor's --seed is unused in sync mode: env slots play the learner's seed streams");
                }
                tracing::info!(%actor, run_id = ask.run_id, capacity = num_envs, slots = held, idle = held == 0, "actor joined");
            }
            None => tracing::info!(%actor, run_id = ask.run_id, num_envs, seed, "actor joined"),
        }
        Ok(Response::new(grant_to_wire(&JoinGrant {
            incarnation: hub.incarnation,
            env: hub.config.env.clone(),
            domain_toml: hub.domain_toml.clone(),
            policy: hub.config.policy.clone(),
            num_envs,
            n_steps: hub.config.ppo.n_steps,
            seed,
            policy_version: version,
            shape: hub.shape,
            staleness: hub.options.staleness,
            torch_threads: 1,
            slots,
        })))
    }

    type WeightsStream = WeightsStream;

    async fn weights(
        &self,
        request: Request<pb::WeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        let run_id = weights_request_run_id(request.get_ref());
        {
            let mut intake = self.hub.intake();
            let known = match intake.slots_mut() {
                // Sync mode: the actor must still hold its place (a silent
                // join's slots expire).
                Some(t) => t.stream_opened(run_id),
                None => intake.knows(run_id),
            };
            if !known {
                return Err(Status::invalid_argument(format!(
                    "WeightsRequest.run_id: {run_id} is not a run of this learner; join first"
                )));
            }
        }
        let mut rx = self.hub.weights.subscribe();
        rx.mark_changed();
        let mut slots = self.hub.slot_epoch.subscribe();
        slots.mark_changed();
        let state = WeightsState {
            rx,
            stop: self.hub.server_stop.subscribe(),
            slots,
            sent: None,
            sent_weights: None,
            pending: VecDeque::new(),
            complete: false,
            connected: Connected::new(self.hub.clone(), run_id),
        };
        let stream = futures_util::stream::unfold(state, |mut s| async move {
            loop {
                if let Some(update) = s.pending.pop_front() {
                    return Some((Ok(update), s));
                }
                if s.complete || *s.stop.borrow() {
                    return None;
                }
                tokio::select! {
                    changed = s.rx.changed() => if changed.is_err() { return None },
                    changed = s.slots.changed() => if changed.is_err() { return None },
                    _ = s.stop.wait_for(|v| *v) => return None,
                }
                // The assignment first: the table changes before a version
                // is published, so the actor knows which groups to collect
                // before it has the weights to collect them with.
                s.slots.borrow_and_update();
                let held = {
                    let intake = s.connected.hub.intake();
                    intake.slots().map(|t| t.held(s.connected.run_id))
                };
                if let Some(held) = held
                    && s.sent.as_ref() != Some(&held)
                {
                    s.pending.push_back(assignment_update(&held));
                    s.sent = Some(held);
                }
                let published = s.rx.borrow_and_update().clone();
                if let Some(p) = published
                    && !s.sent_weights.as_ref().is_some_and(|w| Arc::ptr_eq(w, &p))
                {
                    s.complete = p.complete;
                    s.pending.extend(p.pieces.iter().cloned().map(piece_update));
                    s.sent_weights = Some(p);
                }
            }
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn push_trajectories(
        &self,
        request: Request<Streaming<pb::Trajectory>>,
    ) -> Result<Response<pb::PushReply>, Status> {
        let hub = &self.hub;
        let mut stream = request.into_inner();
        let mut outcome = PushOutcome {
            chunks_accepted: 0,
            chunks_stale: 0,
            wants_more: true,
            policy_version: PolicyVersion(0),
        };
        let idle = hub.options.push_idle_timeout;
        loop {
            let next = match tokio::time::timeout(idle, stream.message()).await {
                Ok(next) => next,
                Err(_) => {
                    hub.metrics.limited(Limit::PushIdle);
                    return Err(Status::deadline_exceeded(format!(
                        "PushTrajectories: no complete frame for {} s (--push-idle-timeout)",
                        idle.as_secs_f64()
                    )));
                }
            };
            let msg = match next {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(status) => return Err(refuse_frame(hub, status)),
            };
            if *hub.engine_stop.borrow() {
                return Err(stopping());
            }
            hub.metrics.received_bytes.inc_by(msg.encoded_len() as u64);
            let collect_seconds = collect_seconds(&msg);
            let (ids, chunk) = match trajectory_from_wire(msg, &hub.spec) {
                Ok(x) => x,
                Err(e) => {
                    hub.metrics.rejected(e.reason);
                    tracing::warn!(error = %e, "trajectory chunk refused");
                    return Err(e.into());
                }
            };
            if let Err(status) = check_run(hub, ids) {
                hub.metrics.rejected(Rejection::UnknownRun);
                return Err(status);
            }
            // A queue slot first (a slow learner slows actors here), then the
            // decision and the send under one lock: a chunk counted into the
            // batch is in the queue before the engine can publish a new
            // version.
            let mut stop = hub.engine_stop.subscribe();
            let wait = hub.options.push_queue_wait;
            let permit = tokio::select! {
                p = tokio::time::timeout(wait, hub.queue.reserve()) => match p {
                    Ok(p) => p.map_err(|_| stopping())?,
                    Err(_) => {
                        hub.metrics.limited(Limit::QueueFull);
                        return Err(Status::resource_exhausted(format!(
                            "PushTrajectories: the learner's queue stayed full for {} s (--push-queue-wait); retry later",
                            wait.as_secs_f64()
                        )));
                    }
                },
                _ = stop.wait_for(|s| *s) => return Err(stopping()),
            };
            let policy_version = chunk.policy_version;
            let decision = {
                let mut intake = hub.intake();
                let decision = intake.decide(policy_version, ids.run_id, ids.group);
                if let Decision::Accept { .. } = decision {
                    permit.send(Queued {
                        group: ids.group,
                        chunk,
                    });
                }
                decision
            };
            match decision {
                Decision::Future(current) => {
                    hub.metrics.rejected(Rejection::FutureVersion);
                    return Err(Status::invalid_argument(format!(
                        "Trajectory.policy_version: {}, the learner's is {}",
                        policy_version.0, current.0
                    )));
                }
                Decision::NotHeld(group) => {
                    hub.metrics.rejected(Rejection::Slots);
                    let message = match group {
                        None => "Trajectory.slots: missing; in sync mode every chunk names its slot group".to_owned(),
                        Some(g) => format!(
                            "Trajectory.slots: slots {}..{} (generation {}) are not held by run {}; join again",
                            g.first,
                            g.first + g.count,
                            g.generation,
                            ids.run_id
                        ),
                    };
                    tracing::warn!(%message, "trajectory chunk refused");
                    return Err(Status::failed_precondition(message));
                }
                Decision::Stale => {
                    hub.metrics.stale_chunks.inc();
                    outcome.chunks_stale += 1;
                    outcome.wants_more = false;
                }
                Decision::Accept { want_more } => {
                    if let Some(seconds) = collect_seconds {
                        hub.metrics.rollout_duration.observe(seconds);
                    }
                    // Counted as accepted (or stale) once, when the engine
                    // takes it from the queue.
                    outcome.chunks_accepted += 1;
                    outcome.wants_more = want_more;
                }
            }
        }
        outcome.policy_version = hub.intake().current();
        Ok(Response::new(push_reply_to_wire(&outcome)))
    }
}
