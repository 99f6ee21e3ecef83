//! The tonic service `dialnav.v1.Learner`: `Join` (the handshake), `Weights`
//! (every policy version to each actor, in pieces) and `PushTrajectories`
//! (chunks through the wire checks, the intake's decision and the queue).

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::Arc;

use dialnav_common::env::seeds::mix64;
use dialnav_proto::convert::{
    env_config_to_wire, method_to_wire, policy_config_to_wire, staleness_to_wire,
};
use dialnav_proto::pb::learner_server::Learner as LearnerRpc;
use dialnav_proto::pb::{self};
use dialnav_proto::trajectory::{ChunkIds, trajectory_from_wire};
use dialnav_proto::{PROTO_VERSION, Rejection};
use futures_util::Stream;
use prost::Message;
use tokio::sync::watch;
use tonic::{Request, Response, Status, Streaming};

use super::intake::Decision;
use super::{Hub, MAX_ACTOR_ENVS, Published};

/// The gRPC service.
#[derive(Clone)]
pub(super) struct Service {
    pub(super) hub: Arc<Hub>,
}

fn precondition(field: &str, message: String) -> Status {
    Status::failed_precondition(format!("JoinRequest.{field}: {message}"))
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<pb::WeightsChunk, Status>> + Send>>;

struct WeightsState {
    rx: watch::Receiver<Option<Arc<Published>>>,
    stop: watch::Receiver<bool>,
    pending: VecDeque<pb::WeightsChunk>,
    complete: bool,
    _connected: Connected,
}

/// Counts an actor on the weights stream while it lives.
struct Connected(Arc<Hub>);

impl Connected {
    fn new(hub: Arc<Hub>) -> Connected {
        hub.connected.send_modify(|n| *n += 1);
        hub.metrics.connected_actors.inc();
        Connected(hub)
    }
}

impl Drop for Connected {
    fn drop(&mut self) {
        self.0.connected.send_modify(|n| *n = n.saturating_sub(1));
        self.0.metrics.connected_actors.dec();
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
        let r = request.into_inner();
        let hub = &self.hub;
        if r.proto_version != PROTO_VERSION {
            return Err(precondition(
                "proto_version",
                format!(
                    "the actor speaks dialnav.v1 revision {}, the learner {PROTO_VERSION}",
                    r.proto_version
                ),
            ));
        }
        let method = method_to_wire(hub.shape.kind);
        if !r.methods.contains(&(method as i32)) {
            return Err(precondition(
                "methods",
                format!(
                    "the run trains {}; the actor offers {:?}",
                    method.as_str_name(),
                    r.methods
                        .iter()
                        .map(|m| pb::Method::try_from(*m)
                            .map(|m| m.as_str_name())
                            .unwrap_or("unknown"))
                        .collect::<Vec<_>>()
                ),
            ));
        }
        for (field, given, want) in [
            ("input_dim", r.input_dim as usize, hub.spec.obs_dim),
            ("num_actions", r.num_actions as usize, hub.spec.num_actions),
        ] {
            if given != 0 && given != want {
                return Err(precondition(
                    field,
                    format!("the actor expects {given}, the run has {want}"),
                ));
            }
        }
        let num_envs = match r.num_envs as usize {
            0 => hub.config.ppo.num_envs,
            n if n > MAX_ACTOR_ENVS => {
                return Err(Status::out_of_range(format!(
                    "JoinRequest.num_envs: {n}, at most {MAX_ACTOR_ENVS}"
                )));
            }
            n => n,
        };
        let (index, version) = {
            let mut intake = hub.intake();
            (intake.join(r.run_id), intake.current())
        };
        let seed = r.seed.unwrap_or_else(|| {
            if index == 0 && !hub.resumed {
                hub.config.train.seed
            } else {
                mix64(hub.config.train.seed ^ mix64(hub.incarnation ^ index))
            }
        });
        let actor: String = r.actor_id.chars().take(64).collect();
        tracing::info!(%actor, run_id = r.run_id, num_envs, seed, "actor joined");
        let (mode, max_policy_lag) = staleness_to_wire(hub.options.staleness);
        Ok(Response::new(pb::JoinResponse {
            incarnation: hub.incarnation,
            method: method as i32,
            env: Some(env_config_to_wire(&hub.config.env)),
            domain_toml: hub.domain_toml.clone(),
            policy: Some(policy_config_to_wire(&hub.config.policy)),
            num_envs: num_envs as u32,
            n_steps: hub.config.ppo.n_steps as u32,
            seed,
            policy_version: version.0,
            input_dim: hub.spec.obs_dim as u32,
            num_actions: hub.spec.num_actions as u32,
            mode: mode as i32,
            max_policy_lag,
            torch_threads: 1,
        }))
    }

    type WeightsStream = WeightsStream;

    async fn weights(
        &self,
        request: Request<pb::WeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        let run_id = request.into_inner().run_id;
        if !self.hub.intake().knows(run_id) {
            return Err(Status::invalid_argument(format!(
                "WeightsRequest.run_id: {run_id} is not a run of this learner; join first"
            )));
        }
        let mut rx = self.hub.weights.subscribe();
        rx.mark_changed();
        let state = WeightsState {
            rx,
            stop: self.hub.server_stop.subscribe(),
            pending: VecDeque::new(),
            complete: false,
            _connected: Connected::new(self.hub.clone()),
        };
        let stream = futures_util::stream::unfold(state, |mut s| async move {
            loop {
                if let Some(piece) = s.pending.pop_front() {
                    return Some((Ok(piece), s));
                }
                if s.complete || *s.stop.borrow() {
                    return None;
                }
                tokio::select! {
                    changed = s.rx.changed() => if changed.is_err() { return None },
                    _ = s.stop.wait_for(|v| *v) => return None,
                }
                let published = s.rx.borrow_and_update().clone();
                if let Some(p) = published {
                    s.complete = p.complete;
                    s.pending.extend(p.pieces.iter().cloned());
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
        let mut reply = pb::PushReply {
            want_more: true,
            ..Default::default()
        };
        loop {
            let msg = match stream.message().await {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(status) => return Err(refuse_frame(hub, status)),
            };
            if *hub.engine_stop.borrow() {
                return Err(stopping());
            }
            hub.metrics.received_bytes.inc_by(msg.encoded_len() as u64);
            let collect_seconds = msg.collect_seconds;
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
            let permit = tokio::select! {
                p = hub.queue.reserve() => p.map_err(|_| stopping())?,
                _ = stop.wait_for(|s| *s) => return Err(stopping()),
            };
            let policy_version = chunk.policy_version;
            let decision = {
                let mut intake = hub.intake();
                let decision = intake.decide(policy_version, chunk.num_envs);
                if let Decision::Accept { .. } = decision {
                    permit.send(chunk);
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
                Decision::Stale => {
                    hub.metrics.stale_chunks.inc();
                    reply.dropped_stale += 1;
                    reply.want_more = false;
                }
                Decision::Accept { want_more } => {
                    if collect_seconds.is_finite() && collect_seconds >= 0.0 {
                        hub.metrics.rollout_duration.observe(collect_seconds);
                    }
                    hub.metrics.accepted_chunks.inc();
                    reply.accepted += 1;
                    reply.want_more = want_more;
                }
            }
        }
        reply.policy_version = hub.intake().current().0;
        Ok(Response::new(reply))
    }
}
