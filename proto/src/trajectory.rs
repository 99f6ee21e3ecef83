//! Trajectory chunks between wire and domain: [`trajectory_to_wire`] on the
//! actor, [`trajectory_from_wire`] on the learner, which checks every shape,
//! number and range against the run's [`ChunkSpec`] and names the first
//! field that is wrong; and the reply to a push, a [`PushOutcome`].
//!
//! Observations (one-hot and 0/1 blocks, and `t / max_steps`) and
//! truncation values (0 but where truncated) travel as `SparseFloats`: a
//! bitset of the 1.0s and the few other values with their positions, every
//! f32 bit pattern kept (only the bits of +0.0 are left out: -0.0 is one of
//! the others); flags travel as bitsets. The learner receives exactly the
//! chunk the actor collected.

use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk};
use dialnav_common::env::seeds::SlotGroup;
use dialnav_common::env::sim::EpisodeStats;

use crate::slots::{slot_group_from_wire, slot_group_to_wire};
use crate::{MAX_MESSAGE_BYTES, Rejection, WireCode, WireError, pb};

/// What the learner's run expects of every chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkSpec {
    /// Width of one observation.
    pub obs_dim: usize,
    /// Actions the policy chooses among.
    pub num_actions: usize,
    /// Steps per environment in a chunk.
    pub n_steps: usize,
    /// The recurrent cell's width (the state is `[B, hidden]` per part).
    pub hidden: usize,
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
    /// Sync mode: the slot group the chunk is of (its `count` the chunk's
    /// `num_envs`).
    pub group: Option<SlotGroup>,
}

/// A chunk's initial recurrent state on the wire.
pub fn initial_state_to_wire(chunk: &TrajectoryChunk) -> pb::RecurrentState {
    let [actor_h, actor_c, critic_h, critic_c] = chunk.initial_state.clone();
    pb::RecurrentState {
        actor_h,
        actor_c,
        critic_h,
        critic_c,
    }
}

/// A chunk's finished episodes on the wire.
pub fn episodes_to_wire(chunk: &TrajectoryChunk) -> Vec<pb::Episode> {
    chunk
        .episodes
        .iter()
        .map(|e| pb::Episode {
            success: e.success,
            length: e.length,
            proximity_rate: e.proximity_rate,
        })
        .collect()
}

/// Finished episodes from the wire (their ranges are checked with the chunk).
pub fn episodes_from_wire(episodes: Vec<pb::Episode>) -> Vec<EpisodeStats> {
    episodes
        .into_iter()
        .map(|e| EpisodeStats {
            success: e.success,
            length: e.length,
            proximity_rate: e.proximity_rate,
        })
        .collect()
}

