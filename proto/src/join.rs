//! The `Join` handshake in domain types, for both sides.
//!
//! The actor asks with a [`JoinAsk`] ([`join_request`]) and reads the
//! learner's answer as a [`JoinGrant`] ([`grant_from_wire`], which checks
//! every field it needs); the learner checks the request against its run's
//! [`JoinTerms`] ([`check_join`]) and answers with [`grant_to_wire`]. A
//! refusal is a [`JoinError`] naming the field, with its gRPC code.

use dialnav_common::agent::policy::PolicyConfig;
use dialnav_common::agent::rollout::{HeldGroup, PolicyVersion, StalenessPolicy};
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::input::{InputKind, RunShape};

use crate::convert::{
    env_config_from_wire, env_config_to_wire, method_from_wire, method_to_wire,
    policy_config_from_wire, policy_config_to_wire, staleness_from_wire, staleness_to_wire,
};
use crate::slots::{assignment_from_wire, assignment_to_wire};
use crate::{PROTO_VERSION, WireCode, WireError, pb};

/// Longest actor id the learner keeps (characters); longer ones are cut.
pub const MAX_ACTOR_ID_CHARS: usize = 64;

/// Most environments one actor runs (one chunk's `num_envs`): the learner
/// grants no more, and an actor refuses a grant of more.
pub const MAX_GRANT_ENVS: usize = 4096;

/// Most steps per environment in a chunk an actor accepts (`n_steps`).
pub const MAX_GRANT_STEPS: usize = 65_536;

/// What an actor asks for when it joins.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JoinAsk {
    /// A name for logs (host name and pid by default); not an identity. At
    /// most [`MAX_ACTOR_ID_CHARS`] characters once checked.
    pub actor_id: String,
    /// Fresh for every join: chunks carry it.
    pub run_id: u64,
    /// Environments the actor will run; `None`: the learner's number.
    pub num_envs: Option<usize>,
    /// The actor's own seed; `None`: the learner assigns one.
    pub seed: Option<u64>,
}

/// What the learner's run requires of a join.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JoinTerms {
    /// The run's method (`shape.kind`), input width and action count.
    pub shape: RunShape,
    /// Most environments one actor may run.
    pub max_envs: usize,
}

/// Everything an actor runs, as the learner grants it.
#[derive(Debug, Clone, PartialEq)]
pub struct JoinGrant {
    /// The learner process's incarnation (changes at every start).
    pub incarnation: u64,
    /// The simulator config (validated where the actor builds its `Sim`).
    pub env: EnvConfig,
    /// The domain file's TOML text.
    pub domain_toml: String,
    /// The network's shape (validated).
    pub policy: PolicyConfig,
    /// Environments the actor runs (at least 1); in sync mode the most
    /// slots one of its groups may hold.
    pub num_envs: usize,
    /// Steps per environment in a chunk (at least 1).
    pub n_steps: usize,
    /// The seed of the actor's environments and sampling (sync mode: the
    /// run seed of the slots' streams).
    pub seed: u64,
    /// The learner's policy version at the join.
    pub policy_version: PolicyVersion,
    /// The run's method (`shape.kind`), input width and action count; the
    /// actor checks them against its own simulator.
    pub shape: RunShape,
    /// Which chunks an update may use.
    pub staleness: StalenessPolicy,
    /// Torch threads the actor should use for inference (at least 1; 0 on
    /// the wire reads as 1).
    pub torch_threads: usize,
    /// Sync mode: the run's env slots and the actor's groups at the join
    /// (`None` in async mode).
    pub slots: Option<SlotGrant>,
}

/// Sync mode's part of a grant.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SlotGrant {
    /// The run's env slots (`ppo.num_envs`).
    pub env_slots: usize,
    /// The groups the actor holds (none: it waits idle).
    pub held: Vec<HeldGroup>,
}

