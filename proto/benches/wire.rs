//! A trajectory chunk of the paper's size (32 environments × 128 steps of
//! the untrained joint policy, the worker's second chunk, so its recurrent
//! state is not all zeros) on the wire, per chunk: bytes and encode + decode
//! time of (a) version 1's message (plain float and bool arrays), (b) that
//! compressed as tonic 0.14 compresses a frame (zstd at
//! `zstd::DEFAULT_COMPRESSION_LEVEL`, gzip at level 6), (c) version 2's
//! message (observations and truncation values as `SparseFloats`, flags as
//! bitsets), (d) that compressed likewise.
//!
//! Encode is `trajectory_to_wire` + `encode_to_vec` (+ compression) on the
//! actor; decode is (decompression +) `decode` + `trajectory_from_wire` with
//! every check on the learner; both one after the other, the round trip.
//! Version 1's conversion is a copy of the old one, checks included. Sizes
//! (printed once, to stderr) are the message bytes, without gRPC's 5-byte
//! frame header and HTTP/2's framing.
//!
//! `cargo bench -p dialnav-proto --bench wire`

use std::hint::black_box;
use std::io::Read;
use std::sync::Arc;

use criterion::{Criterion, criterion_group, criterion_main};
use dialnav_common::agent::policy::{ActorCritic, PolicyConfig};
use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker, TrajectoryChunk};
use dialnav_common::env::input::{InputKind, RunShape};
use dialnav_common::env::sim::Sim;
use dialnav_proto::pb;
use dialnav_proto::trajectory::{
    ChunkIds, ChunkSpec, episodes_from_wire, episodes_to_wire, initial_state_to_wire,
    trajectory_from_wire, trajectory_to_wire,
};
use prost::Message;

/// Version 1's `Trajectory`, field for field (the messages it nests did not
/// change).
#[derive(Clone, PartialEq, Message)]
struct TrajectoryV1 {
    #[prost(uint64, tag = "1")]
    run_id: u64,
    #[prost(uint64, tag = "2")]
    incarnation: u64,
    #[prost(uint64, tag = "3")]
    policy_version: u64,
    #[prost(uint32, tag = "4")]
    num_envs: u32,
    #[prost(uint32, tag = "5")]
    n_steps: u32,
    #[prost(uint32, tag = "6")]
    obs_dim: u32,
    #[prost(float, repeated, tag = "7")]
    obs: Vec<f32>,
    #[prost(bool, repeated, tag = "8")]
    episode_starts: Vec<bool>,
    #[prost(uint32, repeated, tag = "9")]
    actions: Vec<u32>,
    #[prost(float, repeated, tag = "10")]
    log_probs: Vec<f32>,
    #[prost(float, repeated, tag = "11")]
    values: Vec<f32>,
    #[prost(float, repeated, tag = "12")]
    rewards: Vec<f32>,
    #[prost(bool, repeated, tag = "13")]
    terminated: Vec<bool>,
    #[prost(bool, repeated, tag = "14")]
    truncated: Vec<bool>,
    #[prost(float, repeated, tag = "15")]
    truncation_values: Vec<f32>,
    #[prost(float, repeated, tag = "16")]
    last_values: Vec<f32>,
    #[prost(uint64, tag = "17")]
    env_steps: u64,
    #[prost(message, optional, tag = "18")]
    initial_state: Option<pb::RecurrentState>,
    #[prost(message, repeated, tag = "19")]
    episodes: Vec<pb::Episode>,
    #[prost(double, tag = "20")]
    collect_seconds: f64,
}

/// Version 1's `trajectory_to_wire`.
fn v1_to_wire(chunk: &TrajectoryChunk, ids: ChunkIds) -> TrajectoryV1 {
    TrajectoryV1 {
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
        initial_state: Some(initial_state_to_wire(chunk)),
        episodes: episodes_to_wire(chunk),
        collect_seconds: 0.0,
    }
}

