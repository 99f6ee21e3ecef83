//! Weights on the wire: one policy version's [`FlatWeights`] encoded as a
//! `WeightsBlob`, cut into pieces of [`WEIGHTS_PIECE_BYTES`] with a CRC-32
//! of the whole blob, and put back together by a [`WeightsAssembler`] that
//! yields a model only once every piece has arrived and the checksum holds.
//! The stream ends with the [`run_complete_marker`] when the run is over;
//! [`weights_request`] opens it. Each message of the stream is a
//! `WeightsUpdate`: a piece ([`piece_update`]) or, in sync mode, the actor's
//! slot assignment ([`assignment_update`]); [`WeightsAssembler::push_update`]
//! reads either.

use bytes::Bytes;
use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::{HeldGroup, PolicyVersion};
use prost::Message;

use crate::slots::{assignment_from_wire, assignment_to_wire};
use crate::{Rejection, WEIGHTS_PIECE_BYTES, WireCode, WireError, pb};

/// Encodes one policy version as pieces (at least one).
pub fn encode_weights(
    incarnation: u64,
    version: PolicyVersion,
    weights: &FlatWeights,
) -> Vec<pb::WeightsChunk> {
    let blob = pb::WeightsBlob {
        tensors: weights
            .tensors
            .iter()
            .map(|(name, shape, values)| pb::Tensor {
                name: name.clone(),
                shape: shape.clone(),
                values: values.clone(),
            })
            .collect(),
    };
    let bytes = Bytes::from(blob.encode_to_vec());
    let crc32 = crc32fast::hash(&bytes);
    let count = bytes.len().div_ceil(WEIGHTS_PIECE_BYTES).max(1);
    (0..count)
        .map(|i| {
            let end = ((i + 1) * WEIGHTS_PIECE_BYTES).min(bytes.len());
            pb::WeightsChunk {
                incarnation,
                policy_version: version.0,
                index: i as u32,
                count: count as u32,
                total_bytes: bytes.len() as u64,
                crc32,
                data: bytes.slice(i * WEIGHTS_PIECE_BYTES..end),
                run_complete: false,
            }
        })
        .collect()
}

/// The request that opens the weights stream of a join's run.
pub fn weights_request(run_id: u64) -> pb::WeightsRequest {
    pb::WeightsRequest { run_id }
}

/// The run id a weights request names.
pub fn weights_request_run_id(r: &pb::WeightsRequest) -> u64 {
    r.run_id
}

/// The pieces that tell an incarnation's actors the run is complete (they
/// may exit): one piece without weights.
pub fn run_complete_marker(incarnation: u64) -> Vec<pb::WeightsChunk> {
    vec![pb::WeightsChunk {
        incarnation,
        run_complete: true,
        ..Default::default()
    }]
}

/// Whether `pieces` carry the run-complete marker (the stream ends after
/// them).
pub fn is_run_complete(pieces: &[pb::WeightsChunk]) -> bool {
    pieces.iter().any(|p| p.run_complete)
}

/// A piece as a message of the weights stream.
pub fn piece_update(piece: pb::WeightsChunk) -> pb::WeightsUpdate {
    pb::WeightsUpdate {
        update: Some(pb::weights_update::Update::Piece(piece)),
    }
}

/// An actor's slot assignment (sync mode) as a message of the weights
/// stream: every group it holds from now on.
pub fn assignment_update(held: &[HeldGroup]) -> pb::WeightsUpdate {
    pb::WeightsUpdate {
        update: Some(pb::weights_update::Update::Assignment(assignment_to_wire(
            held,
        ))),
    }
}

/// What one piece of the weights stream meant to an actor.
#[derive(Debug, Clone, PartialEq)]
pub enum WeightsEvent {
    /// Part of a version that is not complete yet.
    Pending,
    /// The last piece of a version: its weights, checksum verified.
    Version(PolicyVersion, FlatWeights),
    /// The learner's run is complete; the stream ends.
    RunComplete,
    /// A piece of another learner incarnation: the learner restarted, the
    /// actor must join again.
    Restarted,
    /// Sync mode: the groups the actor holds from now on, in slot order.
    Assignment(Vec<HeldGroup>),
}

/// Collects the pieces of one version at a time, for the incarnation the
/// actor joined.
#[derive(Debug)]
pub struct WeightsAssembler {
    incarnation: u64,
    env_slots: Option<usize>,
    current: Option<pb::WeightsChunk>,
    buf: Vec<u8>,
    next: u32,
}

fn bad(field: &str, message: String) -> WireError {
    WireError::new(WireCode::InvalidArgument, Rejection::Shape, field, message)
}