/// Why a join was refused (by the learner) or its answer cannot be used (by
/// the actor), naming the field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JoinError {
    /// The actor speaks another revision of the contract.
    #[error(
        "JoinRequest.proto_version: the actor speaks dialnav.v1 revision {actor}, the learner {learner}"
    )]
    ProtoVersion {
        /// The actor's revision.
        actor: u32,
        /// The learner's.
        learner: u32,
    },
    /// The actor cannot run the run's method.
    #[error("JoinRequest.methods: the run trains {run}; the actor offers {offered:?}")]
    Method {
        /// The run's method, as its wire name.
        run: &'static str,
        /// The actor's methods, as wire names (`unknown` for values that
        /// are none).
        offered: Vec<&'static str>,
    },
    /// The actor expects another input width or action count.
    #[error("JoinRequest.{field}: the actor expects {given}, the run has {want}")]
    Size {
        /// `input_dim` or `num_actions`.
        field: &'static str,
        /// The actor's.
        given: usize,
        /// The run's.
        want: usize,
    },
    /// More environments than one actor may run.
    #[error("JoinRequest.num_envs: {given}, at most {max}")]
    TooManyEnvs {
        /// Asked for.
        given: usize,
        /// The most allowed.
        max: usize,
    },
    /// The answer lacks a field the actor needs.
    #[error("JoinResponse.{0}: missing")]
    Missing(&'static str),
    /// The answer has no environments or no steps per chunk.
    #[error("JoinResponse.num_envs/n_steps: zero")]
    NoWork,
    /// A grant larger than an actor runs (it would allocate without bound).
    #[error("JoinResponse.{field}: {given}, at most {max}")]
    TooLarge {
        /// `num_envs` or `n_steps`.
        field: &'static str,
        /// The grant's.
        given: usize,
        /// The most an actor accepts.
        max: usize,
    },
    /// Env slots in async mode, or none in sync mode.
    #[error("JoinResponse.env_slots: {env_slots} in {mode} mode")]
    Slots {
        /// The answer's.
        env_slots: u32,
        /// `sync` or `async`.
        mode: &'static str,
    },
    /// A field that does not convert (an unknown method or mode, an invalid
    /// network shape).
    #[error(transparent)]
    Field(#[from] WireError),
}

impl JoinError {
    /// The gRPC code it maps to: mismatches between the two sides are
    /// `FAILED_PRECONDITION`, too many environments `OUT_OF_RANGE`, a
    /// malformed answer `INVALID_ARGUMENT`.
    pub fn code(&self) -> WireCode {
        match self {
            JoinError::ProtoVersion { .. } | JoinError::Method { .. } | JoinError::Size { .. } => {
                WireCode::FailedPrecondition
            }
            JoinError::TooManyEnvs { .. } => WireCode::OutOfRange,
            JoinError::Missing(_)
            | JoinError::NoWork
            | JoinError::Slots { .. }
            | JoinError::TooLarge { .. } => WireCode::InvalidArgument,
            JoinError::Field(e) => e.code,
        }
    }

    /// The field, as `Message.field`.
    pub fn field(&self) -> String {
        match self {
            JoinError::ProtoVersion { .. } => "JoinRequest.proto_version".into(),
            JoinError::Method { .. } => "JoinRequest.methods".into(),
            JoinError::Size { field, .. } => format!("JoinRequest.{field}"),
            JoinError::TooManyEnvs { .. } => "JoinRequest.num_envs".into(),
            JoinError::Missing(field) => format!("JoinResponse.{field}"),
            JoinError::NoWork => "JoinResponse.num_envs/n_steps".into(),
            JoinError::Slots { .. } => "JoinResponse.env_slots".into(),
            JoinError::TooLarge { field, .. } => format!("JoinResponse.{field}"),
            JoinError::Field(e) => e.field.clone(),
        }
    }
}

impl From<JoinError> for tonic::Status {
    fn from(e: JoinError) -> tonic::Status {
        e.code().status(e.to_string())
    }
}

/// The actor's request: this contract's [`PROTO_VERSION`], both methods
/// offered, no expected sizes (the actor checks the learner's against its
/// own simulator after the join).
pub fn join_request(ask: &JoinAsk) -> pb::JoinRequest {
    pb::JoinRequest {
        actor_id: ask.actor_id.clone(),
        run_id: ask.run_id,
        proto_version: PROTO_VERSION,
        methods: [InputKind::Joint, InputKind::DpP]
            .map(|k| method_to_wire(k) as i32)
            .to_vec(),
        num_envs: ask.num_envs.unwrap_or(0) as u32,
        seed: ask.seed,
        input_dim: 0,
        num_actions: 0,
    }
}

/// The learner's check of a request against its run: the proto version,
/// the method, the sizes the actor expects (where given) and the number of
/// environments. The actor id is cut to [`MAX_ACTOR_ID_CHARS`] characters,
/// `num_envs` 0 reads as `None`.
pub fn check_join(r: pb::JoinRequest, run: &JoinTerms) -> Result<JoinAsk, JoinError> {
    if r.proto_version != PROTO_VERSION {
        return Err(JoinError::ProtoVersion {
            actor: r.proto_version,
            learner: PROTO_VERSION,
        });
    }
    let method = method_to_wire(run.shape.kind);
    if !r.methods.contains(&(method as i32)) {
        return Err(JoinError::Method {
            run: method.as_str_name(),
            offered: r
                .methods
                .iter()
                .map(|m| {
                    pb::Method::try_from(*m)
                        .map(|m| m.as_str_name())
                        .unwrap_or("unknown")
                })
                .collect(),
        });
    }
    for (field, given, want) in [
        ("input_dim", r.input_dim as usize, run.shape.input_dim),
        ("num_actions", r.num_actions as usize, run.shape.num_actions),
    ] {
        if given != 0 && given != want {
            return Err(JoinError::Size { field, given, want });
        }
    }
    let num_envs = match r.num_envs as usize {
        0 => None,
        n if n > run.max_envs => {
            return Err(JoinError::TooManyEnvs {
                given: n,
                max: run.max_envs,
            });
        }
        n => Some(n),
    };
    Ok(JoinAsk {
        actor_id: r.actor_id.chars().take(MAX_ACTOR_ID_CHARS).collect(),
        run_id: r.run_id,
        num_envs,
        seed: r.seed,
    })
}

/// The learner's answer on the wire.
pub fn grant_to_wire(g: &JoinGrant) -> pb::JoinResponse {
    let (mode, max_policy_lag) = staleness_to_wire(g.staleness);
    pb::JoinResponse {
        incarnation: g.incarnation,
        method: method_to_wire(g.shape.kind) as i32,
        env: Some(env_config_to_wire(&g.env)),
        domain_toml: g.domain_toml.clone(),
        policy: Some(policy_config_to_wire(&g.policy)),
        num_envs: g.num_envs as u32,
        n_steps: g.n_steps as u32,
        seed: g.seed,
        policy_version: g.policy_version.0,
        input_dim: g.shape.input_dim as u32,
        num_actions: g.shape.num_actions as u32,
        mode: mode as i32,
        max_policy_lag,
        torch_threads: g.torch_threads as u32,
        env_slots: g.slots.as_ref().map_or(0, |s| s.env_slots as u32),
        assignment: g.slots.as_ref().map(|s| assignment_to_wire(&s.held)),
    }
}

/// The actor's reading of the learner's answer: method, configs (the
/// network's shape validated), mode, and at least one environment and step.
/// The simulator config and the domain are checked where the actor builds
/// its `Sim`.
pub fn grant_from_wire(r: pb::JoinResponse) -> Result<JoinGrant, JoinError> {
    let kind = method_from_wire(r.method, "JoinResponse.method")?;
    let env = env_config_from_wire(r.env.as_ref().ok_or(JoinError::Missing("env"))?);
    let policy = policy_config_from_wire(r.policy.as_ref().ok_or(JoinError::Missing("policy"))?)?;
    let staleness = staleness_from_wire(r.mode, r.max_policy_lag)?;
    if r.num_envs == 0 || r.n_steps == 0 {
        return Err(JoinError::NoWork);
    }
    for (field, given, max) in [
        ("num_envs", r.num_envs as usize, MAX_GRANT_ENVS),
        ("n_steps", r.n_steps as usize, MAX_GRANT_STEPS),
    ] {
        if given > max {
            return Err(JoinError::TooLarge { field, given, max });
        }
    }
    let slots = match (staleness, r.env_slots) {
        (StalenessPolicy::Sync, 0) => {
            return Err(JoinError::Slots {
                env_slots: 0,
                mode: "sync",
            });
        }
        (StalenessPolicy::Sync, n) => Some(SlotGrant {
            env_slots: n as usize,
            held: assignment_from_wire(
                &r.assignment.unwrap_or_default(),
                n as usize,
                "JoinResponse.assignment",
            )?,
        }),
        (StalenessPolicy::Async { .. }, 0) => None,
        (StalenessPolicy::Async { .. }, n) => {
            return Err(JoinError::Slots {
                env_slots: n,
                mode: "async",
            });
        }
    };
    Ok(JoinGrant {
        incarnation: r.incarnation,
        env,
        domain_toml: r.domain_toml,
        policy,
        num_envs: r.num_envs as usize,
        n_steps: r.n_steps as usize,
        seed: r.seed,
        policy_version: PolicyVersion(r.policy_version),
        shape: RunShape {
            kind,
            input_dim: r.input_dim as usize,
            num_actions: r.num_actions as usize,
        },
        staleness,
        torch_threads: r.torch_threads.max(1) as usize,
        slots,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TERMS: JoinTerms = JoinTerms {
        shape: RunShape {
            kind: InputKind::Joint,
            input_dim: 40,
            num_actions: 12,
        },
        max_envs: 4096,
    };

    fn ask() -> JoinAsk {
        JoinAsk {
            actor_id: "host-7".into(),
            run_id: 99,
            num_envs: Some(8),
            seed: Some(3),
        }
    }

    fn grant() -> JoinGrant {
        JoinGrant {
            incarnation: 5,
            env: EnvConfig {
                max_steps: 33,
                houses: vec!["a".into()],
                ..EnvConfig::default()
            },
            domain_toml: "[domain]".into(),
            policy: PolicyConfig {
                mlp_hidden: 32,
                hidden: 16,
                shared_lstm: true,
                ..PolicyConfig::default()
            },
            num_envs: 16,
            n_steps: 32,
            seed: 11,
            policy_version: PolicyVersion(4),
            shape: RunShape {
                kind: InputKind::DpP,
                input_dim: 30,
                num_actions: 6,
            },
            staleness: StalenessPolicy::Async { max_policy_lag: 2 },
            torch_threads: 1,
            slots: None,
        }
    }

    #[test]
    fn a_request_and_a_grant_round_trip() {
        assert_eq!(check_join(join_request(&ask()), &TERMS).unwrap(), ask());
        let learner_picks = JoinAsk {
            num_envs: None,
            seed: None,
            ..ask()
        };
        assert_eq!(
            check_join(join_request(&learner_picks), &TERMS).unwrap(),
            learner_picks
        );
        // Both methods are offered: a DP+P run takes the same request.
        let dpp = JoinTerms {
            shape: RunShape {
                kind: InputKind::DpP,
                ..TERMS.shape
            },
            ..TERMS
        };
        assert!(check_join(join_request(&ask()), &dpp).is_ok());
        assert_eq!(grant_from_wire(grant_to_wire(&grant())).unwrap(), grant());
        let sync = JoinGrant {
            staleness: StalenessPolicy::Sync,
            slots: Some(SlotGrant {
                env_slots: 32,
                held: vec![HeldGroup {
                    group: dialnav_common::env::seeds::SlotGroup {
                        first: 16,
                        count: 16,
                        generation: 1,
                    },
                    from: PolicyVersion(4),
                }],
            }),
            ..grant()
        };
        assert_eq!(grant_from_wire(grant_to_wire(&sync)).unwrap(), sync);
        let idle = JoinGrant {
            slots: Some(SlotGrant {
                env_slots: 32,
                held: vec![],
            }),
            ..sync.clone()
        };
        assert_eq!(grant_from_wire(grant_to_wire(&idle)).unwrap(), idle);
    }

    #[test]
    fn a_long_actor_id_is_cut() {
        let long = JoinAsk {
            actor_id: "é".repeat(100),
            ..ask()
        };
        let got = check_join(join_request(&long), &TERMS).unwrap();
        assert_eq!(got.actor_id, "é".repeat(MAX_ACTOR_ID_CHARS));
    }

    /// A change to a message.
    type Edit<M> = Box<dyn FnOnce(&mut M)>;

    fn refused(edit: impl FnOnce(&mut pb::JoinRequest)) -> (JoinError, tonic::Status) {
        let mut r = join_request(&ask());
        edit(&mut r);
        let e = check_join(r, &TERMS).unwrap_err();
        let status = tonic::Status::from(e.clone());
        (e, status)
    }

    #[test]
    fn every_refused_request_names_its_field_and_code() {
        let cases: [(Edit<pb::JoinRequest>, &str, tonic::Code); 5] = [
            (
                Box::new(|r| r.proto_version = PROTO_VERSION + 1),
                "JoinRequest.proto_version",
                tonic::Code::FailedPrecondition,
            ),
            (
                Box::new(|r| r.methods = vec![pb::Method::DpP as i32, 7]),
                "JoinRequest.methods",
                tonic::Code::FailedPrecondition,
            ),
            (
                Box::new(|r| r.input_dim = 3),
                "JoinRequest.input_dim",
                tonic::Code::FailedPrecondition,
            ),
            (
                Box::new(|r| r.num_actions = 13),
                "JoinRequest.num_actions",
                tonic::Code::FailedPrecondition,
            ),
            (
                Box::new(|r| r.num_envs = 4097),
                "JoinRequest.num_envs",
                tonic::Code::OutOfRange,
            ),
        ];
        for (edit, field, code) in cases {
            let (e, status) = refused(edit);
            assert_eq!(e.field(), field);
            assert_eq!(status.code(), code, "{field}");
            assert!(
                status.message().starts_with(&format!("{field}: ")),
                "{}",
                status.message()
            );
        }
        // The messages actors and tests read.
        let (_, s) = refused(|r| r.proto_version = PROTO_VERSION + 1);
        assert_eq!(
            s.message(),
            format!(
                "JoinRequest.proto_version: the actor speaks dialnav.v1 revision {}, the learner {PROTO_VERSION}",
                PROTO_VERSION + 1
            )
        );
        let (_, s) = refused(|r| r.methods = vec![pb::Method::DpP as i32, 7]);
        assert_eq!(
            s.message(),
            "JoinRequest.methods: the run trains METHOD_JOINT; the actor offers [\"METHOD_DP_P\", \"unknown\"]"
        );
        let (_, s) = refused(|r| r.input_dim = 3);
        assert_eq!(
            s.message(),
            "JoinRequest.input_dim: the actor expects 3, the run has 40"
        );
        let (_, s) = refused(|r| r.num_envs = 5000);
        assert_eq!(s.message(), "JoinRequest.num_envs: 5000, at most 4096");
    }

    #[test]
    fn every_unusable_grant_names_its_field() {
        let cases: [(Edit<pb::JoinResponse>, &str, &str); 11] = [
            (
                Box::new(|r| r.num_envs = 5000),
                "JoinResponse.num_envs",
                "JoinResponse.num_envs: 5000, at most 4096",
            ),
            (
                Box::new(|r| r.n_steps = 1 << 20),
                "JoinResponse.n_steps",
                "JoinResponse.n_steps: 1048576, at most 65536",
            ),
            (
                Box::new(|r| r.env_slots = 8),
                "JoinResponse.env_slots",
                "JoinResponse.env_slots: 8 in async mode",
            ),
            (
                Box::new(|r| {
                    r.mode = pb::Mode::Sync as i32;
                    r.env_slots = 8;
                    r.assignment = Some(pb::SlotAssignment {
                        groups: vec![pb::HeldGroup {
                            group: Some(pb::SlotGroup {
                                first_slot: 4,
                                num_envs: 8,
                                generation: 0,
                            }),
                            from_version: 0,
                        }],
                    });
                }),
                "JoinResponse.assignment.groups",
                "JoinResponse.assignment.groups: slots 4..12 beyond the run's 8",
            ),
            (
                Box::new(|r| r.method = 0),
                "JoinResponse.method",
                "JoinResponse.method: unknown method 0",
            ),
            (
                Box::new(|r| r.env = None),
                "JoinResponse.env",
                "JoinResponse.env: missing",
            ),
            (
                Box::new(|r| r.policy = None),
                "JoinResponse.policy",
                "JoinResponse.policy: missing",
            ),
            (
                Box::new(|r| r.policy.as_mut().unwrap().hidden = 0),
                "PolicyConfig.hidden",
                "PolicyConfig.hidden: ",
            ),
            (
                Box::new(|r| r.mode = 9),
                "JoinResponse.mode",
                "JoinResponse.mode: unknown mode 9",
            ),
            (
                Box::new(|r| r.num_envs = 0),
                "JoinResponse.num_envs/n_steps",
                "JoinResponse.num_envs/n_steps: zero",
            ),
            (
                Box::new(|r| r.n_steps = 0),
                "JoinResponse.num_envs/n_steps",
                "JoinResponse.num_envs/n_steps: zero",
            ),
        ];
        for (edit, field, message) in cases {
            let mut r = grant_to_wire(&grant());
            edit(&mut r);
            let e = grant_from_wire(r).unwrap_err();
            assert_eq!(e.field(), field);
            assert!(e.to_string().starts_with(message), "{e}");
            assert_eq!(e.code(), WireCode::InvalidArgument, "{field}");
        }
        let mut r = grant_to_wire(&grant());
        r.torch_threads = 0;
        assert_eq!(grant_from_wire(r).unwrap().torch_threads, 1);
    }
}