/// Version 1's `trajectory_from_wire`: the same checks (shapes, finite
/// numbers, ranges), panicking instead of naming the field.
fn v1_from_wire(t: TrajectoryV1, spec: &ChunkSpec) -> TrajectoryChunk {
    let (b, steps, dim) = (t.num_envs as usize, t.n_steps as usize, t.obs_dim as usize);
    assert!(b > 0 && b <= spec.max_envs && steps == spec.n_steps && dim == spec.obs_dim);
    let n = b * steps;
    assert_eq!(t.obs.len(), n * dim);
    for len in [
        t.episode_starts.len(),
        t.actions.len(),
        t.log_probs.len(),
        t.values.len(),
        t.rewards.len(),
        t.terminated.len(),
        t.truncated.len(),
        t.truncation_values.len(),
    ] {
        assert_eq!(len, n);
    }
    assert_eq!(t.last_values.len(), b);
    let state = t.initial_state.expect("initial_state");
    for v in [
        &state.actor_h,
        &state.actor_c,
        &state.critic_h,
        &state.critic_c,
    ] {
        assert_eq!(v.len(), b * spec.hidden);
        assert!(v.iter().all(|x| x.is_finite()));
    }
    for v in [
        &t.obs,
        &t.log_probs,
        &t.values,
        &t.rewards,
        &t.truncation_values,
        &t.last_values,
    ] {
        assert!(v.iter().all(|x| x.is_finite()));
    }
    assert!(t.log_probs.iter().all(|p| *p <= 0.0));
    assert!(t.actions.iter().all(|a| (*a as usize) < spec.num_actions));
    let most_steps = n as u64 * u64::from(spec.max_steps.max(1));
    assert!(t.env_steps >= n as u64 && t.env_steps <= most_steps);
    assert!(t.episodes.len() <= n);
    for e in &t.episodes {
        assert!(e.length > 0 && e.length <= spec.max_steps);
        assert!((0.0..=1.0).contains(&e.proximity_rate));
    }
    TrajectoryChunk {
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
        episodes: episodes_from_wire(t.episodes),
    }
}

/// How a message's bytes travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Compression {
    None,
    /// As tonic 0.14's `zstd` feature: a stream encoder at zstd's default
    /// level.
    Zstd,
    /// As tonic 0.14's `gzip` feature: flate2 at level 6.
    Gzip,
}

impl Compression {
    fn name(self) -> &'static str {
        match self {
            Compression::None => "",
            Compression::Zstd => " + zstd",
            Compression::Gzip => " + gzip",
        }
    }

    fn compress(self, bytes: Vec<u8>) -> Vec<u8> {
        let mut out = Vec::new();
        match self {
            Compression::None => return bytes,
            Compression::Zstd => {
                let mut e =
                    zstd::stream::read::Encoder::new(&bytes[..], zstd::DEFAULT_COMPRESSION_LEVEL)
                        .unwrap();
                std::io::copy(&mut e, &mut out).unwrap();
            }
            Compression::Gzip => {
                let mut e = flate2::read::GzEncoder::new(&bytes[..], flate2::Compression::new(6));
                e.read_to_end(&mut out).unwrap();
            }
        }
        out
    }

    fn decompress(self, bytes: Vec<u8>) -> Vec<u8> {
        let mut out = Vec::new();
        match self {
            Compression::None => return bytes,
            Compression::Zstd => {
                let mut d = zstd::stream::read::Decoder::new(&bytes[..]).unwrap();
                std::io::copy(&mut d, &mut out).unwrap();
            }
            Compression::Gzip => {
                flate2::read::GzDecoder::new(&bytes[..])
                    .read_to_end(&mut out)
                    .unwrap();
            }
        }
        out
    }
}

/// One way of putting a chunk on the wire.
#[derive(Debug, Clone, Copy)]
struct Variant {
    compact: bool,
    compression: Compression,
}

impl Variant {
    fn name(self) -> String {
        let message = if self.compact {
            "v2 compact"
        } else {
            "v1 plain"
        };
        format!("{message}{}", self.compression.name())
    }

    fn encode(self, chunk: &TrajectoryChunk) -> Vec<u8> {
        let bytes = if self.compact {
            trajectory_to_wire(chunk, IDS, 0.0).encode_to_vec()
        } else {
            v1_to_wire(chunk, IDS).encode_to_vec()
        };
        self.compression.compress(bytes)
    }

    fn decode(self, bytes: Vec<u8>, spec: &ChunkSpec) -> TrajectoryChunk {
        let bytes = self.compression.decompress(bytes);
        if self.compact {
            let t = pb::Trajectory::decode(&bytes[..]).unwrap();
            trajectory_from_wire(t, spec).unwrap().1
        } else {
            v1_from_wire(TrajectoryV1::decode(&bytes[..]).unwrap(), spec)
        }
    }
}

const IDS: ChunkIds = ChunkIds {
    run_id: 1,
    incarnation: 2,
    group: None,
};

const VARIANTS: [Variant; 6] = [
    Variant {
        compact: false,
        compression: Compression::None,
    },
    Variant {
        compact: false,
        compression: Compression::Zstd,
    },
    Variant {
        compact: false,
        compression: Compression::Gzip,
    },
    Variant {
        compact: true,
        compression: Compression::None,
    },
    Variant {
        compact: true,
        compression: Compression::Zstd,
    },
    Variant {
        compact: true,
        compression: Compression::Gzip,
    },
];

