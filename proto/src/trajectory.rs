//! Trajectory chunks between wire and domain: [`trajectory_to_wire`] on the
//! actor, [`trajectory_from_wire`] on the learner, which checks every shape,
//! number and range against the run's [`ChunkSpec`] and names the first
//! field that is wrong; and the reply to a push, a [`PushOutcome`].

use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk};
use dialnav_common::env::sim::EpisodeStats;

use crate::{Rejection, WireCode, WireError, pb};

/// What the learner's run expects of every chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkSpec {
    /// Width of one observation.
    pub obs_dim: usize,
    /// Actions the policy chooses among.
    pub num_actions: usize,
    /// Steps per environment in a chunk.
    pub n_steps: usize,
    /// LSTM width (the recurrent state is `[B, lstm_hidden]`).
    pub lstm_hidden: usize,
    /// Most environments one chunk may carry.
    pub max_envs: usize,
    /// The simulator's step limit (bounds episode lengths and env steps).
    pub max_steps: u32,
}

/// Ids that travel with a chunk but are not part of the engine's chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkIds {
    /// The run id of the actor's join.
    pub run_id: u64,
    /// The learner incarnation the actor joined.
    pub incarnation: u64,
}

/// A chunk on the wire.
pub fn trajectory_to_wire(
    chunk: &TrajectoryChunk,
    ids: ChunkIds,
    collect_seconds: f64,
) -> pb::Trajectory {
    let [ah, ac, ch, cc] = chunk.initial_state.clone();
    pb::Trajectory {
        run_id: ids.run_id,
        incarnation: ids.incarnation,
        policy_version: chunk.policy_version.0,
        num_envs: chunk.num_envs as u32,
        n_steps: chunk.n_steps as u32,
        obs_dim: chunk.obs_dim as u32,
        obs: chunk.obs.clone(),
        episode_starts: chunk.episode_starts.clone(),
        actions: chunk.actions.clone(),
        log_probs: chunk.log_probs.clone(),
        values: chunk.values.clone(),
        rewards: chunk.rewards.clone(),
        terminated: chunk.terminated.clone(),
        truncated: chunk.truncated.clone(),
        truncation_values: chunk.truncation_values.clone(),
        last_values: chunk.last_values.clone(),
        env_steps: chunk.env_steps,
        initial_state: Some(pb::RecurrentState {
            actor_h: ah,
            actor_c: ac,
            critic_h: ch,
            critic_c: cc,
        }),
        episodes: chunk
            .episodes
            .iter()
            .map(|e| pb::Episode {
                success: e.success,
                length: e.length,
                proximity_rate: e.proximity_rate,
            })
            .collect(),
        collect_seconds,
    }
}

/// The seconds the actor says it took to collect a chunk, if they are a
/// duration (finite, at least 0).
pub fn collect_seconds(t: &pb::Trajectory) -> Option<f64> {
    (t.collect_seconds.is_finite() && t.collect_seconds >= 0.0).then_some(t.collect_seconds)
}

/// What the learner made of one `PushTrajectories` call.
///
/// The names differ from `PushReply`'s on purpose: outside `proto`, a
/// wire-only field name read as `.field` is how the source scan in
/// `tests/tests/wire_fields.rs` finds wire messages read by hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PushOutcome {
    /// Chunks of the call the learner accepted.
    pub chunks_accepted: u64,
    /// Chunks of the call dropped as stale (too old a policy version).
    pub chunks_stale: u64,
    /// Sync mode: the current version's batch still needs chunks, so the
    /// actor may collect another with the same weights.
    pub wants_more: bool,
    /// The learner's current policy version.
    pub policy_version: PolicyVersion,
}

/// A push's outcome on the wire.
pub fn push_reply_to_wire(o: &PushOutcome) -> pb::PushReply {
    pb::PushReply {
        accepted: o.chunks_accepted,
        dropped_stale: o.chunks_stale,
        want_more: o.wants_more,
        policy_version: o.policy_version.0,
    }
}

/// A push's outcome from the wire (every value is meaningful).
pub fn push_reply_from_wire(r: pb::PushReply) -> PushOutcome {
    PushOutcome {
        chunks_accepted: r.accepted,
        chunks_stale: r.dropped_stale,
        wants_more: r.want_more,
        policy_version: PolicyVersion(r.policy_version),
    }
}

fn shape(field: &str, message: String) -> WireError {
    WireError::new(
        WireCode::InvalidArgument,
        Rejection::Shape,
        format!("Trajectory.{field}"),
        message,
    )
}

fn range(field: String, message: String) -> WireError {
    WireError::new(
        WireCode::OutOfRange,
        Rejection::OutOfRange,
        format!("Trajectory.{field}"),
        message,
    )
}

fn check_len<T>(field: &str, v: &[T], want: usize) -> Result<(), WireError> {
    if v.len() == want {
        return Ok(());
    }
    Err(shape(
        field,
        format!("{} values, the shape needs {want}", v.len()),
    ))
}

