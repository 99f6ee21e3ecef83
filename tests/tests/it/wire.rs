//! The learner's gRPC service in-process, on port 0: handshake mismatches,
//! missing and wrong tokens, malformed, unknown and oversized chunks each
//! get their status and a message naming the field; what was accepted
//! before a refused chunk still trains, and the learner stays healthy; a
//! compressed frame (a small zstd frame that inflates far past the decoding
//! limit) is refused without being inflated.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use dialnav_common::agent::rollout::{PolicyVersion, RolloutWorker, StalenessPolicy};
use dialnav_common::env::domain::Domain;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::seeds::SlotGroup;
use dialnav_common::env::sim::Sim;
use dialnav_learner::net::Listeners;
use dialnav_learner::run::engine::RunOptions;
use dialnav_learner::serve::options::ServeOptions;
use dialnav_learner::serve::serve;
use dialnav_learner::train::config::RunConfig;
use dialnav_proto::PROTO_VERSION;
use dialnav_proto::auth::{AttachBearer, BearerToken, attach_bearer};
use dialnav_proto::convert::{env_config_from_wire, method_to_wire, policy_config_from_wire};
use dialnav_proto::join::grant_from_wire;
use dialnav_proto::pb::{self, learner_client::LearnerClient};
use dialnav_proto::trajectory::{ChunkIds, trajectory_to_wire};
use dialnav_proto::weights::{WeightsAssembler, WeightsEvent};
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

use crate::support::certs;

type Client = LearnerClient<InterceptedService<Channel, AttachBearer>>;

/// One test at a time: the compression test reads the process's resident
/// memory, which a learner training beside it would move.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn data(name: &str) -> String {
    std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../learner/tests/data")
            .join(name),
    )
    .unwrap()
}

struct Running {
    url: String,
    metrics: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<
        Result<dialnav_learner::run::run_dir::Summary, dialnav_learner::run::error::LearnerError>,
    >,
}

impl Running {
    /// Asks the learner to stop and waits (at most 30 s) for it.
    async fn stop_and_wait(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let _ = tokio::time::timeout(Duration::from_secs(30), self.task).await;
    }
}

async fn start(token: Option<&str>, max_message_bytes: usize) -> Running {
    let options = ServeOptions {
        token: token.map(|t| BearerToken::new(t).unwrap()),
        min_actors: 0,
        max_message_bytes,
        ..ServeOptions::default()
    };
    start_with(options, &max_message_bytes.to_string()).await
}

async fn start_with(options: ServeOptions, tag: &str) -> Running {
    let mut config: RunConfig = toml::from_str(&data("easy.toml")).unwrap();
    config.train.total_steps = 100_000_000;
    let dir = std::env::temp_dir().join(format!("dialnav-wire-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let metrics = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let metrics_addr = metrics.local_addr().unwrap().to_string();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let opts = RunOptions {
        run_dir: dir,
        resume: None,
        overwrite: false,
        domain_toml: data("two_rooms.toml"),
        device: tch::Device::Cpu,
        init_from: None,
    };
    let task = tokio::spawn(serve(
        Listeners {
            grpc: listener,
            metrics: Some(metrics),
        },
        config,
        opts,
        options,
        async move {
            let _ = stopped.await;
        },
    ));
    Running {
        url,
        metrics: metrics_addr,
        stop: Some(stop),
        task,
    }
}

/// The learner's `/metrics` page, as text.
async fn scrape_text(addr: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).await.unwrap();
    text
}

/// One value of the learner's `/metrics` (the line `name value`).
async fn metric(addr: &str, name: &str) -> f64 {
    scrape_text(addr)
        .await
        .lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("no {name} in /metrics"))
}

async fn connect(url: &str) -> Channel {
    Channel::from_shared(url.to_owned())
        .unwrap()
        .connect()
        .await
        .unwrap()
}

async fn client(url: &str, token: Option<&str>) -> Client {
    LearnerClient::with_interceptor(
        connect(url).await,
        attach_bearer(token.map(|t| BearerToken::new(t).unwrap())),
    )
    .max_encoding_message_size(256 * 1024 * 1024)
}