impl WeightsAssembler {
    /// An assembler for the stream of the learner incarnation `incarnation`
    /// (the join's), of a run with `env_slots` env slots (`None`: async
    /// mode, where an assignment is an error).
    pub fn new(incarnation: u64, env_slots: Option<usize>) -> WeightsAssembler {
        WeightsAssembler {
            incarnation,
            env_slots,
            current: None,
            buf: Vec::new(),
            next: 0,
        }
    }

    /// The learner incarnation it expects.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Reads one message of the stream: a piece (as [`Self::push`]) or an
    /// assignment, checked against the run's slots.
    pub fn push_update(&mut self, update: pb::WeightsUpdate) -> Result<WeightsEvent, WireError> {
        match update.update {
            Some(pb::weights_update::Update::Piece(piece)) => self.push(piece),
            Some(pb::weights_update::Update::Assignment(a)) => {
                let Some(env_slots) = self.env_slots else {
                    return Err(bad(
                        "WeightsUpdate.assignment",
                        "an assignment in async mode, which has no env slots".into(),
                    ));
                };
                Ok(WeightsEvent::Assignment(assignment_from_wire(
                    &a,
                    env_slots,
                    "WeightsUpdate.assignment",
                )?))
            }
            None => Err(bad("WeightsUpdate.update", "missing".into())),
        }
    }

