//! `actor env-pipe`: a batch of environments stepped over stdin and stdout,
//! so that another RL library (sb3-contrib's RecurrentPPO in
//! `scripts/bench-sb3`) trains on exactly our simulator, tracker and policy
//! input.
//!
//! The protocol, little-endian throughout:
//! 1. the process writes one JSON line, [`PipeHeader`], then the first
//!    observations: B × D `f32`;
//! 2. then, for every frame of B `u32` actions it reads, it steps the batch
//!    and writes the observations after the step (B × D `f32`, an ended
//!    episode's environment already reset to its next episode), the rewards
//!    (B `f32`), one flag byte per environment ([`FLAG_TERMINATED`],
//!    [`FLAG_TRUNCATED`], [`FLAG_SUCCESS`]) and the observations that ended
//!    the episodes (B × D `f32`, meaningful where a flag is set);
//! 3. end of input at a frame boundary ends the process with status 0.
//!
//! An action out of range or a frame cut short is an [`PipeError::Input`]
//! naming the environment or the byte count; nothing is stepped for it.

use std::io::{self, Read, Write};

use dialnav_common::env::batch::{BatchError, EnvBatch};
use serde::Serialize;

/// The episode ended with a report.
pub const FLAG_TERMINATED: u8 = 1;
/// The episode hit `max_steps`.
pub const FLAG_TRUNCATED: u8 = 2;
/// The episode that ended was a success.
pub const FLAG_SUCCESS: u8 = 4;

/// The first line the pipe writes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PipeHeader {
    /// The protocol's name and version.
    pub protocol: &'static str,
    /// B.
    pub num_envs: usize,
    /// D, the policy input's length.
    pub obs_dim: usize,
    /// A, the actions.
    pub num_actions: usize,
    /// The episode step limit.
    pub max_steps: u32,
}

/// This protocol's name.
pub const PROTOCOL: &str = "dialnav-env-pipe/1";

/// Why the pipe stopped.
#[derive(Debug, thiserror::Error)]
pub enum PipeError {
    /// The input was not a frame of valid actions.
    #[error("env-pipe input, frame {frame}: {message}")]
    Input {
        /// The 0-based action frame.
        frame: u64,
        /// What was wrong.
        message: String,
    },
    /// Reading or writing failed.
    #[error("env-pipe {what}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The I/O error.
        source: io::Error,
    },
}

/// Serves `batch` over `input` / `output` until `input` ends at a frame
/// boundary; returns the number of frames stepped.
pub fn serve_pipe(
    batch: &mut EnvBatch,
    input: &mut impl Read,
    output: &mut impl Write,
) -> Result<u64, PipeError> {
    let b = batch.num_envs();
    let header = PipeHeader {
        protocol: PROTOCOL,
        num_envs: b,
        obs_dim: batch.layout().dim,
        num_actions: batch.sim().actions().len(),
        max_steps: batch.sim().config().max_steps,
    };
    let write = |source| PipeError::Io {
        what: "writing stdout",
        source,
    };
    let line = serde_json::to_string(&header).expect("headers serialize");
    writeln!(output, "{line}").map_err(write)?;
    write_f32s(output, batch.obs()).map_err(write)?;
    output.flush().map_err(write)?;

    let mut raw = vec![0u8; 4 * b];
    let mut actions = vec![0u32; b];
    let mut flags = vec![0u8; b];
    for frame in 0.. {
        match read_frame(input, &mut raw).map_err(|source| PipeError::Io {
            what: "reading stdin",
            source,
        })? {
            0 => return Ok(frame),
            n if n < raw.len() => {
                return Err(PipeError::Input {
                    frame,
                    message: format!(
                        "input ended inside a frame: {n} of {} bytes ({b} u32 actions)",
                        raw.len()
                    ),
                });
            }
            _ => {}
        }
        for (a, bytes) in actions.iter_mut().zip(raw.chunks_exact(4)) {
            *a = u32::from_le_bytes(bytes.try_into().expect("chunks of 4"));
        }
        batch
            .step(&actions)
            .map_err(|e: BatchError| PipeError::Input {
                frame,
                message: e.to_string(),
            })?;
        let flag = |on: bool, bit: u8| if on { bit } else { 0 };
        for (i, f) in flags.iter_mut().enumerate() {
            *f = flag(batch.terminated()[i], FLAG_TERMINATED)
                | flag(batch.truncated()[i], FLAG_TRUNCATED);
        }
        for (i, stats) in batch.finished() {
            if stats.success {
                flags[*i] |= FLAG_SUCCESS;
            }
        }
        write_f32s(output, batch.obs()).map_err(write)?;
        write_f32s(output, batch.rewards()).map_err(write)?;
        output.write_all(&flags).map_err(write)?;
        write_f32s(output, batch.final_obs()).map_err(write)?;
        output.flush().map_err(write)?;
    }
    unreachable!("the frame loop returns")
}