fn join_request(run_id: u64) -> pb::JoinRequest {
    pb::JoinRequest {
        actor_id: "test".into(),
        run_id,
        proto_version: PROTO_VERSION,
        methods: vec![method_to_wire(InputKind::Joint) as i32],
        num_envs: 0,
        seed: Some(1),
        input_dim: 0,
        num_actions: 0,
    }
}

/// The weights stream of a joined run, open (in sync mode the actor holds
/// its env slots while it is), and its reader.
struct Following {
    stream: tonic::Streaming<pb::WeightsUpdate>,
    asm: WeightsAssembler,
}

/// A valid chunk for the run `r` describes (sync mode: of its first slot
/// group), acted by version 0's weights, and the open weights stream.
async fn valid_chunk(
    c: &mut Client,
    r: &pb::JoinResponse,
    run_id: u64,
) -> (pb::Trajectory, Following) {
    let grant = grant_from_wire(r.clone()).unwrap();
    let stream = c
        .weights(pb::WeightsRequest { run_id })
        .await
        .unwrap()
        .into_inner();
    let mut following = Following {
        stream,
        asm: WeightsAssembler::new(r.incarnation, grant.slots.as_ref().map(|s| s.env_slots)),
    };
    let (version, weights) = loop {
        let update = following.stream.message().await.unwrap().expect("weights");
        if let WeightsEvent::Version(v, w) = following.asm.push_update(update).unwrap() {
            break (v, w);
        }
    };
    assert_eq!(version, PolicyVersion(0));
    let domain = Domain::from_toml_str(&r.domain_toml, "join").unwrap();
    let sim = Sim::new(
        Arc::new(domain),
        env_config_from_wire(r.env.as_ref().unwrap()),
        "join",
    )
    .unwrap();
    let policy = policy_config_from_wire(r.policy.as_ref().unwrap()).unwrap();
    let group = grant.slots.as_ref().map(|s| s.held[0].group);
    let mut w = RolloutWorker::for_slots(
        Arc::new(sim),
        InputKind::Joint,
        &policy,
        group.unwrap_or(SlotGroup::first_run(r.num_envs as usize)),
        r.n_steps as usize,
        r.seed,
    );
    w.set_weights(version, &weights).unwrap();
    let chunk = w.collect();
    let wire = trajectory_to_wire(
        &chunk,
        ChunkIds {
            run_id,
            incarnation: r.incarnation,
            group,
        },
        0.1,
    );
    (wire, following)
}

async fn push(c: &mut Client, chunks: Vec<pb::Trajectory>) -> Result<pb::PushReply, tonic::Status> {
    c.push_trajectories(tokio_stream::iter(chunks))
        .await
        .map(|r| r.into_inner())
}

/// Field 1 of `Trajectory` is a varint; a string there does not decode.
#[derive(Clone, PartialEq, prost::Message)]
struct NotATrajectory {
    #[prost(string, tag = "1")]
    run_id: String,
}

/// Pushes a frame that is valid protobuf but not a `Trajectory`.
async fn push_undecodable(url: &str, token: &str) -> Result<pb::PushReply, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(connect(url).await);
    grpc.ready().await.unwrap();
    let mut request = tonic::Request::new(tokio_stream::once(NotATrajectory {
        run_id: "not a number".into(),
    }));
    request
        .metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(
        "/dialnav.v1.Learner/PushTrajectories",
    );
    let codec = tonic_prost::ProstCodec::<NotATrajectory, pb::PushReply>::default();
    grpc.client_streaming(request, path, codec)
        .await
        .map(|r| r.into_inner())
}

async fn healthy(url: &str) -> bool {
    let r = HealthClient::new(connect(url).await)
        .check(HealthCheckRequest {
            service: "dialnav.v1.Learner".into(),
        })
        .await
        .unwrap()
        .into_inner();
    r.status == ServingStatus::Serving as i32
}

fn expect(result: Result<impl std::fmt::Debug, tonic::Status>, code: Code, needle: &str) {
    let status = result.expect_err("refused");
    assert_eq!(status.code(), code, "{}", status.message());
    assert!(
        status.message().contains(needle),
        "{:?} does not name {needle}",
        status.message()
    );
}

