//! The policy server's sessions: one conversation each (the policy's
//! [`PolicySession`], the tracker, the house, the turn), the cap on how many
//! are open, expiry after a TTL, and the turns of many sessions decided in
//! one forward pass. Pure apart from the model: time comes in as `now`.

use std::collections::HashMap;
use std::fmt;
use std::time::{Duration, Instant};

use dialnav_common::agent::model_agent::{PolicySession, Turn, decide_together};
use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::env::act::Action;
use dialnav_common::env::ids::HouseId;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::sim::{Observation, Sim};
use dialnav_common::env::tracker::Tracker;
use dialnav_proto::policy::{OpenSession, Perceived};

/// A session's id: 128 random bits, as 32 hex digits on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SessionId(u128);

impl SessionId {
    /// A fresh random id.
    pub fn random() -> SessionId {
        SessionId(rand::random())
    }

    /// Parses the wire form; `None` for anything that is not 32 hex digits.
    pub fn parse(s: &str) -> Option<SessionId> {
        (s.len() == 32 && s.bytes().all(|b| b.is_ascii_hexdigit()))
            .then(|| u128::from_str_radix(s, 16).ok().map(SessionId))
            .flatten()
    }
}

impl fmt::Display for SessionId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

/// Why a session call was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    /// No such session (never opened, closed, or expired).
    #[error("no session {0:?} (never opened, closed, or expired after its TTL)")]
    NotFound(String),
    /// The session ended (a report, or its last turn).
    #[error("session {id} is over: {why}")]
    Over {
        /// The session.
        id: SessionId,
        /// `it reported` or `it reached max_steps`.
        why: &'static str,
    },
    /// The cap on open sessions is reached.
    #[error(
        "{open} sessions are open, the most this server keeps (--max-sessions); close one or wait for idle ones to expire"
    )]
    Full {
        /// Sessions open.
        open: usize,
    },
}

impl From<SessionError> for tonic::Status {
    fn from(e: SessionError) -> tonic::Status {
        let message = e.to_string();
        match e {
            SessionError::NotFound(_) => tonic::Status::not_found(message),
            SessionError::Over { .. } => tonic::Status::failed_precondition(message),
            SessionError::Full { .. } => tonic::Status::resource_exhausted(message),
        }
    }
}

/// One conversation.
#[derive(Debug)]
struct Conversation {
    policy: PolicySession,
    tracker: Tracker,
    house: HouseId,
    /// Turns taken.
    turn: u32,
    /// The action of the last turn (the tracker takes its feedback next).
    last: Option<Action>,
    over: Option<&'static str>,
    last_used: Instant,
}

/// One turn's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Turned {
    /// The action to carry out.
    pub action: Action,
    /// The house of the session (an inform names its value).
    pub house: HouseId,
    /// The turn's number, from 0.
    pub turn: u32,
    /// The session is over after this action.
    pub over: bool,
}

/// Every open session of one policy.
#[derive(Debug)]
pub struct SessionTable {
    model: ActorCritic,
    sim: Sim,
    kind: InputKind,
    sessions: HashMap<SessionId, Conversation>,
    max_sessions: usize,
    ttl: Duration,
    /// Forward passes run (one per batch that needed the model).
    pub forward_passes: u64,
}

impl SessionTable {
    /// An empty table for `model`, a policy of input `kind` on `sim`.
    pub fn new(
        model: ActorCritic,
        sim: Sim,
        kind: InputKind,
        max_sessions: usize,
        ttl: Duration,
    ) -> SessionTable {
        SessionTable {
            model,
            sim,
            kind,
            sessions: HashMap::new(),
            max_sessions,
            ttl,
            forward_passes: 0,
        }
    }

