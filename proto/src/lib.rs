//! dialnav's wire boundary: the `dialnav.v1` gRPC contracts (compiled from
//! `dialnav/v1/dialnav.proto`, the learner's, and `dialnav/v1/policy.proto`,
//! the policy server's, by protox and tonic-prost-build), every
//! conversion between wire and domain types, the shared-token check, the
//! Prometheus `/metrics` and `/healthz` endpoint both binaries serve, their
//! build information, TLS for both, and the stop signal both obey; and
//! the ONNX file `learner export` writes ([`onnx`], from the messages of
//! `onnx/model.proto`).
//!
//! Nothing outside this crate builds or reads a wire message field by
//! field: learner and actor call [`join`] (the handshake), [`weights`] (the
//! weights stream), [`trajectory`] (chunks and push replies) and
//! [`convert`] and [`policy`] (the policy server's requests and replies), which validate everything that arrives
//! (`tests/tests/it/wire_fields.rs` checks their sources for it).

pub mod auth;
pub mod build_info;
pub mod convert;
pub mod join;
pub mod metrics_http;
pub mod onnx;
pub mod policy;
pub mod shutdown;
pub mod slots;
pub mod tls;
pub mod trajectory;
pub mod weights;

/// The generated messages and gRPC stubs of `dialnav.v1`.
#[allow(missing_docs, clippy::all, unused_qualifications)]
pub mod pb {
    tonic::include_proto!("dialnav.v1");
}

/// The wire contract's version; a join from another version is refused
/// (`FAILED_PRECONDITION`). 3: env slots (sync mode) and the weights stream
/// as `WeightsUpdate`; 2: a `Trajectory`'s observations and truncation
/// values are `SparseFloats` and its flags bitsets (1: plain arrays).
pub const PROTO_VERSION: u32 = 3;

/// Largest message either side decodes, and the most a decoded trajectory
/// chunk may hold: a chunk of the paper's size is about 250 KB on the wire
/// and 1.4 MB decoded, so 64 MiB leaves room for bigger batches while an
/// oversized frame, or a small one that would decode past the limit, is
/// still refused (`OUT_OF_RANGE`).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Size of one weights piece on the wire (weights never travel as one
/// oversized message).
pub const WEIGHTS_PIECE_BYTES: usize = 1024 * 1024;

/// How a refused message maps onto gRPC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireCode {
    /// Malformed: wrong shapes, non-finite numbers, unknown ids.
    InvalidArgument,
    /// A value outside its range (actions, counts, sizes).
    OutOfRange,
    /// The two sides cannot work together (versions, sizes, methods).
    FailedPrecondition,
}

/// Why a chunk was refused, as a closed set (the label of the learner's
/// rejected-chunks counter).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Rejection {
    /// An array's length does not fit the chunk's shape.
    Shape,
    /// A NaN or infinity.
    NonFinite,
    /// A value out of range (an action index, a count).
    OutOfRange,
    /// A run id no join gave, or a stale learner incarnation.
    UnknownRun,
    /// A frame over the decoding limit.
    Oversized,
    /// A frame that does not decode as the message.
    Undecodable,
    /// A policy version the learner never published.
    FutureVersion,
    /// Sync mode: a chunk of a slot group the actor does not hold, or of
    /// none.
    Slots,
}

impl Rejection {
    /// Every reason, for registering the counter's label values up front.
    pub const ALL: [Rejection; 8] = [
        Rejection::Shape,
        Rejection::NonFinite,
        Rejection::OutOfRange,
        Rejection::UnknownRun,
        Rejection::Oversized,
        Rejection::Undecodable,
        Rejection::FutureVersion,
        Rejection::Slots,
    ];

    /// The label value.
    pub fn as_str(self) -> &'static str {
        match self {
            Rejection::Shape => "shape",
            Rejection::NonFinite => "non_finite",
            Rejection::OutOfRange => "out_of_range",
            Rejection::UnknownRun => "unknown_run",
            Rejection::Oversized => "oversized",
            Rejection::Undecodable => "undecodable",
            Rejection::FutureVersion => "future_version",
            Rejection::Slots => "slots",
        }
    }
}

/// A message refused at the wire boundary: which field, what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct WireError {
    /// The gRPC code it maps to.
    pub code: WireCode,
    /// Why, as a metric label.
    pub reason: Rejection,
    /// The field, as `Message.field` (with an index where one applies).
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl WireError {
    /// A new error.
    pub fn new(
        code: WireCode,
        reason: Rejection,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> WireError {
        WireError {
            code,
            reason,
            field: field.into(),
            message: message.into(),
        }
    }
}

impl WireCode {
    /// A gRPC status of this code carrying `message`.
    pub fn status(self, message: String) -> tonic::Status {
        match self {
            WireCode::InvalidArgument => tonic::Status::invalid_argument(message),
            WireCode::OutOfRange => tonic::Status::out_of_range(message),
            WireCode::FailedPrecondition => tonic::Status::failed_precondition(message),
        }
    }
}

impl From<WireError> for tonic::Status {
    fn from(e: WireError) -> tonic::Status {
        e.code.status(e.to_string())
    }
}
