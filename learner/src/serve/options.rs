//! What `learner serve` needs besides the run: validated options (the
//! command line's, or a test's), with the defaults of the flags.

use std::time::Duration;

use dialnav_common::agent::rollout::StalenessPolicy;
use dialnav_proto::MAX_MESSAGE_BYTES;
use dialnav_proto::auth::BearerToken;

/// What `learner serve` needs besides the run.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Require this bearer token on every call.
    pub token: Option<BearerToken>,
    /// Serve over TLS (`dialnav_proto::tls::server_tls`).
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// Which chunks an update may use.
    pub staleness: StalenessPolicy,
    /// Actors to wait for before the first update.
    pub min_actors: usize,
    /// Chunks the queue between service and engine holds.
    pub queue_chunks: usize,
    /// Write `RUN_DIR/last` at least this often (seconds), besides evaluations.
    pub checkpoint_seconds: f64,
    /// How long open streams get to end after a stop.
    pub shutdown_grace: Duration,
    /// How long a stop request waits for the engine to checkpoint and
    /// return; past it `serve` ends the servers and fails with
    /// `EngineStuck`.
    pub engine_stop_grace: Duration,
    /// Largest message decoded; a bigger frame is `OUT_OF_RANGE`.
    pub max_message_bytes: usize,
    /// Benchmark: accept and count chunks, never update (the policy stays at
    /// version 0); measures the learner's ingest capacity (async mode only).
    pub ingest_only: bool,
    /// Sync mode: how long env slots may stay free (their actor left, or too
    /// few joined) before the actors present take them over.
    pub slot_wait: Duration,
    /// Open connections at most; one past it is closed at once.
    pub max_connections: usize,
    /// HTTP/2 streams (calls) one connection may have open at once; more
    /// are refused (an actor needs two: its weights stream and one push).
    pub max_streams_per_connection: u32,
    /// How long a new connection has to send the HTTP/2 preface and one
    /// complete request before it is closed.
    pub handshake_timeout: Duration,
    /// How long a `PushTrajectories` stream may go without a complete frame
    /// before it is ended with DEADLINE_EXCEEDED.
    pub push_idle_timeout: Duration,
    /// How long a push may wait for a place in the queue before it is
    /// refused with RESOURCE_EXHAUSTED (load shedding).
    pub push_queue_wait: Duration,
    /// What `serve` does once the run reaches its total.
    pub when_done: WhenDone,
    /// How long the engine may work between two batches (an update, its
    /// evaluation and checkpoint) before it counts as hung.
    pub stall_timeout: Duration,
}

/// What `learner serve` does once its run reaches `train.total_steps`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WhenDone {
    /// Tell the actors, end the servers, exit 0.
    Exit,
    /// Tell the actors, then keep `/metrics` (the final values) and the
    /// health service up — `dialnav.v1.Learner` NOT_SERVING — until the stop
    /// signal.
    Hold,
}

impl WhenDone {
    /// Both.
    pub const ALL: [WhenDone; 2] = [WhenDone::Exit, WhenDone::Hold];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            WhenDone::Exit => "exit",
            WhenDone::Hold => "hold",
        }
    }
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            token: None,
            tls: None,
            staleness: StalenessPolicy::Sync,
            min_actors: 1,
            queue_chunks: 8,
            checkpoint_seconds: 60.0,
            shutdown_grace: Duration::from_secs(5),
            engine_stop_grace: Duration::from_secs(60),
            max_message_bytes: MAX_MESSAGE_BYTES,
            ingest_only: false,
            slot_wait: Duration::from_secs(5),
            max_connections: 256,
            max_streams_per_connection: 16,
            handshake_timeout: Duration::from_secs(10),
            push_idle_timeout: Duration::from_secs(60),
            push_queue_wait: Duration::from_secs(30),
            when_done: WhenDone::Exit,
            stall_timeout: Duration::from_secs(300),
        }
    }
}