fn check_finite(field: &str, v: &[f32]) -> Result<(), WireError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(WireError::new(
            WireCode::InvalidArgument,
            Rejection::NonFinite,
            format!("Trajectory.{field}[{i}]"),
            format!("{} is not finite", v[i]),
        )),
    }
}

/// The ids of a wire chunk and the engine's chunk, once every field fits
/// `spec`.
pub fn trajectory_from_wire(
    t: pb::Trajectory,
    spec: &ChunkSpec,
) -> Result<(ChunkIds, TrajectoryChunk), WireError> {
    let (b, steps, dim) = (t.num_envs as usize, t.n_steps as usize, t.obs_dim as usize);
    if b == 0 || b > spec.max_envs {
        return Err(range(
            "num_envs".into(),
            format!("{b}, expected 1 to {}", spec.max_envs),
        ));
    }
    if steps != spec.n_steps {
        return Err(shape(
            "n_steps",
            format!("{steps}, the run's n_steps is {}", spec.n_steps),
        ));
    }
    if dim != spec.obs_dim {
        return Err(shape(
            "obs_dim",
            format!("{dim}, the run's input width is {}", spec.obs_dim),
        ));
    }
    let n = b * steps;
    check_len("obs", &t.obs, n * dim)?;
    for (field, len) in [
        ("episode_starts", t.episode_starts.len()),
        ("actions", t.actions.len()),
        ("log_probs", t.log_probs.len()),
        ("values", t.values.len()),
        ("rewards", t.rewards.len()),
        ("terminated", t.terminated.len()),
        ("truncated", t.truncated.len()),
        ("truncation_values", t.truncation_values.len()),
    ] {
        if len != n {
            return Err(shape(field, format!("{len} values, the shape needs {n}")));
        }
    }
    check_len("last_values", &t.last_values, b)?;
    let state = t
        .initial_state
        .ok_or_else(|| shape("initial_state", "missing".into()))?;
    let hb = b * spec.lstm_hidden;
    for (field, v) in [
        ("initial_state.actor_h", &state.actor_h),
        ("initial_state.actor_c", &state.actor_c),
        ("initial_state.critic_h", &state.critic_h),
        ("initial_state.critic_c", &state.critic_c),
    ] {
        check_len(field, v, hb)?;
        check_finite(field, v)?;
    }
    for (field, v) in [
        ("obs", &t.obs),
        ("log_probs", &t.log_probs),
        ("values", &t.values),
        ("rewards", &t.rewards),
        ("truncation_values", &t.truncation_values),
        ("last_values", &t.last_values),
    ] {
        check_finite(field, v)?;
    }
    if let Some(i) = t.log_probs.iter().position(|p| *p > 0.0) {
        return Err(range(
            format!("log_probs[{i}]"),
            format!("{} is a log-probability above 0", t.log_probs[i]),
        ));
    }
    if let Some(i) = t
        .actions
        .iter()
        .position(|a| *a as usize >= spec.num_actions)
    {
        return Err(range(
            format!("actions[{i}]"),
            format!(
                "{}, the policy has {} actions",
                t.actions[i], spec.num_actions
            ),
        ));
    }
    let most_steps = n as u64 * u64::from(spec.max_steps.max(1));
    if t.env_steps < n as u64 || t.env_steps > most_steps {
        return Err(range(
            "env_steps".into(),
            format!("{}, expected {n} to {most_steps}", t.env_steps),
        ));
    }
    if t.episodes.len() > n {
        return Err(range(
            "episodes".into(),
            format!("{} episodes in {n} steps", t.episodes.len()),
        ));
    }
    for (i, e) in t.episodes.iter().enumerate() {
        if e.length == 0 || e.length > spec.max_steps {
            return Err(range(
                format!("episodes[{i}].length"),
                format!("{}, expected 1 to {}", e.length, spec.max_steps),
            ));
        }
        if !(0.0..=1.0).contains(&e.proximity_rate) {
            return Err(range(
                format!("episodes[{i}].proximity_rate"),
                format!("{}, expected 0 to 1", e.proximity_rate),
            ));
        }
    }
    let ids = ChunkIds {
        run_id: t.run_id,
        incarnation: t.incarnation,
    };
    let chunk = TrajectoryChunk {
        policy_version: PolicyVersion(t.policy_version),
        num_envs: b,
        n_steps: steps,
        obs_dim: dim,
        obs: t.obs,
        episode_starts: t.episode_starts,
        actions: t.actions,
        log_probs: t.log_probs,
        values: t.values,
        rewards: t.rewards,
        terminated: t.terminated,
        truncated: t.truncated,
        truncation_values: t.truncation_values,
        last_values: t.last_values,
        env_steps: t.env_steps,
        initial_state: [state.actor_h, state.actor_c, state.critic_h, state.critic_c],
        episodes: t
            .episodes
            .into_iter()
            .map(|e| EpisodeStats {
                success: e.success,
                length: e.length,
                proximity_rate: e.proximity_rate,
            })
            .collect(),
    };
    Ok((ids, chunk))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: ChunkSpec = ChunkSpec {
        obs_dim: 3,
        num_actions: 4,
        n_steps: 2,
        lstm_hidden: 2,
        max_envs: 8,
        max_steps: 10,
    };

    fn chunk() -> TrajectoryChunk {
        let n = 4; // T 2 × B 2
        TrajectoryChunk {
            policy_version: PolicyVersion(5),
            num_envs: 2,
            n_steps: 2,
            obs_dim: 3,
            obs: (0..n * 3).map(|x| x as f32).collect(),
            episode_starts: vec![true, true, false, true],
            actions: vec![0, 3, 2, 1],
            log_probs: vec![-0.1, -1.0, -2.0, -0.5],
            values: vec![0.5, 0.25, 0.0, 1.0],
            rewards: vec![0.0, 1.0, 0.0, -0.5],
            terminated: vec![false, true, false, false],
            truncated: vec![false, false, false, false],
            truncation_values: vec![0.0; n],
            last_values: vec![0.1, 0.2],
            env_steps: 4,
            initial_state: [vec![0.0; 4], vec![0.5; 4], vec![0.0; 4], vec![-0.5; 4]],
            episodes: vec![EpisodeStats {
                success: true,
                length: 1,
                proximity_rate: 1.0,
            }],
        }
    }

    const IDS: ChunkIds = ChunkIds {
        run_id: 77,
        incarnation: 9,
    };

    #[test]
    fn chunks_round_trip() {
        let c = chunk();
        let wire = trajectory_to_wire(&c, IDS, 0.5);
        assert_eq!(trajectory_from_wire(wire, &SPEC).unwrap(), (IDS, c));
    }

    #[test]
    fn collect_seconds_are_a_duration_or_nothing() {
        let mut wire = trajectory_to_wire(&chunk(), IDS, 0.5);
        assert_eq!(collect_seconds(&wire), Some(0.5));
        wire.collect_seconds = 0.0;
        assert_eq!(collect_seconds(&wire), Some(0.0));
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            wire.collect_seconds = bad;
            assert_eq!(collect_seconds(&wire), None, "{bad}");
        }
    }

    #[test]
    fn push_outcomes_round_trip() {
        for o in [
            PushOutcome {
                chunks_accepted: 3,
                chunks_stale: 1,
                wants_more: true,
                policy_version: PolicyVersion(12),
            },
            PushOutcome {
                chunks_accepted: 0,
                chunks_stale: 0,
                wants_more: false,
                policy_version: PolicyVersion(0),
            },
        ] {
            assert_eq!(push_reply_from_wire(push_reply_to_wire(&o)), o);
        }
    }

    fn refused(edit: impl FnOnce(&mut pb::Trajectory)) -> WireError {
        let mut wire = trajectory_to_wire(&chunk(), IDS, 0.5);
        edit(&mut wire);
        trajectory_from_wire(wire, &SPEC).unwrap_err()
    }

    #[test]
    fn every_malformed_field_is_named() {
        let e = refused(|t| t.obs.pop().map(drop).unwrap_or(()));
        assert_eq!(
            (e.field.as_str(), e.reason),
            ("Trajectory.obs", Rejection::Shape)
        );
        assert_eq!(e.code, WireCode::InvalidArgument);
        let e = refused(|t| t.rewards[2] = f32::NAN);
        assert_eq!(e.field, "Trajectory.rewards[2]");
        assert_eq!(e.reason, Rejection::NonFinite);
        let e = refused(|t| t.actions[1] = 4);
        assert_eq!(
            (e.field.as_str(), e.code),
            ("Trajectory.actions[1]", WireCode::OutOfRange)
        );
        let e = refused(|t| t.num_envs = 9);
        assert_eq!(e.field, "Trajectory.num_envs");
        let e = refused(|t| t.n_steps = 3);
        assert_eq!(e.field, "Trajectory.n_steps");
        let e = refused(|t| t.initial_state.as_mut().unwrap().critic_c.push(0.0));
        assert_eq!(e.field, "Trajectory.initial_state.critic_c");
        let e = refused(|t| t.initial_state = None);
        assert_eq!(e.field, "Trajectory.initial_state");
        let e = refused(|t| t.log_probs[0] = 0.5);
        assert_eq!(e.field, "Trajectory.log_probs[0]");
        let e = refused(|t| t.env_steps = 3);
        assert_eq!(e.field, "Trajectory.env_steps");
        let e = refused(|t| t.episodes[0].length = 11);
        assert_eq!(e.field, "Trajectory.episodes[0].length");
        let e = refused(|t| t.last_values.clear());
        assert_eq!(e.field, "Trajectory.last_values");
        let status: tonic::Status = refused(|t| t.terminated.push(true)).into();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(
            status.message().starts_with("Trajectory.terminated:"),
            "{}",
            status.message()
        );
    }
}