    /// The simulator whose domain and limits the sessions follow.
    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    /// Sessions open.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// No session is open.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    /// Opens a session under the id `id` (random, from the caller).
    pub fn open(
        &mut self,
        id: SessionId,
        open: OpenSession,
        now: Instant,
    ) -> Result<(), SessionError> {
        if self.sessions.len() >= self.max_sessions {
            return Err(SessionError::Full {
                open: self.sessions.len(),
            });
        }
        let policy = PolicySession::new(
            &self.model,
            &self.sim,
            self.kind,
            !open.sampled,
            open.sampling_seed,
        );
        self.sessions.insert(
            id,
            Conversation {
                policy,
                tracker: Tracker::new(self.sim.domain().num_entities()),
                house: open.house,
                turn: 0,
                last: None,
                over: None,
                last_used: now,
            },
        );
        Ok(())
    }

    /// Closes a session.
    pub fn close(&mut self, id: &str) -> Result<(), SessionError> {
        SessionId::parse(id)
            .and_then(|i| self.sessions.remove(&i))
            .map(|_| ())
            .ok_or_else(|| SessionError::NotFound(id.to_owned()))
    }

    /// Drops the sessions idle for longer than the TTL; returns how many.
    pub fn expire(&mut self, now: Instant) -> usize {
        let before = self.sessions.len();
        let ttl = self.ttl;
        self.sessions
            .retain(|_, c| now.saturating_duration_since(c.last_used) <= ttl);
        before - self.sessions.len()
    }

    /// One turn for each request, the model run once for all that need a
    /// decision; a session named twice takes its turns in order (a later
    /// forward pass for the second). Results in request order.
    pub fn act(
        &mut self,
        requests: &[(&str, Perceived)],
        now: Instant,
    ) -> Vec<Result<Turned, SessionError>> {
        let mut results: Vec<Option<Result<Turned, SessionError>>> = vec![None; requests.len()];
        let mut pending: Vec<usize> = (0..requests.len()).collect();
        while !pending.is_empty() {
            // This round: the first request of each session still pending.
            let mut round: Vec<(usize, SessionId, Conversation)> = Vec::new();
            let mut later = Vec::new();
            for i in pending {
                let (id, _) = requests[i];
                match SessionId::parse(id) {
                    Some(sid) if round.iter().any(|(_, s, _)| *s == sid) => later.push(i),
                    Some(sid) => match self.sessions.remove(&sid) {
                        Some(c) => round.push((i, sid, c)),
                        None => results[i] = Some(Err(SessionError::NotFound(id.to_owned()))),
                    },
                    None => results[i] = Some(Err(SessionError::NotFound(id.to_owned()))),
                }
            }
            pending = later;
            let mut decide = Vec::new();
            for (k, (i, sid, c)) in round.iter_mut().enumerate() {
                c.last_used = now;
                if let Some(why) = c.over {
                    results[*i] = Some(Err(SessionError::Over { id: *sid, why }));
                    continue;
                }
                let p = requests[*i].1;
                if let Some(last) = c.last {
                    c.tracker.update(last, p.feedback);
                }
                let obs = Observation {
                    robot_room: p.robot_room,
                    user_present: p.user_present,
                    feedback: p.feedback,
                    t: c.turn,
                };
                match c.policy.begin_turn(&obs, &c.tracker) {
                    Turn::Act(action) => {
                        results[*i] =
                            Some(Ok(Self::took_with(self.sim.config().max_steps, c, action)))
                    }
                    Turn::Decide => decide.push(k),
                }
            }
            if !decide.is_empty() {
                self.forward_passes += 1;
                let mut refs: Vec<&mut PolicySession> = round
                    .iter_mut()
                    .enumerate()
                    .filter(|(k, _)| decide.contains(k))
                    .map(|(_, (_, _, c))| &mut c.policy)
                    .collect();
                let actions = decide_together(&self.model, &mut refs);
                for (&k, action) in decide.iter().zip(actions) {
                    let (i, _, c) = &mut round[k];
                    results[*i] = Some(Ok(Self::took_with(self.sim.config().max_steps, c, action)));
                }
            }
            for (_, sid, c) in round {
                self.sessions.insert(sid, c);
            }
        }
        results
            .into_iter()
            .map(|r| r.expect("every request answered"))
            .collect()
    }