/// The learner's refusal and acceptance counters: every
/// `rejected_chunks_total{reason=…}` and `accepted_chunks_total`.
async fn chunk_counts(addr: &str) -> std::collections::BTreeMap<String, f64> {
    scrape_text(addr)
        .await
        .lines()
        .filter(|l| {
            l.starts_with("dialnav_learner_rejected_chunks_total{")
                || l.starts_with("dialnav_learner_accepted_chunks_total ")
        })
        .filter_map(|l| {
            let (k, v) = l.rsplit_once(' ')?;
            Some((k.to_owned(), v.parse().ok()?))
        })
        .collect()
}

/// The counters that moved between two readings, by how much.
fn moved(
    before: &std::collections::BTreeMap<String, f64>,
    after: &std::collections::BTreeMap<String, f64>,
) -> Vec<(String, f64)> {
    after
        .iter()
        .filter_map(|(k, v)| {
            let d = v - before.get(k).copied().unwrap_or(0.0);
            (d != 0.0).then(|| (k.clone(), d))
        })
        .collect()
}

/// `call` is refused with `code`, its message naming `needle`, and counted
/// once under `reason` — nothing else moves (nothing accepted).
async fn refused_and_counted<T: std::fmt::Debug>(
    metrics: &str,
    call: impl Future<Output = Result<T, tonic::Status>>,
    code: Code,
    needle: &str,
    reason: &str,
) {
    let before = chunk_counts(metrics).await;
    expect(call.await, code, needle);
    assert_eq!(
        moved(&before, &chunk_counts(metrics).await),
        vec![(
            format!("dialnav_learner_rejected_chunks_total{{reason=\"{reason}\"}}"),
            1.0
        )],
        "{needle}: counted once under {reason}, nothing accepted"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_handshakes_and_bad_chunks_get_their_status_and_nothing_accepted_is_lost() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let mut running = start(Some("s3cret"), 4 * 1024 * 1024).await;
    let url = running.url.clone();

    for token in [None, Some("wrong")] {
        let mut c = client(&url, token).await;
        expect(
            c.join(join_request(1)).await,
            Code::Unauthenticated,
            "token",
        );
    }
    let mut c = client(&url, Some("s3cret")).await;
    let mut bad = join_request(2);
    bad.proto_version = PROTO_VERSION + 1;
    expect(c.join(bad).await, Code::FailedPrecondition, "proto_version");
    let mut bad = join_request(2);
    bad.input_dim = 3;
    expect(c.join(bad).await, Code::FailedPrecondition, "input_dim");
    let mut bad = join_request(2);
    bad.methods = vec![method_to_wire(InputKind::DpP) as i32];
    expect(c.join(bad).await, Code::FailedPrecondition, "methods");
    expect(
        c.weights(pb::WeightsRequest { run_id: 12345 }).await,
        Code::InvalidArgument,
        "run_id",
    );

    let run_id = 77;
    let r = c.join(join_request(run_id)).await.unwrap().into_inner();
    assert_eq!((r.num_envs, r.n_steps), (16, 32));
    let (good, mut following) = valid_chunk(&mut c, &r, run_id).await;
    let m = &running.metrics.clone();

    let mut wrong = good.clone();
    wrong.obs.as_mut().unwrap().ones.pop();
    refused_and_counted(
        m,
        push(&mut c, vec![wrong]),
        Code::InvalidArgument,
        "Trajectory.obs.ones",
        "shape",
    )
    .await;
    let mut wrong = good.clone();
    wrong.episode_starts.pop();
    refused_and_counted(
        m,
        push(&mut c, vec![wrong]),
        Code::InvalidArgument,
        "Trajectory.episode_starts",
        "shape",
    )
    .await;
    let mut wrong = good.clone();
    wrong.obs.as_mut().unwrap().gaps.push(0);
    refused_and_counted(
        m,
        push(&mut c, vec![wrong]),
        Code::InvalidArgument,
        "Trajectory.obs.others",
        "shape",
    )
    .await;
    let mut wrong = good.clone();
    let past = wrong.obs.as_ref().unwrap().ones.len() as u32 * 8;
    wrong.obs.as_mut().unwrap().gaps[0] = past;
    refused_and_counted(
        m,
        push(&mut c, vec![wrong]),
        Code::InvalidArgument,
        "Trajectory.obs.gaps[0]",
        "shape",
    )
    .await;
    let mut nan = good.clone();
    nan.obs.as_mut().unwrap().others[0] = f32::NAN;
    refused_and_counted(
        m,
        push(&mut c, vec![nan]),
        Code::InvalidArgument,
        "Trajectory.obs.others[0]",
        "non_finite",
    )
    .await;
    let mut nan = good.clone();
    nan.values[5] = f32::NAN;
    refused_and_counted(
        m,
        push(&mut c, vec![nan]),
        Code::InvalidArgument,
        "Trajectory.values[5]",
        "non_finite",
    )
    .await;
    let mut action = good.clone();
    action.actions[0] = r.num_actions;
    refused_and_counted(
        m,
        push(&mut c, vec![action]),
        Code::OutOfRange,
        "Trajectory.actions[0]",
        "out_of_range",
    )
    .await;
    let mut stranger = good.clone();
    stranger.run_id = 999;
    refused_and_counted(
        m,
        push(&mut c, vec![stranger]),
        Code::InvalidArgument,
        "run_id",
        "unknown_run",
    )
    .await;
    let mut huge = good.clone();
    huge.obs.as_mut().unwrap().others = vec![0.5; 2 * 1024 * 1024];
    refused_and_counted(
        m,
        push(&mut c, vec![huge]),
        Code::OutOfRange,
        "too large",
        "oversized",
    )
    .await;

    refused_and_counted(
        m,
        push_undecodable(&url, "s3cret"),
        Code::InvalidArgument,
        "Trajectory: the frame does not decode",
        "undecodable",
    )
    .await;
    let mut future = good.clone();
    future.policy_version = 5;
    refused_and_counted(
        m,
        push(&mut c, vec![future]),
        Code::InvalidArgument,
        "Trajectory.policy_version",
        "future_version",
    )
    .await;
    let mut unslotted = good.clone();
    unslotted.slots = None;
    refused_and_counted(
        m,
        push(&mut c, vec![unslotted]),
        Code::FailedPrecondition,
        "Trajectory.slots",
        "slots",
    )
    .await;

    // A good chunk, then a bad one in the same call: the call fails, the
    // good chunk still trains (16 envs: one whole batch, so an update).
    let mut bad = good.clone();
    bad.rewards[0] = f32::INFINITY;
    expect(
        push(&mut c, vec![good.clone(), bad]).await,
        Code::InvalidArgument,
        "rewards",
    );
    let newest = tokio::time::timeout(Duration::from_secs(60), async {
        loop {
            let update = following.stream.message().await.unwrap().expect("weights");
            if let WeightsEvent::Version(v, _) = following.asm.push_update(update).unwrap()
                && v > PolicyVersion(0)
            {
                return v;
            }
        }
    })
    .await
    .expect("an update on the accepted chunk");
    assert_eq!(newest, PolicyVersion(1));
    // A version-0 chunk is now stale in sync mode: dropped, not an error.
    let reply = push(&mut c, vec![good]).await.unwrap();
    assert_eq!((reply.accepted, reply.dropped_stale), (0, 1));
    assert!(healthy(&url).await, "the learner keeps serving");

    running.stop.take().unwrap().send(()).unwrap();
    let summary = tokio::time::timeout(Duration::from_secs(30), running.task)
        .await
        .expect("stops in bounded time with streams open")
        .unwrap()
        .unwrap();
    assert_eq!(summary.updates, 1);
}

/// One message's bytes as they are: a frame no `Trajectory` encoder would
/// write.
#[derive(Debug, Clone, Copy, Default)]
struct RawFrame;

impl tonic::codec::Codec for RawFrame {
    type Encode = Vec<u8>;
    type Decode = pb::PushReply;
    type Encoder = RawFrame;
    type Decoder = RawFrame;

    fn encoder(&mut self) -> RawFrame {
        RawFrame
    }

    fn decoder(&mut self) -> RawFrame {
        RawFrame
    }
}

impl tonic::codec::Encoder for RawFrame {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        prost::bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawFrame {
    type Item = pb::PushReply;
    type Error = tonic::Status;

    fn decode(
        &mut self,
        src: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<pb::PushReply>, tonic::Status> {
        prost::Message::decode(src)
            .map(Some)
            .map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

/// A zstd frame (RFC 8878) of `blocks` RLE blocks of 128 KiB zero bytes
/// each: 4 bytes a block, inflating 32768-fold.
fn zstd_bomb(blocks: usize) -> Vec<u8> {
    // Magic; no content size, checksum or dictionary; a 128 KiB window.
    let mut frame = vec![0x28, 0xb5, 0x2f, 0xfd, 0x00, 0x38];
    for i in 0..blocks {
        let last = u32::from(i + 1 == blocks);
        // Block header: last-block bit, type 1 (RLE), regenerated size.
        let header = (128 * 1024) << 3 | 1 << 1 | last;
        frame.extend_from_slice(&header.to_le_bytes()[..3]);
        frame.push(0);
    }
    frame
}

/// The process's resident memory, from `/proc/self/status`.
fn rss_bytes() -> usize {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .expect("VmRSS");
    let kib: usize = line
        .split_whitespace()
        .nth(1)
        .and_then(|k| k.parse().ok())
        .expect("VmRSS in kB");
    kib * 1024
}

/// Pushes `frame` as one message of a call that says its messages are
/// compressed with `encoding`.
async fn push_compressed(
    url: &str,
    token: &str,
    encoding: &'static str,
    frame: Vec<u8>,
) -> Result<pb::PushReply, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(connect(url).await);
    grpc.ready().await.unwrap();
    let mut request = tonic::Request::new(tokio_stream::once(frame));
    let metadata = request.metadata_mut();
    metadata.insert("authorization", format!("Bearer {token}").parse().unwrap());
    metadata.insert("grpc-encoding", encoding.parse().unwrap());
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(
        "/dialnav.v1.Learner/PushTrajectories",
    );
    grpc.client_streaming(request, path, RawFrame)
        .await
        .map(|r| r.into_inner())
}

/// The learner does not negotiate compression (dialnav.v1 revision 2's
/// compact chunks are about 61 bytes per environment step without it; see
/// docs/results/wire/bench.txt), so a compressed call is UNIMPLEMENTED
/// before its frame is read: a 2 KiB zstd frame that would inflate to
/// 64 MiB, 64 times the decoding limit, costs the learner nothing, and it
/// keeps serving.
///
/// tonic's client sets a message's compressed flag only when it compresses
/// the message itself (its `zstd` / `gzip` features, which this workspace
/// leaves out), so the frame goes with the flag clear behind a
/// `grpc-encoding: zstd` header: the header is what the server refuses.
/// A learner that accepts compression must refuse the inflated frame
/// instead (tonic answers RESOURCE_EXHAUSTED; the service should map it
/// to OUT_OF_RANGE like an oversized frame), and this test must then send
/// a truly compressed frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_compressed_frame_is_refused_uninflated_and_the_learner_keeps_serving() {
    let _serial = ONE_AT_A_TIME.lock().await;
    const LIMIT: usize = 1024 * 1024;
    let mut running = start(Some("s3cret"), LIMIT).await;
    let url = running.url.clone();
    let mut c = client(&url, Some("s3cret")).await;
    let run_id = 5;
    let r = c.join(join_request(run_id)).await.unwrap().into_inner();
    let (good, _following) = valid_chunk(&mut c, &r, run_id).await;

    let bomb = zstd_bomb(512);
    assert!(bomb.len() < 4096, "{} bytes", bomb.len());
    let before = rss_bytes();
    for encoding in ["zstd", "gzip"] {
        let refused = push_compressed(&url, "s3cret", encoding, bomb.clone()).await;
        expect(refused, Code::Unimplemented, encoding);
    }
    let grown = rss_bytes().saturating_sub(before);
    assert!(
        grown <= 2 * LIMIT,
        "resident memory grew by {grown} bytes past a compressed frame"
    );

    assert!(healthy(&url).await, "the learner keeps serving");
    let reply = push(&mut c, vec![good]).await.unwrap();
    assert_eq!(reply.accepted, 1);

    running.stop.take().unwrap().send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(30), running.task)
        .await
        .expect("stops in bounded time")
        .unwrap()
        .unwrap();
}

/// Whether the server closes `conn` within `within` (a read returns end of
/// file or an error).
async fn closed_within(conn: &mut tokio::net::TcpStream, within: Duration) -> bool {
    use tokio::io::AsyncReadExt;
    let mut buf = [0u8; 256];
    let deadline = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline, conn.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            // The server's SETTINGS and the like: keep reading.
            Ok(Ok(_)) => {}
        }
    }
}

