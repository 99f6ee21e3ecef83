//! The policy server's wire (`dialnav.v1.Policy`, `policy.proto`), both
//! sides: the requests a robot (or `learner eval --policy-server`) sends,
//! checked against the policy's domain on arrival, and the replies, built
//! from domain types. Names travel on the wire (houses, rooms, dialog acts);
//! indices stay inside.

use dialnav_common::env::act::{Action, ActionSpace, Feedback};
use dialnav_common::env::domain::Domain;
use dialnav_common::env::ids::{HouseId, RoomId};
use dialnav_common::env::sim::Observation;

use crate::pb;

/// A request the domain does not accept: which field, which value, and what
/// it could have been.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct PolicyRequestError {
    /// The field, as `message.field`.
    pub field: &'static str,
    /// What is wrong with it.
    pub message: String,
}

impl From<PolicyRequestError> for tonic::Status {
    fn from(e: PolicyRequestError) -> tonic::Status {
        tonic::Status::invalid_argument(e.to_string())
    }
}

fn bad(field: &'static str, message: String) -> PolicyRequestError {
    PolicyRequestError { field, message }
}

fn room(domain: &Domain, field: &'static str, name: &str) -> Result<RoomId, PolicyRequestError> {
    domain
        .rooms
        .iter()
        .position(|r| r == name)
        .map(RoomId::from_index)
        .ok_or_else(|| {
            bad(
                field,
                format!(
                    "no room {name:?} in the policy's domain (rooms: {})",
                    domain.rooms.join(", ")
                ),
            )
        })
}

/// A checked `OpenSession` request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenSession {
    /// The house the robot shows.
    pub house: HouseId,
    /// The robot's start room.
    pub robot_room: RoomId,
    /// Sample instead of the arg-max.
    pub sampled: bool,
    /// The sampling's seed.
    pub sampling_seed: u64,
}

/// Checks an `OpenSession` request against the domain.
pub fn open_session_from_wire(
    req: &pb::OpenSessionRequest,
    domain: &Domain,
) -> Result<OpenSession, PolicyRequestError> {
    let house = domain.house_by_name(&req.house).ok_or_else(|| {
        let names: Vec<&str> = domain.houses.iter().map(|h| h.name.as_str()).collect();
        bad(
            "OpenSessionRequest.house",
            format!(
                "no house {:?} in the policy's domain (houses: {})",
                req.house,
                names.join(", ")
            ),
        )
    })?;
    let robot_room = if req.robot_room.is_empty() {
        domain.entrance
    } else {
        room(domain, "OpenSessionRequest.robot_room", &req.robot_room)?
    };
    Ok(OpenSession {
        house,
        robot_room,
        sampled: req.sample,
        sampling_seed: req.sample_seed,
    })
}

/// The `OpenSession` request for a session in `house`, the robot in
/// `robot_room` (the client's side).
pub fn open_session_to_wire(domain: &Domain, open: OpenSession) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        house: domain.house(open.house).name.clone(),
        robot_room: domain.room_name(open.robot_room).to_owned(),
        sample: open.sampled,
        sample_seed: open.sampling_seed,
    }
}

/// `OpenSession`'s reply.
pub fn open_session_reply(session_id: &str, ttl_seconds: f64) -> pb::OpenSessionReply {
    pb::OpenSessionReply {
        session_id: session_id.to_owned(),
        ttl_seconds,
    }
}

/// The session id an `OpenSession` reply carries (the client's side).
pub fn session_id_of(reply: &pb::OpenSessionReply) -> &str {
    &reply.session_id
}

/// The session a `CloseSession` request names.
pub fn close_session_from_wire(req: &pb::CloseSessionRequest) -> &str {
    &req.session_id
}

/// The `CloseSession` request for a session (the client's side).
pub fn close_session_to_wire(session_id: &str) -> pb::CloseSessionRequest {
    pb::CloseSessionRequest {
        session_id: session_id.to_owned(),
    }
}

/// What the robot perceived, checked: its room, whether the user is there,
/// the user's feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Perceived {
    /// The robot's room.
    pub robot_room: RoomId,
    /// The user is in the robot's room.
    pub user_present: bool,
    /// The user's answer to the previous action.
    pub feedback: Feedback,
}

/// A checked `Act` request: the session id and what the robot perceived.
pub fn act_from_wire<'a>(
    req: &'a pb::ActRequest,
    domain: &Domain,
) -> Result<(&'a str, Perceived), PolicyRequestError> {
    let p = req
        .perception
        .as_ref()
        .ok_or_else(|| bad("ActRequest.perception", "missing".into()))?;
    let feedback = match pb::Feedback::try_from(p.feedback) {
        Ok(pb::Feedback::None) => Feedback::None,
        Ok(pb::Feedback::Positive) => Feedback::Positive,
        Ok(pb::Feedback::Negative) => Feedback::Negative,
        Ok(pb::Feedback::Unspecified) | Err(_) => {
            return Err(bad(
                "Perception.feedback",
                format!(
                    "{} is not one of FEEDBACK_NONE, FEEDBACK_POSITIVE, FEEDBACK_NEGATIVE",
                    p.feedback
                ),
            ));
        }
    };
    Ok((
        &req.session_id,
        Perceived {
            robot_room: room(domain, "Perception.robot_room", &p.robot_room)?,
            user_present: p.user_present,
            feedback,
        },
    ))
}

