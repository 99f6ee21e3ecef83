//! Weights on the wire: one policy version's [`FlatWeights`] encoded as a
//! `WeightsBlob`, cut into pieces of [`WEIGHTS_PIECE_BYTES`] with a CRC-32
//! of the whole blob, and put back together by a [`WeightsAssembler`] that
//! yields a model only once every piece has arrived and the checksum holds.

use bytes::Bytes;
use dialnav_common::agent::policy::FlatWeights;
use dialnav_common::agent::rollout::PolicyVersion;
use prost::Message;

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

/// Collects the pieces of one version at a time.
#[derive(Debug, Default)]
pub struct WeightsAssembler {
    current: Option<pb::WeightsChunk>,
    buf: Vec<u8>,
    next: u32,
}

fn bad(field: &str, message: String) -> WireError {
    WireError::new(WireCode::InvalidArgument, Rejection::Shape, field, message)
}

impl WeightsAssembler {
    /// Adds a piece; gives the version's weights when it completes it. A
    /// piece out of order starts over (a new version's piece 0 replaces an
    /// unfinished one); a checksum or decoding failure is an error.
    pub fn push(
        &mut self,
        piece: pb::WeightsChunk,
    ) -> Result<Option<(u64, PolicyVersion, FlatWeights)>, WireError> {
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
            return Ok(None);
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
        Ok(Some((
            head.incarnation,
            PolicyVersion(head.policy_version),
            weights,
        )))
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
        let mut asm = WeightsAssembler::default();
        let mut out = None;
        for p in pieces {
            assert!(out.is_none(), "complete before the last piece");
            out = asm.push(p).unwrap();
        }
        assert_eq!(out, Some((9, PolicyVersion(7), w)));
    }

    #[test]
    fn a_corrupted_or_missing_piece_never_yields_weights() {
        let w = weights(600_000);
        let mut pieces = encode_weights(1, PolicyVersion(2), &w);
        let mut asm = WeightsAssembler::default();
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
        let mut out = None;
        for p in pieces {
            out = asm.push(p).unwrap();
        }
        assert_eq!(out.unwrap().1, PolicyVersion(3));
    }
}