/// Past `--max-connections` a connection is closed at once; idle and
/// trickling connections are closed after `--handshake-timeout`; a real
/// client past its handshake is not, and each closing is counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_past_the_cap_or_without_a_request_in_time_are_closed() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let options = ServeOptions {
        min_actors: 0,
        max_connections: 4,
        handshake_timeout: Duration::from_secs(1),
        ..ServeOptions::default()
    };
    let running = start_with(options, "conns").await;
    let addr = running.url.trim_start_matches("http://").to_owned();
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    // All four places are held (an accepted connection holds its place at
    // once): the fifth is closed without waiting for the handshake timeout.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut extra = tokio::net::TcpStream::connect(&addr).await.unwrap();
    assert!(
        closed_within(&mut extra, Duration::from_millis(800)).await,
        "a connection past the cap is closed at once"
    );
    for conn in &mut idle {
        assert!(
            closed_within(conn, Duration::from_secs(5)).await,
            "an idle connection is closed after the handshake timeout"
        );
    }
    // A trickler: the preface at a byte every 100 ms would take 2.4 s.
    let mut trickle = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
    let mut closed = false;
    for b in preface {
        use tokio::io::AsyncWriteExt;
        if trickle.write_all(&[*b]).await.is_err() {
            closed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(
        closed || closed_within(&mut trickle, Duration::from_secs(3)).await,
        "a trickling connection is closed"
    );
    // A real client past its handshake keeps its connection.
    let mut c = client(&running.url, None).await;
    c.join(join_request(1)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    c.join(join_request(2))
        .await
        .expect("the same connection, after the timeout");
    let m = &running.metrics;
    assert!(metric(m, "dialnav_learner_limited_total{limit=\"connections\"}").await >= 1.0);
    assert!(metric(m, "dialnav_learner_limited_total{limit=\"handshake\"}").await >= 5.0);
    running.stop_and_wait().await;
}

/// A connection may hold `--max-streams-per-connection` calls: the next one
/// is served only when one of them ends.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_past_the_stream_limit_wait_for_a_free_stream() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let options = ServeOptions {
        min_actors: 0,
        staleness: StalenessPolicy::Async { max_policy_lag: 1 },
        max_streams_per_connection: 3,
        ..ServeOptions::default()
    };
    let running = start_with(options, "streams").await;
    let mut c = client(&running.url, None).await;
    c.join(join_request(7)).await.unwrap();
    let mut open = Vec::new();
    for _ in 0..3 {
        open.push(c.weights(pb::WeightsRequest { run_id: 7 }).await.unwrap());
    }
    let mut c4 = c.clone();
    let fourth = tokio::spawn(async move { c4.weights(pb::WeightsRequest { run_id: 7 }).await });
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert!(
        !fourth.is_finished(),
        "a fourth stream on the connection is not served"
    );
    open.pop();
    let served = tokio::time::timeout(Duration::from_secs(5), fourth)
        .await
        .expect("served once a stream ended")
        .unwrap();
    assert!(served.is_ok());
    running.stop_and_wait().await;
}

