//! TensorBoard scalars: every run directory's `tb/` holds event files that
//! TensorBoard (and sb3's, CleanRL's users' tooling) reads — `train/<field>`
//! for every number of an update row, `eval/<field>` for every number of an
//! evaluation row, at the row's `env_steps` as the step.
//!
//! The format is TensorBoard's documented one: a file whose name holds
//! `tfevents` (here `events.out.tfevents.<seconds>.dialnav.<table>`, one
//! per table) of TFRecord records (length as
//! little-endian u64, its masked CRC-32C, the bytes, their masked CRC-32C),
//! each an `Event` protobuf (tensorflow/core/util/event.proto) — the first
//! the file version `brain.Event:2`, then one per row with a `Summary` of
//! `simple_value`s. The messages below carry only the fields written, with
//! their numbers from that file; prost encodes them.
//!
//! No maintained Rust crate writes this (tensorboard-rs was last released in
//! 2022 on protobuf 2), so this module does, on prost and the `crc` crate.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::run::error::LearnerError;
use crate::run::error::write_err;

/// `tensorflow.Event`: the fields written.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    /// Seconds since the Unix epoch.
    #[prost(double, tag = "1")]
    wall_time: f64,
    /// The x value (env steps here).
    #[prost(int64, tag = "2")]
    step: i64,
    /// What the event holds.
    #[prost(oneof = "What", tags = "3, 5")]
    what: Option<What>,
}

/// `Event.what`.
#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    /// The file's first event: `brain.Event:2`.
    #[prost(string, tag = "3")]
    FileVersion(String),
    /// Scalars.
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with its `simple_value` (a oneof member in
/// TensorBoard's file, so written even when 0: `optional` here).
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// CRC-32C (Castagnoli), as TFRecord uses it.
const CRC32C: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// TFRecord's masked CRC-32C of `bytes`: the CRC rotated right by 15 bits
/// plus 0xa282ead8.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = CRC32C.checksum(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord record of `data`.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Seconds since the Unix epoch, now.
fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// One table's event file in `RUN_DIR/tb/`.
#[derive(Debug)]
pub struct EventWriter {
    file: std::fs::File,
    path: PathBuf,
    /// `train` or `eval`: the tags' first part.
    prefix: &'static str,
}

impl EventWriter {
    /// A new event file for `table` (`updates` or `evals`) in `dir/tb/`,
    /// whose tags start with `prefix`; this table's earlier event files
    /// there are removed first (the caller writes back the rows it keeps,
    /// as the JSON and CSV logs do).
    pub fn create(
        dir: &Path,
        table: &str,
        prefix: &'static str,
    ) -> Result<EventWriter, LearnerError> {
        let tb = dir.join("tb");
        std::fs::create_dir_all(&tb).map_err(write_err(&tb))?;
        let suffix = format!(".dialnav.{table}");
        for entry in std::fs::read_dir(&tb).map_err(write_err(&tb))? {
            let entry = entry.map_err(write_err(&tb))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with("events.out.tfevents.") && name.ends_with(&suffix) {
                std::fs::remove_file(entry.path()).map_err(write_err(&entry.path()))?;
            }
        }
        let wall = now();
        let path = tb.join(format!("events.out.tfevents.{}{suffix}", wall as u64));
        let file = std::fs::File::create(&path).map_err(write_err(&path))?;
        let mut writer = EventWriter { file, path, prefix };
        writer.write_event(&Event {
            wall_time: wall,
            step: 0,
            what: Some(What::FileVersion("brain.Event:2".into())),
        })?;
        Ok(writer)
    }

    /// One row's numbers as scalars `<prefix>/<field>` at step `row.env_steps`
    /// (which is not itself written); fields that are not numbers are skipped.
    pub fn write_row(&mut self, row: &serde_json::Value) -> Result<(), LearnerError> {
        let Some(fields) = row.as_object() else {
            return Ok(());
        };
        let step = fields
            .get("env_steps")
            .and_then(|v| v.as_i64())
            .unwrap_or(0);
        let value = fields
            .iter()
            .filter(|(k, _)| k.as_str() != "env_steps")
            .filter_map(|(k, v)| {
                v.as_f64().map(|x| SummaryValue {
                    tag: format!("{}/{k}", self.prefix),
                    simple_value: Some(x as f32),
                })
            })
            .collect();
        self.write_event(&Event {
            wall_time: now(),
            step,
            what: Some(What::Summary(Summary { value })),
        })
    }

    fn write_event(&mut self, event: &Event) -> Result<(), LearnerError> {
        let bytes = prost::Message::encode_to_vec(event);
        self.file
            .write_all(&record(&bytes))
            .and_then(|()| self.file.flush())
            .map_err(write_err(&self.path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CRC-32C's check value (RFC 3720's "123456789" → 0xe3069283), masked
    /// by hand: 0xe3069283 rotated right by 15 is 0x2507c60d, plus
    /// 0xa282ead8 is 0xc78ab0e5.
    #[test]
    fn masked_crc32c_by_hand() {
        assert_eq!(CRC32C.checksum(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc32c(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    fn a_record_frames_its_bytes() {
        let r = record(b"abc");
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
        assert_eq!(u64::from_le_bytes(r[..8].try_into().unwrap()), 3);
        assert_eq!(
            u32::from_le_bytes(r[8..12].try_into().unwrap()),
            masked_crc32c(&r[..8])
        );
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(
            u32::from_le_bytes(r[15..].try_into().unwrap()),
            masked_crc32c(b"abc")
        );
    }

    /// A zero is written (a oneof member in TensorBoard's schema), the step
    /// is the row's env steps, non-numbers are skipped; a new writer of a
    /// table removes that table's earlier files, not another table's.
    #[test]
    fn rows_become_scalars_and_a_table_has_one_file() {
        let dir = std::env::temp_dir().join(format!("dialnav-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = EventWriter::create(&dir, "updates", "train").unwrap();
        w.write_row(&serde_json::json!({"env_steps": 4096, "value_loss": 0.0, "method": "joint"}))
            .unwrap();
        let bytes = std::fs::read(&w.path).unwrap();
        let first_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let second = &bytes[16 + first_len..];
        let len = u64::from_le_bytes(second[..8].try_into().unwrap()) as usize;
        let event: Event = prost::Message::decode(&second[12..12 + len]).unwrap();
        assert_eq!(event.step, 4096);
        let Some(What::Summary(summary)) = event.what else {
            panic!("{event:?}")
        };
        assert_eq!(
            summary.value,
            vec![SummaryValue {
                tag: "train/value_loss".into(),
                simple_value: Some(0.0)
            }]
        );
        let encoded = prost::Message::encode_to_vec(&summary.value[0]);
        assert!(encoded.ends_with(&[0x15, 0, 0, 0, 0]), "{encoded:?}");
        // An earlier session's file of the same table goes; another table's stays.
        let earlier = dir.join("tb/events.out.tfevents.1.dialnav.updates");
        std::fs::rename(&w.path, &earlier).unwrap();
        EventWriter::create(&dir, "evals", "eval").unwrap();
        EventWriter::create(&dir, "updates", "train").unwrap();
        assert!(!earlier.exists());
        let mut names: Vec<String> = std::fs::read_dir(dir.join("tb"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names.len(), 2, "{names:?}");
        assert!(names[0].ends_with(".dialnav.evals") && names[1].ends_with(".dialnav.updates"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
