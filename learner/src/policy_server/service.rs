//! The `dialnav.v1.Policy` handlers: each checks its request against the
//! policy's domain (`dialnav_proto::policy`), hands the call to the
//! batching thread and answers with what it gives back.

use std::sync::Arc;
use std::time::{Duration, Instant};

use dialnav_common::env::domain::Domain;
use dialnav_proto::pb;
use dialnav_proto::policy::{act_from_wire, act_reply, open_session_from_wire, policy_info};
use tokio::sync::{mpsc, oneshot};
use tonic::{Request, Response, Status};

use crate::policies::Method;
use crate::policy_server::batcher::Call;
use crate::policy_server::metrics::PolicyMetrics;

/// The service: a sender to the batching thread and what the replies need.
#[derive(Debug, Clone)]
pub struct PolicyService {
    pub(super) calls: mpsc::Sender<Call>,
    pub(super) domain: Arc<Domain>,
    pub(super) method: Method,
    pub(super) max_steps: u32,
    pub(super) ttl: Duration,
    pub(super) metrics: PolicyMetrics,
}

impl PolicyService {
    /// Sends a call to the batching thread and waits for its answer.
    async fn call<T>(&self, call: impl FnOnce(oneshot::Sender<T>) -> Call) -> Result<T, Status> {
        let (tx, rx) = oneshot::channel();
        let stopping = || Status::unavailable("the policy server is stopping");
        self.calls.send(call(tx)).await.map_err(|_| stopping())?;
        rx.await.map_err(|_| stopping())
    }
}

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicyService {
    async fn describe(
        &self,
        _request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::PolicyInfo>, Status> {
        Ok(Response::new(policy_info(
            self.method.name(),
            &self.domain,
            self.max_steps,
        )))
    }

    async fn open_session(
        &self,
        request: Request<pb::OpenSessionRequest>,
    ) -> Result<Response<pb::OpenSessionReply>, Status> {
        let open = open_session_from_wire(request.get_ref(), &self.domain)?;
        let id = self.call(|tx| Call::Open(open, tx)).await??;
        tracing::debug!(session = %id, "session opened");
        Ok(Response::new(dialnav_proto::policy::open_session_reply(
            &id.to_string(),
            self.ttl.as_secs_f64(),
        )))
    }

    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActReply>, Status> {
        let arrived = Instant::now();
        let (id, perceived) = act_from_wire(request.get_ref(), &self.domain)?;
        let id = id.to_owned();
        let turned = self.call(|tx| Call::Act(id, perceived, tx)).await??;
        self.metrics.acts.inc();
        self.metrics
            .act_duration
            .observe(arrived.elapsed().as_secs_f64());
        Ok(Response::new(act_reply(
            &self.domain,
            turned.house,
            turned.action,
            turned.turn,
            turned.over,
        )))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionReply>, Status> {
        let id = dialnav_proto::policy::close_session_from_wire(request.get_ref()).to_owned();
        self.call(|tx| Call::Close(id, tx)).await??;
        Ok(Response::new(pb::CloseSessionReply::default()))
    }
}