/// A push stream that sends nothing ends with DEADLINE_EXCEEDED after
/// `--push-idle-timeout`; a push that finds the queue full for
/// `--push-queue-wait` gets RESOURCE_EXHAUSTED (the engine here waits for
/// actors that never come, so nothing leaves the one-chunk queue).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_push_ends_and_a_full_queue_sheds_load() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let options = ServeOptions {
        min_actors: 5,
        staleness: StalenessPolicy::Async { max_policy_lag: 1 },
        queue_chunks: 1,
        push_idle_timeout: Duration::from_secs(1),
        push_queue_wait: Duration::from_millis(500),
        ..ServeOptions::default()
    };
    let running = start_with(options, "shed").await;
    let mut c = client(&running.url, None).await;
    let run_id = 11;
    let r = c.join(join_request(run_id)).await.unwrap().into_inner();
    let (good, _following) = valid_chunk(&mut c, &r, run_id).await;
    let reply = push(&mut c, vec![good.clone()]).await.unwrap();
    assert_eq!(reply.accepted, 1, "the queue's one place");
    expect(
        push(&mut c, vec![good]).await,
        Code::ResourceExhausted,
        "--push-queue-wait",
    );
    let started = std::time::Instant::now();
    let silent = c
        .push_trajectories(tokio_stream::pending::<pb::Trajectory>())
        .await;
    expect(silent, Code::DeadlineExceeded, "--push-idle-timeout");
    assert!(started.elapsed() < Duration::from_secs(10));
    let m = &running.metrics;
    assert_eq!(
        metric(m, "dialnav_learner_limited_total{limit=\"queue_full\"}").await,
        1.0
    );
    assert_eq!(
        metric(m, "dialnav_learner_limited_total{limit=\"push_idle\"}").await,
        1.0
    );
    running.stop_and_wait().await;
}