/// Fills `buf` from `input`; the bytes read (fewer only at end of input).
fn read_frame(input: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match input.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn write_f32s(output: &mut impl Write, values: &[f32]) -> io::Result<()> {
    let mut bytes = Vec::with_capacity(4 * values.len());
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    output.write_all(&bytes)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use dialnav_common::env::input::InputKind;
    use dialnav_common::env::sim::Sim;

    use super::*;

    fn batch(envs: usize) -> EnvBatch {
        EnvBatch::new(Arc::new(Sim::paper()), InputKind::Joint, envs, 7)
    }

    fn frames(actions: &[&[u32]]) -> Vec<u8> {
        actions
            .iter()
            .flat_map(|f| f.iter().flat_map(|a| a.to_le_bytes()))
            .collect()
    }

    fn f32s(bytes: &[u8]) -> Vec<f32> {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    #[test]
    fn the_pipe_writes_what_the_batch_computes_frame_by_frame() {
        let (b, steps) = (3usize, 60usize);
        let actions: Vec<Vec<u32>> = (0..steps)
            .map(|t| (0..b).map(|i| ((t * 7 + i * 3) % 20) as u32).collect())
            .collect();
        let refs: Vec<&[u32]> = actions.iter().map(Vec::as_slice).collect();
        let mut out = Vec::new();
        let n = serve_pipe(&mut batch(b), &mut frames(&refs).as_slice(), &mut out).unwrap();
        assert_eq!(n, steps as u64);

        let newline = out.iter().position(|&c| c == b'\n').unwrap();
        let header: serde_json::Value = serde_json::from_slice(&out[..newline]).unwrap();
        assert_eq!(header["protocol"], PROTOCOL);
        assert_eq!(header["num_envs"], b);
        let mut expect = batch(b);
        let d = expect.layout().dim;
        assert_eq!(header["obs_dim"], d);
        assert_eq!(header["num_actions"], 20);
        let mut rest = &out[newline + 1..];
        assert_eq!(f32s(&rest[..4 * b * d]), expect.obs());
        rest = &rest[4 * b * d..];
        let mut ended = 0;
        for a in &actions {
            expect.step(a).unwrap();
            let (obs, tail) = rest.split_at(4 * b * d);
            let (rewards, tail) = tail.split_at(4 * b);
            let (flags, tail) = tail.split_at(b);
            let (final_obs, tail) = tail.split_at(4 * b * d);
            rest = tail;
            assert_eq!(f32s(obs), expect.obs());
            assert_eq!(f32s(rewards), expect.rewards());
            for (i, &flag) in flags.iter().enumerate() {
                assert_eq!(flag & FLAG_TERMINATED != 0, expect.terminated()[i]);
                assert_eq!(flag & FLAG_TRUNCATED != 0, expect.truncated()[i]);
                if flag != 0 {
                    ended += 1;
                    assert_eq!(
                        f32s(final_obs)[i * d..(i + 1) * d],
                        expect.final_obs()[i * d..(i + 1) * d]
                    );
                }
            }
            let successes = expect.finished().iter().filter(|(_, s)| s.success).count();
            let flagged = flags.iter().filter(|&&f| f & FLAG_SUCCESS != 0).count();
            assert_eq!(successes, flagged);
        }
        assert!(rest.is_empty());
        assert!(ended > 0, "60 steps of 3 environments end some episodes");
    }

    #[test]
    fn bad_input_names_the_frame_and_what_was_wrong() {
        let mut out = Vec::new();
        let input = frames(&[&[0, 1], &[0, 99]]);
        let e = serve_pipe(&mut batch(2), &mut input.as_slice(), &mut out).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("frame 1") && text.contains("action 99"),
            "{text}"
        );

        let mut cut = frames(&[&[0, 1]]);
        cut.extend_from_slice(&[1, 0, 0]);
        let e = serve_pipe(&mut batch(2), &mut cut.as_slice(), &mut out).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("frame 1") && text.contains("3 of 8 bytes"),
            "{text}"
        );
    }
}