/// A chunk on the wire.
pub fn trajectory_to_wire(
    chunk: &TrajectoryChunk,
    ids: ChunkIds,
    collect_seconds: f64,
) -> pb::Trajectory {
    pb::Trajectory {
        run_id: ids.run_id,
        incarnation: ids.incarnation,
        policy_version: chunk.policy_version.0,
        num_envs: chunk.num_envs as u32,
        n_steps: chunk.n_steps as u32,
        obs_dim: chunk.obs_dim as u32,
        obs: Some(sparse_to_wire(&chunk.obs)),
        episode_starts: bits_to_wire(&chunk.episode_starts),
        actions: chunk.actions.clone(),
        log_probs: chunk.log_probs.clone(),
        values: chunk.values.clone(),
        rewards: chunk.rewards.clone(),
        terminated: bits_to_wire(&chunk.terminated),
        truncated: bits_to_wire(&chunk.truncated),
        truncation_values: Some(sparse_to_wire(&chunk.truncation_values)),
        last_values: chunk.last_values.clone(),
        env_steps: chunk.env_steps,
        initial_state: Some(initial_state_to_wire(chunk)),
        episodes: episodes_to_wire(chunk),
        collect_seconds,
        slots: ids.group.map(slot_group_to_wire),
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
/// `tests/tests/it/wire_fields.rs` finds wire messages read by hand.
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

const ONE: u32 = 0x3f80_0000;

/// Flags as a bitset: value i is bit i % 8 of byte i / 8.
fn bits_to_wire(flags: &[bool]) -> Vec<u8> {
    flags
        .chunks(8)
        .map(|byte| {
            byte.iter()
                .enumerate()
                .fold(0u8, |acc, (i, &f)| acc | (u8::from(f) << i))
        })
        .collect()
}

/// A bitset's length and unused bits against the `n` values it must hold.
fn check_bits(field: &str, bits: &[u8], n: usize) -> Result<(), WireError> {
    if bits.len() != n.div_ceil(8) {
        return Err(shape(
            field,
            format!(
                "{} bytes, a bitset of {n} values needs {}",
                bits.len(),
                n.div_ceil(8)
            ),
        ));
    }
    if !n.is_multiple_of(8) && bits[n / 8] >> (n % 8) != 0 {
        return Err(shape(
            field,
            format!("bits set past the {n} values of the shape"),
        ));
    }
    Ok(())
}

/// The `n` flags of a bitset.
fn bits_from_wire(field: &str, bits: &[u8], n: usize) -> Result<Vec<bool>, WireError> {
    check_bits(field, bits, n)?;
    Ok((0..n).map(|i| bits[i / 8] >> (i % 8) & 1 == 1).collect())
}

/// Of up to 8 values, the bits of the 1.0s and of the others (neither 1.0
/// nor +0.0), branch-free.
#[inline(always)]
fn classify(block: &[f32]) -> (u8, u8) {
    debug_assert!(block.len() <= 8);
    let (mut one, mut other) = (0u8, 0u8);
    for (k, v) in block.iter().enumerate() {
        let b = v.to_bits();
        one |= u8::from(b == ONE) << k;
        other |= u8::from(b != 0 && b != ONE) << k;
    }
    (one, other)
}

/// A float array as `SparseFloats`: the 1.0s as a bitset, the values that
/// are neither 1.0 nor +0.0 by position.
fn sparse_to_wire(values: &[f32]) -> pb::SparseFloats {
    let mut ones = Vec::with_capacity(values.len().div_ceil(8));
    let (mut gaps, mut others) = (Vec::new(), Vec::new());
    // The index after the previous other value.
    let mut next = 0usize;
    for (byte, block) in values.chunks(8).enumerate() {
        let (one, mut other) = match <&[f32; 8]>::try_from(block) {
            Ok(full) => classify(full),
            Err(_) => classify(block),
        };
        ones.push(one);
        // The rare others one by one.
        while other != 0 {
            let i = byte * 8 + other.trailing_zeros() as usize;
            // Below 2^32: a chunk of 2^32 floats could not go on the wire.
            gaps.push((i - next) as u32);
            others.push(values[i]);
            next = i + 1;
            other &= other - 1;
        }
    }
    pb::SparseFloats { ones, gaps, others }
}

/// The `n` values `SparseFloats` carries, once its bitset, counts and
/// positions fit (`field` names the array).
fn sparse_from_wire(field: &str, s: &pb::SparseFloats, n: usize) -> Result<Vec<f32>, WireError> {
    check_bits(&format!("{field}.ones"), &s.ones, n)?;
    if s.others.len() != s.gaps.len() {
        return Err(shape(
            &format!("{field}.others"),
            format!("{} values for {} gaps", s.others.len(), s.gaps.len()),
        ));
    }
    let mut out = vec![0.0f32; n];
    for (byte, &bits) in s.ones.iter().enumerate() {
        let mut bits = bits;
        while bits != 0 {
            out[byte * 8 + bits.trailing_zeros() as usize] = 1.0;
            bits &= bits - 1;
        }
    }
    let mut next = 0u64;
    for (j, (&gap, &v)) in s.gaps.iter().zip(&s.others).enumerate() {
        let i = next + u64::from(gap);
        if i >= n as u64 {
            return Err(shape(
                &format!("{field}.gaps[{j}]"),
                format!("position {i}, the shape has {n} values"),
            ));
        }
        let i = i as usize;
        if out[i].to_bits() == ONE {
            return Err(shape(
                &format!("{field}.gaps[{j}]"),
                format!("position {i} is also a one"),
            ));
        }
        out[i] = v;
        next = i as u64 + 1;
    }
    Ok(out)
}

/// Bytes a decoded chunk of `b` environments × `steps` steps of `dim`
/// inputs holds: observations, log-probabilities, values, rewards and
/// truncation values as f32, actions as u32, three flags, and the initial
/// recurrent state (4 × b × `hidden` f32).
pub fn decoded_chunk_bytes(b: usize, steps: usize, dim: usize, hidden: usize) -> usize {
    b.saturating_mul(steps)
        .saturating_mul((dim + 5) * 4 + 3)
        .saturating_add(b.saturating_mul(hidden).saturating_mul(16))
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
    // A compact frame decodes to up to 32 times its size: the decoded chunk
    // is bounded as the frame limit bounds the wire, before anything is
    // decoded, so one call's memory stays bounded.
    let decoded = decoded_chunk_bytes(b, steps, dim, spec.hidden);
    if decoded > MAX_MESSAGE_BYTES {
        return Err(WireError::new(
            WireCode::OutOfRange,
            Rejection::Oversized,
            "Trajectory.num_envs",
            format!(
                "{b} environments of {steps} steps decode to {decoded} bytes, more than the limit of {MAX_MESSAGE_BYTES}"
            ),
        ));
    }
    let n = b * steps;
    let missing = |field: &str| shape(field, "missing".into());
    let obs_wire = t.obs.ok_or_else(|| missing("obs"))?;
    let obs = sparse_from_wire("obs", &obs_wire, n * dim)?;
    let episode_starts = bits_from_wire("episode_starts", &t.episode_starts, n)?;
    let terminated = bits_from_wire("terminated", &t.terminated, n)?;
    let truncated = bits_from_wire("truncated", &t.truncated, n)?;
    let truncation_wire = t
        .truncation_values
        .ok_or_else(|| missing("truncation_values"))?;
    let truncation_values = sparse_from_wire("truncation_values", &truncation_wire, n)?;
    for (field, len) in [
        ("actions", t.actions.len()),
        ("log_probs", t.log_probs.len()),
        ("values", t.values.len()),
        ("rewards", t.rewards.len()),
    ] {
        if len != n {
            return Err(shape(field, format!("{len} values, the shape needs {n}")));
        }
    }
    check_len("last_values", &t.last_values, b)?;
    let state = t.initial_state.ok_or_else(|| missing("initial_state"))?;
    let hb = b * spec.hidden;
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
        ("obs.others", &obs_wire.others),
        ("log_probs", &t.log_probs),
        ("values", &t.values),
        ("rewards", &t.rewards),
        ("truncation_values.others", &truncation_wire.others),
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
    let group = match &t.slots {
        None => None,
        Some(g) => {
            let g = slot_group_from_wire(g, "Trajectory.slots")?;
            if g.count != b {
                return Err(shape(
                    "slots.num_envs",
                    format!("{}, the chunk has {b} environments", g.count),
                ));
            }
            Some(g)
        }
    };
    let ids = ChunkIds {
        run_id: t.run_id,
        incarnation: t.incarnation,
        group,
    };
    let chunk = TrajectoryChunk {
        policy_version: PolicyVersion(t.policy_version),
        num_envs: b,
        n_steps: steps,
        obs_dim: dim,
        obs,
        episode_starts,
        actions: t.actions,
        log_probs: t.log_probs,
        values: t.values,
        rewards: t.rewards,
        terminated,
        truncated,
        truncation_values,
        last_values: t.last_values,
        env_steps: t.env_steps,
        initial_state: [state.actor_h, state.actor_c, state.critic_h, state.critic_c],
        episodes: episodes_from_wire(t.episodes),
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
        hidden: 2,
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
            // Zeros, ones, -0.0 and other values.
            obs: (0..n * 3)
                .map(|x| match x {
                    5 => -0.0,
                    9 => 1.0,
                    x => x as f32,
                })
                .collect(),
            episode_starts: vec![true, true, false, true],
            actions: vec![0, 3, 2, 1],
            log_probs: vec![-0.1, -1.0, -2.0, -0.5],
            values: vec![0.5, 0.25, 0.0, 1.0],
            rewards: vec![0.0, 1.0, 0.0, -0.5],
            terminated: vec![false, true, false, false],
            truncated: vec![false, false, true, true],
            truncation_values: vec![0.0, 0.0, -0.0, 0.75],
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
        group: None,
    };

    #[test]
    fn a_chunk_that_would_decode_past_the_limit_is_refused_before_decoding() {
        let big = ChunkSpec {
            obs_dim: 79,
            n_steps: 128,
            hidden: 256,
            max_envs: 4096,
            ..SPEC
        };
        // The paper's chunk is far below the limit …
        assert!(decoded_chunk_bytes(32, 128, 79, 256) < MAX_MESSAGE_BYTES / 20);
        // … 4096 environments are not, whatever the frame's own size.
        let t = pb::Trajectory {
            num_envs: 4096,
            n_steps: 128,
            obs_dim: 79,
            ..Default::default()
        };
        let e = trajectory_from_wire(t, &big).unwrap_err();
        assert_eq!(
            (e.code, e.reason),
            (WireCode::OutOfRange, Rejection::Oversized)
        );
        assert_eq!(e.field, "Trajectory.num_envs");
    }

    #[test]
    fn chunks_round_trip() {
        let c = chunk();
        let wire = trajectory_to_wire(&c, IDS, 0.5);
        assert_eq!(trajectory_from_wire(wire, &SPEC).unwrap(), (IDS, c.clone()));
        // Sync mode's chunks name their slot group, of the chunk's width.
        let slotted = ChunkIds {
            group: Some(SlotGroup {
                first: 6,
                count: 2,
                generation: 3,
            }),
            ..IDS
        };
        let wire = trajectory_to_wire(&c, slotted, 0.5);
        assert_eq!(
            trajectory_from_wire(wire.clone(), &SPEC).unwrap(),
            (slotted, c)
        );
        let mut wide = wire;
        wide.slots.as_mut().unwrap().num_envs = 3;
        let e = trajectory_from_wire(wide, &SPEC).unwrap_err();
        assert_eq!(e.field, "Trajectory.slots.num_envs");
        assert_eq!(e.reason, Rejection::Shape);
    }

    /// Bits, not values: `-0.0 == 0.0` and NaN != NaN would hide a change.
    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn sparse_floats_keep_every_bit_pattern() {
        let mut values = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            f32::MIN_POSITIVE / 2.0,
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7fc0_1234),
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            1.0 + f32::EPSILON,
            0.5,
        ];
        // Every 2^32 / 65536-th bit pattern, and a long run of zeros and ones.
        values.extend((0..65536u32).map(|i| f32::from_bits(i.wrapping_mul(65537) ^ 0x5a5a)));
        values.extend((0..1000).map(|i| if i % 7 == 0 { 1.0 } else { 0.0 }));
        for len in [0, 1, 7, 8, 9, 13, values.len()] {
            let v = &values[..len];
            let wire = sparse_to_wire(v);
            assert_eq!(wire.ones.len(), len.div_ceil(8));
            let back = sparse_from_wire("x", &wire, len).unwrap();
            assert_eq!(bits(&back), bits(v), "{len} values");
        }
        let wire = sparse_to_wire(&[0.0, -0.0, 1.0]);
        assert_eq!(
            (wire.ones, wire.gaps, bits(&wire.others)),
            (vec![4], vec![1], vec![0x8000_0000])
        );
    }

    #[test]
    fn bitsets_round_trip() {
        for n in [0usize, 1, 7, 8, 9, 64, 100] {
            let flags: Vec<bool> = (0..n).map(|i| i % 3 == 0 || i % 5 == 1).collect();
            let wire = bits_to_wire(&flags);
            assert_eq!(wire.len(), n.div_ceil(8));
            assert_eq!(bits_from_wire("x", &wire, n).unwrap(), flags);
        }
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
        let e = refused(|t| t.obs.as_mut().unwrap().ones.pop().map(drop).unwrap_or(()));
        assert_eq!(
            (e.field.as_str(), e.reason),
            ("Trajectory.obs.ones", Rejection::Shape)
        );
        assert_eq!(e.code, WireCode::InvalidArgument);
        let e = refused(|t| t.obs = None);
        assert_eq!(e.field, "Trajectory.obs");
        // 12 values: the last byte's top 4 bits are not values.
        let e = refused(|t| t.obs.as_mut().unwrap().ones[1] |= 0x10);
        assert_eq!(
            (e.field.as_str(), e.reason),
            ("Trajectory.obs.ones", Rejection::Shape)
        );
        let e = refused(|t| t.obs.as_mut().unwrap().others.pop().map(drop).unwrap_or(()));
        assert_eq!(
            (e.field.as_str(), e.reason),
            ("Trajectory.obs.others", Rejection::Shape)
        );
        let e = refused(|t| t.obs.as_mut().unwrap().gaps[0] = 12);
        assert_eq!(e.field, "Trajectory.obs.gaps[0]");
        let e = refused(|t| *t.obs.as_mut().unwrap().gaps.last_mut().unwrap() = u32::MAX);
        assert_eq!(e.field, "Trajectory.obs.gaps[8]");
        // obs[1] is 1.0: a position there is ambiguous.
        let e = refused(|t| t.obs.as_mut().unwrap().gaps[0] = 1);
        assert_eq!(e.field, "Trajectory.obs.gaps[0]");
        assert!(e.message.contains("also a one"), "{e}");
        let e = refused(|t| t.obs.as_mut().unwrap().others[3] = f32::INFINITY);
        assert_eq!(
            (e.field.as_str(), e.reason),
            ("Trajectory.obs.others[3]", Rejection::NonFinite)
        );
        let e = refused(|t| t.truncation_values.as_mut().unwrap().gaps.push(0));
        assert_eq!(e.field, "Trajectory.truncation_values.others");
        let e = refused(|t| t.truncation_values = None);
        assert_eq!(e.field, "Trajectory.truncation_values");
        let e = refused(|t| t.episode_starts.clear());
        assert_eq!(
            (e.field.as_str(), e.reason),
            ("Trajectory.episode_starts", Rejection::Shape)
        );
        let e = refused(|t| t.truncated[0] = 0x10);
        assert_eq!(e.field, "Trajectory.truncated");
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
        let status: tonic::Status = refused(|t| t.terminated.push(0)).into();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(
            status.message().starts_with("Trajectory.terminated:"),
            "{}",
            status.message()
        );
    }
}
