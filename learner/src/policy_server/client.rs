//! A policy server as an evaluation [`Agent`] (`learner eval
//! --policy-server URL`): one session per episode, one `Act` per turn, so
//! the evaluation plays exactly the episodes it plays with the checkpoint
//! in process. A failed call ends the episode and is kept; the evaluation
//! then fails with it ([`RemoteAgent::finish`]).

use std::sync::Arc;

use dialnav_common::env::act::Action;
use dialnav_common::env::domain::Domain;
use dialnav_common::env::eval::Agent;
use dialnav_common::env::ids::HouseId;
use dialnav_common::env::sim::{Observation, Sim};
use dialnav_common::env::tracker::Tracker;
use dialnav_proto::auth::{AttachBearer, BearerToken, attach_bearer};
use dialnav_proto::pb;
use dialnav_proto::pb::policy_client::PolicyClient;
use dialnav_proto::policy::{
    OpenSession, act_to_wire, action_from_reply, close_session_to_wire, open_session_to_wire,
    session_id_of,
};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use crate::run::error::{Input, LearnerError};

type Client = PolicyClient<InterceptedService<Channel, AttachBearer>>;

/// A policy server's policy, one session per episode, arg-max.
#[derive(Debug)]
pub struct RemoteAgent {
    runtime: tokio::runtime::Runtime,
    client: Client,
    url: String,
    domain: Arc<Domain>,
    session: Option<String>,
    failed: Option<String>,
}

impl RemoteAgent {
    /// Connects to the server at `url` and checks that its policy is of
    /// `method` and plays `sim`'s domain (rooms, houses, actions,
    /// `max_steps`).
    pub fn connect(
        url: &str,
        token: Option<BearerToken>,
        method: &str,
        sim: &Sim,
    ) -> Result<RemoteAgent, LearnerError> {
        let option = |message: String| LearnerError::Invalid {
            input: Input::PolicyServer,
            message,
        };
        let endpoint = Endpoint::from_shared(url.to_owned())
            .map_err(|e| option(format!("{url:?} is not a URL: {e}")))?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let channel =
            runtime
                .block_on(endpoint.connect())
                .map_err(|e| LearnerError::PolicyServer {
                    url: url.to_owned(),
                    message: format!("cannot connect: {}", dialnav_proto::tls::error_chain(&e)),
                })?;
        let mut client = PolicyClient::with_interceptor(channel, attach_bearer(token));
        let info = runtime
            .block_on(client.describe(pb::DescribeRequest::default()))
            .map_err(|s| LearnerError::PolicyServer {
                url: url.to_owned(),
                message: format!("Describe: {}", status_text(&s)),
            })?
            .into_inner();
        let mine = dialnav_proto::policy::policy_info(method, sim.domain(), sim.config().max_steps);
        if info != mine {
            return Err(option(format!(
                "the server's policy does not play this evaluation's domain: it serves {info:?}, this evaluation needs {mine:?} (give --domain / --env-config as the policy was trained)"
            )));
        }
        Ok(RemoteAgent {
            runtime,
            client,
            url: url.to_owned(),
            domain: sim.domain_arc(),
            session: None,
            failed: None,
        })
    }

    fn fail(&mut self, call: &str, status: &tonic::Status) {
        if self.failed.is_none() {
            self.failed = Some(format!("{call}: {}", status_text(status)));
        }
    }

    fn close(&mut self) {
        if let Some(id) = self.session.take()
            && let Err(s) = self
                .runtime
                .block_on(self.client.close_session(close_session_to_wire(&id)))
        {
            self.fail("CloseSession", &s);
        }
    }

    /// Closes the last session; the first failed call, if any.
    pub fn finish(mut self) -> Result<(), LearnerError> {
        self.close();
        match self.failed.take() {
            None => Ok(()),
            Some(message) => Err(LearnerError::PolicyServer {
                url: self.url.clone(),
                message,
            }),
        }
    }
}

fn status_text(s: &tonic::Status) -> String {
    format!("{:?}: {}", s.code(), s.message())
}

impl Agent for RemoteAgent {
    fn begin(&mut self, first: &Observation, house: HouseId, _episode_seed: u64) {
        self.close();
        if self.failed.is_some() {
            return;
        }
        let open = open_session_to_wire(
            &self.domain,
            OpenSession {
                house,
                robot_room: first.robot_room,
                sampled: false,
                sampling_seed: 0,
            },
        );
        match self.runtime.block_on(self.client.open_session(open)) {
            Ok(reply) => self.session = Some(session_id_of(reply.get_ref()).to_owned()),
            Err(s) => self.fail("OpenSession", &s),
        }
    }

    fn act(&mut self, obs: &Observation, _tracker: &Tracker) -> Action {
        // After a failure every episode ends at once; the evaluation fails.
        let Some(id) = self.session.clone() else {
            return Action::Report;
        };
        let request = act_to_wire(&self.domain, &id, obs);
        match self.runtime.block_on(self.client.act(request)) {
            Ok(reply) => match action_from_reply(reply.get_ref(), &self.domain) {
                Ok(action) => action,
                Err(e) => {
                    self.fail("Act", &tonic::Status::internal(e.to_string()));
                    self.session = None;
                    Action::Report
                }
            },
            Err(s) => {
                self.fail("Act", &s);
                self.session = None;
                Action::Report
            }
        }
    }
}