    /// Records that `c` took `action` this turn.
    fn took_with(max_steps: u32, c: &mut Conversation, action: Action) -> Turned {
        let turn = c.turn;
        c.turn += 1;
        c.last = Some(action);
        c.over = if action == Action::Report {
            Some("it reported")
        } else if c.turn >= max_steps {
            Some("it reached max_steps")
        } else {
            None
        };
        Turned {
            action,
            house: c.house,
            turn,
            over: c.over.is_some(),
        }
    }
}

#[cfg(test)]
mod tests {
    use dialnav_common::agent::model_agent::ModelAgent;
    use dialnav_common::agent::policy::PolicyConfig;
    use dialnav_common::env::eval::Agent;
    use dialnav_common::env::input::RunShape;
    use dialnav_common::env::seeds::eval_episode_seed;
    use tch::Device;

    use super::*;

    fn model(sim: &Sim, seed: u64) -> ActorCritic {
        let shape = RunShape::new(InputKind::Joint, sim);
        ActorCritic::new_seeded(
            &PolicyConfig::default(),
            shape.input_dim,
            shape.num_actions,
            Device::Cpu,
            seed,
        )
    }

    fn open(house: usize, sim: &Sim) -> OpenSession {
        OpenSession {
            house: HouseId::from_index(house),
            robot_room: sim.domain().entrance,
            sampled: false,
            sampling_seed: 0,
        }
    }

    fn perceived(obs: &Observation) -> Perceived {
        Perceived {
            robot_room: obs.robot_room,
            user_present: obs.user_present,
            feedback: obs.feedback,
        }
    }

    #[test]
    fn session_ids_print_and_parse_back_and_refuse_anything_else() {
        let id = SessionId(0x0123_4567_89ab_cdef_0011_2233_4455_6677);
        assert_eq!(SessionId::parse(&id.to_string()), Some(id));
        for bad in ["", "xyz", "0123", &"g".repeat(32), &"0".repeat(33)] {
            assert_eq!(SessionId::parse(bad), None, "{bad}");
        }
    }

    /// Several sessions playing simulated episodes side by side, their
    /// turns taken together: each plays the episode a `ModelAgent` plays
    /// alone, and every batch of turns runs one forward pass.
    #[test]
    fn sessions_decided_together_play_the_episodes_each_plays_alone() {
        let sim = Sim::paper();
        let m = model(&sim, 3);
        let mut table = SessionTable::new(
            m.cpu_copy(),
            sim.clone(),
            InputKind::Joint,
            16,
            Duration::from_secs(60),
        );
        let now = Instant::now();
        let n = 4;
        let mut states = Vec::new();
        let mut alone = Vec::new();
        let mut ids = Vec::new();
        for i in 0..n {
            let seed = eval_episode_seed(0, i as u64);
            let mut st = sim.new_state(seed);
            let obs = sim.reset(&mut st, seed);
            let id = SessionId(i as u128 + 1);
            table.open(id, open(st.house().index(), &sim), now).unwrap();
            let mut agent = ModelAgent::new(m.cpu_copy(), &sim, InputKind::Joint, true);
            agent.begin(&obs, st.house(), seed);
            alone.push((agent, Tracker::new(sim.domain().num_entities())));
            states.push((st, obs, false));
            ids.push(id.to_string());
        }
        let mut batches = 0;
        loop {
            let live: Vec<usize> = (0..n).filter(|&i| !states[i].2).collect();
            if live.is_empty() {
                break;
            }
            let reqs: Vec<(&str, Perceived)> = live
                .iter()
                .map(|&i| (ids[i].as_str(), perceived(&states[i].1)))
                .collect();
            let before = table.forward_passes;
            let turned = table.act(&reqs, now);
            batches += 1;
            assert!(table.forward_passes - before <= 1, "one pass per batch");
            for (&i, t) in live.iter().zip(turned) {
                let t = t.unwrap();
                let (agent, tracker) = &mut alone[i];
                let (st, obs, done) = &mut states[i];
                let expected = agent.act(obs, tracker);
                assert_eq!(t.action, expected, "session {i} turn {}", t.turn);
                let step = sim.step(st, t.action);
                tracker.update(t.action, step.observation.feedback);
                *obs = step.observation;
                assert_eq!(t.over, step.done(), "session {i} turn {}", t.turn);
                *done = step.done();
            }
        }
        assert!(batches > 1);
        // Over: a further turn is refused.
        let again = table.act(&[(ids[0].as_str(), perceived(&states[0].1))], now);
        assert!(
            matches!(again[0], Err(SessionError::Over { .. })),
            "{again:?}"
        );
    }