/// The worker's first and second chunks (the first starts from the zero
/// state) and the spec a learner of the run checks them against.
fn chunks() -> (TrajectoryChunk, TrajectoryChunk, ChunkSpec) {
    let sim = Arc::new(Sim::paper());
    let shape = RunShape::new(InputKind::Joint, &sim);
    let policy = PolicyConfig::default();
    let (num_envs, n_steps) = (32, 128);
    // The learner's untrained model (`Learner::new` seeds it alike).
    let model = ActorCritic::new_seeded(
        &policy,
        shape.input_dim,
        shape.num_actions,
        tch::Device::Cpu,
        0,
    );
    let max_steps = sim.config().max_steps;
    let mut worker = RolloutWorker::new(sim, InputKind::Joint, &policy, num_envs, n_steps, 0);
    worker
        .set_weights(PolicyVersion(0), &model.to_flat())
        .unwrap();
    let first = tch::no_grad(|| worker.collect());
    let second = tch::no_grad(|| worker.collect());
    let spec = ChunkSpec {
        obs_dim: shape.input_dim,
        num_actions: shape.num_actions,
        n_steps,
        hidden: policy.hidden as usize,
        max_envs: num_envs,
        max_steps,
    };
    (first, second, spec)
}

/// Bits, not values: the learner must get every f32 exactly.
fn same_bits(a: &TrajectoryChunk, b: &TrajectoryChunk) -> bool {
    let bits = |c: &TrajectoryChunk| {
        let mut all: Vec<u32> = Vec::new();
        for v in [
            &c.obs,
            &c.log_probs,
            &c.values,
            &c.rewards,
            &c.truncation_values,
            &c.last_values,
        ]
        .into_iter()
        .chain(&c.initial_state)
        {
            all.extend(v.iter().map(|x| x.to_bits()));
        }
        all
    };
    a == b && bits(a) == bits(b)
}

/// Bytes per environment step of each variant, and of version 2's parts.
fn print_sizes(first: &TrajectoryChunk, second: &TrajectoryChunk) {
    let per_step = |bytes: usize, c: &TrajectoryChunk| bytes as f64 / c.env_steps as f64;
    eprintln!(
        "chunk: {} envs x {} steps, obs_dim {}, {} env steps, {} episodes ended",
        second.num_envs,
        second.n_steps,
        second.obs_dim,
        second.env_steps,
        second.episodes.len()
    );
    eprintln!(
        "{:<20} {:>12} {:>12} {:>16}",
        "variant", "chunk bytes", "bytes/step", "1st chunk b/step"
    );
    for v in VARIANTS {
        let (a, b) = (v.encode(first).len(), v.encode(second).len());
        eprintln!(
            "{:<20} {:>12} {:>12.1} {:>16.1}",
            v.name(),
            b,
            per_step(b, second),
            per_step(a, first)
        );
    }
    let t = trajectory_to_wire(second, IDS, 0.0);
    let part = |m: &dyn Fn(&mut pb::Trajectory)| {
        let mut only = pb::Trajectory::default();
        m(&mut only);
        per_step(only.encoded_len(), second)
    };
    eprintln!(
        "v2 compact per step: obs {:.1} (ones {:.1}, others {} values), initial_state {:.1}, \
         log_probs + values + rewards {:.1}, actions {:.1}, flags {:.2}, truncation_values {:.2}, \
         episodes {:.2}",
        part(&|m| m.obs = t.obs.clone()),
        per_step(t.obs.as_ref().unwrap().ones.len(), second),
        t.obs.as_ref().unwrap().others.len(),
        part(&|m| m.initial_state = t.initial_state.clone()),
        part(&|m| {
            m.log_probs = t.log_probs.clone();
            m.values = t.values.clone();
            m.rewards = t.rewards.clone();
        }),
        part(&|m| m.actions = t.actions.clone()),
        part(&|m| {
            m.episode_starts = t.episode_starts.clone();
            m.terminated = t.terminated.clone();
            m.truncated = t.truncated.clone();
        }),
        part(&|m| m.truncation_values = t.truncation_values.clone()),
        part(&|m| m.episodes = t.episodes.clone()),
    );
}

fn wire(c: &mut Criterion) {
    tch::set_num_threads(1);
    let (first, chunk, spec) = chunks();
    for v in VARIANTS {
        for ch in [&first, &chunk] {
            assert!(
                same_bits(&v.decode(v.encode(ch), &spec), ch),
                "{} round trip",
                v.name()
            );
        }
    }
    print_sizes(&first, &chunk);
    let mut group = c.benchmark_group("wire_chunk_32x128");
    for v in VARIANTS {
        group.bench_function(format!("{} encode", v.name()), |b| {
            b.iter(|| v.encode(black_box(&chunk)))
        });
        let bytes = v.encode(&chunk);
        group.bench_function(format!("{} decode", v.name()), |b| {
            b.iter_batched(
                || bytes.clone(),
                |bytes| v.decode(bytes, &spec),
                criterion::BatchSize::LargeInput,
            )
        });
        group.bench_function(format!("{} encode + decode", v.name()), |b| {
            b.iter(|| v.decode(v.encode(black_box(&chunk)), &spec))
        });
    }
    group.finish();
}

criterion_group!(benches, wire);
criterion_main!(benches);