/// The `Act` request for an observation (the client's side).
pub fn act_to_wire(domain: &Domain, session_id: &str, obs: &Observation) -> pb::ActRequest {
    pb::ActRequest {
        session_id: session_id.to_owned(),
        perception: Some(pb::Perception {
            robot_room: domain.room_name(obs.robot_room).to_owned(),
            user_present: obs.user_present,
            feedback: match obs.feedback {
                Feedback::None => pb::Feedback::None,
                Feedback::Positive => pb::Feedback::Positive,
                Feedback::Negative => pb::Feedback::Negative,
            } as i32,
        }),
    }
}

/// The reply to one turn.
pub fn act_reply(
    domain: &Domain,
    house: HouseId,
    action: Action,
    turn: u32,
    session_over: bool,
) -> pb::ActReply {
    let act = action.act(domain, house);
    pb::ActReply {
        action_index: ActionSpace::of(domain).encode(action) as u32,
        dialog_act: act.to_string(),
        intent: act.intent.to_owned(),
        room: act.domain.unwrap_or_default().to_owned(),
        slot: act.slot.unwrap_or_default().to_owned(),
        value: act.value.unwrap_or_default().to_owned(),
        turn,
        session_over,
    }
}

/// The action a reply names (the client's side): its index, checked
/// against the domain's action space.
pub fn action_from_reply(
    reply: &pb::ActReply,
    domain: &Domain,
) -> Result<Action, PolicyRequestError> {
    ActionSpace::of(domain)
        .decode(reply.action_index as usize)
        .ok_or_else(|| {
            bad(
                "ActReply.action_index",
                format!(
                    "{} is past the domain's {} actions",
                    reply.action_index,
                    ActionSpace::of(domain).len()
                ),
            )
        })
}

/// `Describe`'s reply.
pub fn policy_info(method: &str, domain: &Domain, max_steps: u32) -> pb::PolicyInfo {
    pb::PolicyInfo {
        method: method.to_owned(),
        houses: domain.houses.iter().map(|h| h.name.clone()).collect(),
        rooms: domain.rooms.clone(),
        entrance: domain.room_name(domain.entrance).to_owned(),
        max_steps,
        num_actions: ActionSpace::of(domain).len() as u32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn perception(room: &str, feedback: i32) -> pb::ActRequest {
        pb::ActRequest {
            session_id: "s".into(),
            perception: Some(pb::Perception {
                robot_room: room.into(),
                user_present: true,
                feedback,
            }),
        }
    }

    #[test]
    fn an_observation_goes_and_comes_back_the_same() {
        let d = Domain::paper();
        for (r, fb) in [
            (0, Feedback::None),
            (1, Feedback::Positive),
            (d.num_rooms() - 1, Feedback::Negative),
        ] {
            let obs = Observation {
                robot_room: RoomId::from_index(r),
                user_present: r % 2 == 0,
                feedback: fb,
                t: 3,
            };
            let req = act_to_wire(&d, "id", &obs);
            let (id, p) = act_from_wire(&req, &d).unwrap();
            assert_eq!(id, "id");
            assert_eq!(
                p,
                Perceived {
                    robot_room: obs.robot_room,
                    user_present: obs.user_present,
                    feedback: fb
                }
            );
        }
    }

    #[test]
    fn unknown_names_and_feedback_are_refused_naming_the_field() {
        let d = Domain::paper();
        let e = act_from_wire(&perception("attic", 1), &d).unwrap_err();
        assert_eq!(e.field, "Perception.robot_room");
        assert!(e.message.contains("\"attic\""), "{e}");
        for fb in [0, 4, -1] {
            let e = act_from_wire(&perception(&d.rooms[0], fb), &d).unwrap_err();
            assert_eq!(e.field, "Perception.feedback", "{fb}");
        }
        let missing = pb::ActRequest {
            session_id: "s".into(),
            perception: None,
        };
        assert_eq!(
            act_from_wire(&missing, &d).unwrap_err().field,
            "ActRequest.perception"
        );
        let open = pb::OpenSessionRequest {
            house: "no such house".into(),
            ..Default::default()
        };
        let e = open_session_from_wire(&open, &d).unwrap_err();
        assert_eq!(e.field, "OpenSessionRequest.house");
        assert!(e.message.contains(&d.houses[0].name), "{e}");
    }

    #[test]
    fn an_open_request_without_a_room_starts_at_the_entrance() {
        let d = Domain::paper();
        let open = pb::OpenSessionRequest {
            house: d.houses[1].name.clone(),
            ..Default::default()
        };
        let o = open_session_from_wire(&open, &d).unwrap();
        assert_eq!(o.house, HouseId::from_index(1));
        assert_eq!(o.robot_room, d.entrance);
        let round = open_session_from_wire(&open_session_to_wire(&d, o), &d).unwrap();
        assert_eq!(round, o);
    }

    #[test]
    fn a_reply_names_the_act_and_decodes_to_its_action() {
        let d = Domain::paper();
        let space = ActionSpace::of(&d);
        for i in 0..space.len() {
            let a = space.decode(i).unwrap();
            let r = act_reply(&d, HouseId::from_index(0), a, 2, a == Action::Report);
            assert_eq!(r.action_index as usize, i);
            assert_eq!(r.dialog_act, a.act(&d, HouseId::from_index(0)).to_string());
            assert!(r.dialog_act.starts_with(&r.intent), "{}", r.dialog_act);
            assert_eq!(action_from_reply(&r, &d).unwrap(), a);
        }
        let goto = act_reply(
            &d,
            HouseId::from_index(0),
            Action::Goto(RoomId::from_index(1)),
            0,
            false,
        );
        assert_eq!(goto.room, d.rooms[1]);
        assert_eq!(goto.dialog_act, format!("goto-{}-none-none", d.rooms[1]));
        let past = pb::ActReply {
            action_index: space.len() as u32,
            ..Default::default()
        };
        assert!(action_from_reply(&past, &d).is_err());
    }
}