    #[test]
    fn the_cap_refuses_one_session_past_it_and_the_ttl_expires_idle_ones() {
        let sim = Sim::paper();
        let t0 = Instant::now();
        let mut table = SessionTable::new(
            model(&sim, 1),
            sim.clone(),
            InputKind::Joint,
            2,
            Duration::from_secs(10),
        );
        table.open(SessionId(1), open(0, &sim), t0).unwrap();
        table.open(SessionId(2), open(0, &sim), t0).unwrap();
        assert_eq!(
            table.open(SessionId(3), open(0, &sim), t0),
            Err(SessionError::Full { open: 2 })
        );
        // Session 1 acts at t0 + 8 s; at t0 + 12 s only session 2 is idle past 10 s.
        let obs = Perceived {
            robot_room: sim.domain().entrance,
            user_present: true,
            feedback: dialnav_common::env::act::Feedback::None,
        };
        let id1 = SessionId(1).to_string();
        assert!(table.act(&[(&id1, obs)], t0 + Duration::from_secs(8))[0].is_ok());
        assert_eq!(table.expire(t0 + Duration::from_secs(12)), 1);
        assert_eq!(table.len(), 1);
        let id2 = SessionId(2).to_string();
        assert_eq!(
            table.act(&[(&id2, obs)], t0 + Duration::from_secs(12))[0],
            Err(SessionError::NotFound(id2.clone()))
        );
        assert!(table.open(SessionId(3), open(0, &sim), t0).is_ok());
        assert_eq!(table.close(&id1), Ok(()));
        assert_eq!(table.close(&id1), Err(SessionError::NotFound(id1.clone())));
        assert!(matches!(
            table.close("nonsense"),
            Err(SessionError::NotFound(_))
        ));
    }

    /// A session named twice in one batch takes both turns, in order, as
    /// two turns one after the other would.
    #[test]
    fn a_session_named_twice_in_a_batch_takes_its_turns_in_order() {
        let sim = Sim::paper();
        let m = model(&sim, 5);
        let now = Instant::now();
        let obs = Perceived {
            robot_room: sim.domain().entrance,
            user_present: true,
            feedback: dialnav_common::env::act::Feedback::None,
        };
        let id = SessionId(9).to_string();
        let mut together = SessionTable::new(
            m.cpu_copy(),
            sim.clone(),
            InputKind::Joint,
            4,
            Duration::from_secs(60),
        );
        together.open(SessionId(9), open(0, &sim), now).unwrap();
        let both = together.act(&[(&id, obs), (&id, obs)], now);
        let mut apart = SessionTable::new(
            m.cpu_copy(),
            sim.clone(),
            InputKind::Joint,
            4,
            Duration::from_secs(60),
        );
        apart.open(SessionId(9), open(0, &sim), now).unwrap();
        let first = apart.act(&[(&id, obs)], now).remove(0);
        let second = apart.act(&[(&id, obs)], now).remove(0);
        assert_eq!(both, vec![first, second]);
        assert_eq!(both[1].as_ref().unwrap().turn, 1);
    }
}