/// A join over TLS to `url`: trusting `ca`, presenting `identity`,
/// carrying `token`; the error as text (a transport error or a status).
async fn tls_join(
    url: &str,
    ca: &std::path::Path,
    identity: Option<(&std::path::Path, &std::path::Path)>,
    token: Option<&str>,
    run_id: u64,
) -> Result<(Client, pb::JoinResponse), String> {
    let config = dialnav_proto::tls::client_tls(url, Some(ca), identity).unwrap();
    let channel = Channel::from_shared(url.to_owned())
        .unwrap()
        .tls_config(config)
        .unwrap()
        .connect()
        .await
        .map_err(|e| dialnav_proto::tls::error_chain(&e))?;
    let mut c = LearnerClient::with_interceptor(
        channel,
        attach_bearer(token.map(|t| BearerToken::new(t).unwrap())),
    );
    let r = c
        .join(join_request(run_id))
        .await
        .map_err(|s| format!("{:?}: {}", s.code(), s.message()))?;
    Ok((c, r.into_inner()))
}

/// Mutual TLS: a client that trusts the learner's CA and presents a
/// certificate it signed joins and pushes (the token still required); a
/// plaintext client, one that trusts another CA, and one without a
/// certificate are turned away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_only_clients_that_trust_it_and_present_a_certificate() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let dir = std::env::temp_dir().join(format!("dialnav-wire-certs-{}", std::process::id()));
    let good = certs::make(&dir, "good");
    let other = certs::make(&dir, "other");
    let tls = dialnav_proto::tls::server_tls(
        &good.server_cert,
        &good.server_key,
        Some(&good.ca),
        Duration::from_secs(5),
    )
    .unwrap();
    let options = ServeOptions {
        token: Some(BearerToken::new("s3cret").unwrap()),
        tls: Some(tls),
        min_actors: 0,
        ..ServeOptions::default()
    };
    let running = start_with(options, "tls").await;
    let https = running.url.replace("http://", "https://");
    let me = Some((good.client_cert.as_path(), good.client_key.as_path()));

    let (mut c, r) = tls_join(&https, &good.ca, me, Some("s3cret"), 21)
        .await
        .expect("a trusted client with a certificate joins");
    let (chunk, _following) = valid_chunk(&mut c, &r, 21).await;
    assert_eq!(push(&mut c, vec![chunk]).await.unwrap().accepted, 1);

    let e = tls_join(&https, &good.ca, me, None, 22).await.unwrap_err();
    assert!(
        e.starts_with("Unauthenticated"),
        "the token is still required: {e}"
    );
    let e = tls_join(&https, &other.ca, me, Some("s3cret"), 23)
        .await
        .unwrap_err();
    assert!(!e.is_empty(), "a client trusting another CA: {e}");
    let e = tls_join(&https, &good.ca, None, Some("s3cret"), 24)
        .await
        .unwrap_err();
    assert!(!e.is_empty(), "a client without a certificate: {e}");
    let plain = async {
        let channel = Channel::from_shared(running.url.clone())
            .unwrap()
            .connect()
            .await
            .map_err(|e| e.to_string())?;
        LearnerClient::new(channel)
            .join(join_request(25))
            .await
            .map_err(|s| s.to_string())
    };
    let plain = tokio::time::timeout(Duration::from_secs(20), plain)
        .await
        .expect("a plaintext client is answered or dropped in bounded time");
    assert!(plain.is_err(), "a plaintext client to a TLS learner");
    assert!(
        healthy_tls(&https, &good).await,
        "the learner keeps serving"
    );

    running.stop_and_wait().await;
    let _ = std::fs::remove_dir_all(&dir);
}