    /// Adds a piece: the run-complete marker (of any incarnation) is
    /// [`WeightsEvent::RunComplete`], a piece of another incarnation
    /// [`WeightsEvent::Restarted`]; otherwise gives the version's weights
    /// when the piece completes it. A piece out of order starts over (a new
    /// version's piece 0 replaces an unfinished one); a checksum or
    /// decoding failure is an error.
    pub fn push(&mut self, piece: pb::WeightsChunk) -> Result<WeightsEvent, WireError> {
        if piece.run_complete {
            return Ok(WeightsEvent::RunComplete);
        }
        if piece.incarnation != self.incarnation {
            self.current = None;
            return Ok(WeightsEvent::Restarted);
        }
        if piece.count == 0 || piece.index >= piece.count {
            return Err(bad(
                "WeightsChunk.index",
                format!("piece {} of {}", piece.index, piece.count),
            ));
        }
        if piece.index == 0 {
            self.buf.clear();
            self.next = 0;
            self.current = Some(pb::WeightsChunk {
                data: Bytes::new(),
                ..piece.clone()
            });
        }
        let Some(head) = self.current.clone() else {
            return Err(bad(
                "WeightsChunk.index",
                format!("piece {} without piece 0", piece.index),
            ));
        };
        let same = head.policy_version == piece.policy_version
            && head.incarnation == piece.incarnation
            && head.count == piece.count
            && head.crc32 == piece.crc32
            && head.total_bytes == piece.total_bytes;
        if !same || piece.index != self.next {
            self.current = None;
            return Err(bad(
                "WeightsChunk.index",
                format!(
                    "piece {} of version {} out of sequence",
                    piece.index, piece.policy_version
                ),
            ));
        }
        if self.buf.len() + piece.data.len() > head.total_bytes as usize {
            self.current = None;
            return Err(bad(
                "WeightsChunk.data",
                format!("more than the announced {} bytes", head.total_bytes),
            ));
        }
        self.buf.extend_from_slice(&piece.data);
        self.next += 1;
        if self.next < head.count {
            return Ok(WeightsEvent::Pending);
        }
        let head = self.current.take().expect("head");
        if self.buf.len() as u64 != head.total_bytes {
            return Err(bad(
                "WeightsChunk.total_bytes",
                format!(
                    "{} announced, {} received",
                    head.total_bytes,
                    self.buf.len()
                ),
            ));
        }
        if crc32fast::hash(&self.buf) != head.crc32 {
            return Err(bad(
                "WeightsChunk.crc32",
                format!("checksum mismatch for version {}", head.policy_version),
            ));
        }
        let blob = pb::WeightsBlob::decode(self.buf.as_slice())
            .map_err(|e| bad("WeightsChunk.data", format!("not a WeightsBlob: {e}")))?;
        let weights = FlatWeights {
            tensors: blob
                .tensors
                .into_iter()
                .map(|t| (t.name, t.shape, t.values))
                .collect(),
        };
        Ok(WeightsEvent::Version(
            PolicyVersion(head.policy_version),
            weights,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(n: usize) -> FlatWeights {
        FlatWeights {
            tensors: vec![
                ("a".into(), vec![2, 3], (0..6).map(|x| x as f32).collect()),
                (
                    "b".into(),
                    vec![n as i64],
                    (0..n).map(|x| x as f32 * 0.5).collect(),
                ),
            ],
        }
    }

    #[test]
    fn weights_round_trip_through_pieces() {
        // ~3.2 MB: four pieces.
        let w = weights(800_000);
        let pieces = encode_weights(9, PolicyVersion(7), &w);
        assert_eq!(pieces.len(), 4);
        assert!(pieces.iter().all(|p| p.data.len() <= WEIGHTS_PIECE_BYTES));
        let mut asm = WeightsAssembler::new(9, None);
        let mut out = WeightsEvent::Pending;
        for p in pieces {
            assert_eq!(out, WeightsEvent::Pending, "complete before the last piece");
            out = asm.push(p).unwrap();
        }
        assert_eq!(out, WeightsEvent::Version(PolicyVersion(7), w));
    }

    #[test]
    fn a_corrupted_or_missing_piece_never_yields_weights() {
        let w = weights(600_000);
        let mut pieces = encode_weights(1, PolicyVersion(2), &w);
        let mut asm = WeightsAssembler::new(1, None);
        let mut corrupt = pieces[1].data.to_vec();
        corrupt[10] ^= 1;
        pieces[1].data = corrupt.into();
        asm.push(pieces[0].clone()).unwrap();
        asm.push(pieces[1].clone()).unwrap();
        let e = asm.push(pieces[2].clone()).unwrap_err();
        assert_eq!(e.field, "WeightsChunk.crc32");

        let pieces = encode_weights(1, PolicyVersion(3), &w);
        asm.push(pieces[0].clone()).unwrap();
        let e = asm.push(pieces[2].clone()).unwrap_err();
        assert_eq!(e.field, "WeightsChunk.index");
        // A new version's first piece starts over cleanly.
        let mut out = WeightsEvent::Pending;
        for p in pieces {
            out = asm.push(p).unwrap();
        }
        assert!(matches!(out, WeightsEvent::Version(PolicyVersion(3), _)));
    }

    #[test]
    fn another_incarnation_or_the_marker_ends_the_stream() {
        let w = weights(10);
        let mut asm = WeightsAssembler::new(4, None);
        assert_eq!(asm.incarnation(), 4);
        let other = encode_weights(5, PolicyVersion(0), &w);
        assert_eq!(asm.push(other[0].clone()).unwrap(), WeightsEvent::Restarted);
        let marker = run_complete_marker(4);
        assert!(is_run_complete(&marker));
        assert!(!is_run_complete(&encode_weights(4, PolicyVersion(0), &w)));
        assert_eq!(
            asm.push(marker[0].clone()).unwrap(),
            WeightsEvent::RunComplete
        );
        // The marker ends the stream whichever incarnation sent it (as the
        // actor has always read it).
        assert_eq!(
            asm.push(run_complete_marker(8)[0].clone()).unwrap(),
            WeightsEvent::RunComplete
        );
        let mine = encode_weights(4, PolicyVersion(1), &w);
        assert_eq!(
            asm.push(mine[0].clone()).unwrap(),
            WeightsEvent::Version(PolicyVersion(1), w)
        );
        assert_eq!(weights_request_run_id(&weights_request(77)), 77);
    }

    #[test]
    fn the_stream_carries_pieces_and_checked_assignments() {
        use dialnav_common::env::seeds::SlotGroup;
        let w = weights(10);
        let held = vec![HeldGroup {
            group: SlotGroup {
                first: 8,
                count: 8,
                generation: 2,
            },
            from: PolicyVersion(3),
        }];
        let mut asm = WeightsAssembler::new(4, Some(16));
        assert_eq!(
            asm.push_update(assignment_update(&held)).unwrap(),
            WeightsEvent::Assignment(held.clone())
        );
        let piece = encode_weights(4, PolicyVersion(3), &w).remove(0);
        assert_eq!(
            asm.push_update(piece_update(piece)).unwrap(),
            WeightsEvent::Version(PolicyVersion(3), w)
        );
        let mut small = WeightsAssembler::new(4, Some(12));
        let e = small.push_update(assignment_update(&held)).unwrap_err();
        assert!(e.to_string().contains("beyond the run's 12"), "{e}");
        let mut unslotted = WeightsAssembler::new(4, None);
        let e = unslotted.push_update(assignment_update(&held)).unwrap_err();
        assert_eq!(e.field, "WeightsUpdate.assignment");
        let e = asm
            .push_update(pb::WeightsUpdate { update: None })
            .unwrap_err();
        assert_eq!(e.field, "WeightsUpdate.update");
    }
}