async fn healthy_tls(url: &str, c: &certs::Certs) -> bool {
    let config =
        dialnav_proto::tls::client_tls(url, Some(&c.ca), Some((&c.client_cert, &c.client_key)))
            .unwrap();
    let channel = Channel::from_shared(url.to_owned())
        .unwrap()
        .tls_config(config)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let r = HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: "dialnav.v1.Learner".into(),
        })
        .await
        .unwrap()
        .into_inner();
    r.status == ServingStatus::Serving as i32
}

/// Pushes `frame`, as it is, as the one message of a call.
async fn push_frame(
    url: &str,
    token: &str,
    frame: Vec<u8>,
) -> Result<pb::PushReply, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(connect(url).await);
    grpc.ready().await.unwrap();
    let mut request = tonic::Request::new(tokio_stream::once(frame));
    request
        .metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(
        "/dialnav.v1.Learner/PushTrajectories",
    );
    grpc.client_streaming(request, path, RawFrame)
        .await
        .map(|r| r.into_inner())
}

/// Random bytes, truncated chunks and chunks with a byte flipped, as
/// `PushTrajectories` frames: each gets an answer in bounded time — a
/// status, counted once as a refusal, or (a flipped byte that still makes
/// a valid chunk) a reply — and the learner keeps serving.
#[test]
fn random_and_truncated_frames_always_get_a_status() {
    use proptest::prelude::*;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let _serial = rt.block_on(ONE_AT_A_TIME.lock());
    let (running, good, _following) = rt.block_on(async {
        let running = start(Some("s3cret"), 4 * 1024 * 1024).await;
        let mut c = client(&running.url, Some("s3cret")).await;
        let r = c.join(join_request(31)).await.unwrap().into_inner();
        let (good, following) = valid_chunk(&mut c, &r, 31).await;
        (running, prost::Message::encode_to_vec(&good), following)
    });
    let (url, m) = (running.url.clone(), running.metrics.clone());
    let refusals = |counts: &std::collections::BTreeMap<String, f64>| -> f64 {
        counts
            .iter()
            .filter(|(k, _)| k.starts_with("dialnav_learner_rejected_chunks_total"))
            .map(|(_, v)| v)
            .sum()
    };
    let len = good.len();
    proptest!(ProptestConfig::with_cases(48), |(
        kind in 0u8..3,
        cut in 0usize..len,
        noise in proptest::collection::vec(any::<u8>(), 1..512),
    )| {
        let frame = match kind {
            0 => good[..cut].to_vec(),
            1 => noise,
            _ => {
                let mut f = good.clone();
                f[cut] ^= noise[0] | 1;
                f
            }
        };
        let (answer, before, after) = rt.block_on(async {
            let before = chunk_counts(&m).await;
            let answer = tokio::time::timeout(Duration::from_secs(10), push_frame(&url, "s3cret", frame)).await;
            (answer, before, chunk_counts(&m).await)
        });
        let answer = answer.expect("an answer in bounded time");
        match answer {
            Err(status) => {
                prop_assert!(
                    matches!(status.code(), Code::InvalidArgument | Code::OutOfRange | Code::FailedPrecondition),
                    "{status:?}"
                );
                prop_assert_eq!(refusals(&after) - refusals(&before), 1.0, "counted once: {}", status.message());
            }
            Ok(_) => prop_assert!(kind == 2, "only a flipped byte can still be a valid chunk"),
        }
    });
    rt.block_on(async {
        assert!(healthy(&url).await, "the learner keeps serving");
        let running = running;
        running.stop_and_wait().await;
    });
}
