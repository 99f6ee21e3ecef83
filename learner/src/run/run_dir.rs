//! The run directory's files besides checkpoints: `config.toml`, the
//! per-update and per-evaluation logs (`updates.jsonl`/`.csv`,
//! `evals.jsonl`/`.csv`, TensorBoard's `tb/`) and `summary.json`.

use std::io::Write as _;
use std::path::Path;

use dialnav_common::env::stats::EvalReport;
use serde::Serialize;

use crate::run::checkpoint::Best;
use crate::run::error::{Input, LearnerError, write_err};
use crate::run::tensorboard::EventWriter;
use crate::train::config::RunConfig;
use crate::train::update::UpdateStats;

/// `RUN_DIR/summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The method trained.
    pub method: String,
    /// Environment steps trained on.
    pub env_steps: u64,
    /// Whether the run reached `train.total_steps` (false: stopped early by
    /// SIGTERM or Ctrl-C; `--resume` goes on from `last/`).
    pub complete: bool,
    /// Updates done.
    pub updates: u64,
    /// Wall-clock seconds of training (all sessions of a resumed run).
    pub wall_seconds: f64,
    /// `env_steps / wall_seconds`.
    pub env_steps_per_second: f64,
    /// The best evaluation.
    pub best: Option<Best>,
    /// The run directory.
    pub run_dir: String,
    /// What wrote it and where.
    #[serde(flatten)]
    pub provenance: Provenance,
}

/// The build and the machine a summary came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Provenance {
    /// The dialnav version that wrote the summary.
    pub dialnav_version: String,
    /// The git commit the binary was built from (`learner --version`).
    pub revision: String,
    /// The CPU this session ran on ([`crate::train::device::this_cpu`]): its speed,
    /// and bf16's, depend on it.
    pub cpu: String,
}

impl Provenance {
    /// This binary on this machine.
    pub fn here() -> Self {
        Provenance {
            dialnav_version: dialnav_proto::build_info::VERSION.to_owned(),
            revision: dialnav_proto::build_info::REVISION.to_owned(),
            cpu: crate::train::device::this_cpu(),
        }
    }
}

/// One evaluation row of `evals.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRow<'a> {
    /// Environment steps at the evaluation.
    pub env_steps: u64,
    /// The policy version evaluated.
    pub policy_version: u64,
    /// The run's wall-clock seconds when the evaluation ended, earlier
    /// sessions of a resumed run included (time to a success rate is read
    /// from it).
    pub wall_seconds: f64,
    /// The evaluation.
    #[serde(flatten)]
    pub report: &'a EvalReport,
}

/// One update row of `updates.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateRow<'a> {
    /// Environment steps after the update.
    pub env_steps: u64,
    /// Training throughput of this session.
    pub env_steps_per_second: f64,
    /// Episodes that ended in the update's rollout.
    pub episodes: usize,
    /// Their success rate.
    pub rollout_success_rate: f64,
    /// What the update measured.
    #[serde(flatten)]
    pub stats: &'a UpdateStats,
}

/// Creates the run directory and writes the resolved `config.toml`.
pub fn prepare(run_dir: &Path, config: &RunConfig) -> Result<(), LearnerError> {
    std::fs::create_dir_all(run_dir).map_err(write_err(run_dir))?;
    let path = run_dir.join("config.toml");
    std::fs::write(&path, config.to_toml()).map_err(write_err(&path))
}

/// `run_dir/evals.jsonl`'s rows without their `wall_seconds`: what two
/// runs of one config and seed share (the tests of reproducibility compare
/// them).
pub fn evals_without_wall_time(run_dir: &Path) -> Result<Vec<serde_json::Value>, LearnerError> {
    let path = run_dir.join("evals.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| LearnerError::Invalid {
        input: Input::RunDir,
        message: format!("{}: {e}", path.display()),
    })?;
    text.lines()
        .enumerate()
        .map(|(n, line)| {
            let mut row: serde_json::Value =
                serde_json::from_str(line).map_err(|e| LearnerError::Invalid {
                    input: Input::RunDir,
                    message: format!("{} line {}: {e}", path.display(), n + 1),
                })?;
            if let Some(fields) = row.as_object_mut() {
                fields.remove("wall_seconds");
            }
            Ok(row)
        })
        .collect()
}

/// `run_dir` exists and holds at least one entry (a fresh run refuses it).
pub fn is_non_empty(run_dir: &Path) -> Result<bool, LearnerError> {
    match std::fs::read_dir(run_dir) {
        Ok(mut entries) => Ok(entries.next().is_some()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(source) => Err(LearnerError::Write {
            path: run_dir.to_path_buf(),
            source,
        }),
    }
}

/// What a run directory holds, as `--resume auto` sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunDirContents {
    /// Absent, or no entries: a fresh run starts there.
    Empty,
    /// `last/` or `last.prev/`: a run to continue.
    Checkpoint,
    /// Entries (their names, sorted) but no checkpoint: a run that never
    /// saved one, or someone else's files.
    NoCheckpoint(Vec<String>),
}

/// What `run_dir` holds (see [`RunDirContents`]).
pub fn contents(run_dir: &Path) -> Result<RunDirContents, LearnerError> {
    let entries = match std::fs::read_dir(run_dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(RunDirContents::Empty),
        Err(source) => {
            return Err(LearnerError::Write {
                path: run_dir.to_path_buf(),
                source,
            });
        }
    };
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| LearnerError::Write {
            path: run_dir.to_path_buf(),
            source,
        })?;
        names.push(entry.file_name().to_string_lossy().into_owned());
    }
    names.sort();
    Ok(if names.is_empty() {
        RunDirContents::Empty
    } else if names.iter().any(|n| n == "last" || n == "last.prev") {
        RunDirContents::Checkpoint
    } else {
        RunDirContents::NoCheckpoint(names)
    })
}

/// What `--overwrite` removes of an old run before a fresh one starts in its
/// directory: the checkpoints (with their previous and half-written copies)
/// and the summary, so nothing of the old run is taken for the new one's.
/// The logs are truncated when opened; `config.toml` is rewritten; other
/// files (the user's) are left alone.
pub const OLD_RUN_ENTRIES: [&str; 8] = [
    "best",
    "last",
    "best.prev",
    "last.prev",
    ".best.tmp",
    ".last.tmp",
    "summary.json",
    INIT_FROM_FILE,
];

/// The file that records a fresh run's starting weights (`--init-from`).
pub const INIT_FROM_FILE: &str = "init_from.json";

/// Where a run's starting weights came from (`RUN_DIR/init_from.json`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct InitFrom {
    /// The checkpoint directory read: as given, or its `.prev` copy where
    /// the given one failed its manifest.
    pub checkpoint: String,
    /// Env steps the checkpoint's run had trained for.
    pub env_steps: u64,
    /// The checkpoint's policy version (its updates).
    pub policy_version: u64,
}

/// Writes `RUN_DIR/init_from.json`.
pub fn write_init_from(run_dir: &Path, init: &InitFrom) -> Result<(), LearnerError> {
    let path = run_dir.join(INIT_FROM_FILE);
    let line = serde_json::to_string(init).expect("InitFrom serializes");
    std::fs::write(&path, format!("{line}\n")).map_err(write_err(&path))
}

/// Removes [`OLD_RUN_ENTRIES`] from `run_dir` (`--overwrite`).
pub fn clear_run(run_dir: &Path) -> Result<(), LearnerError> {
    for name in OLD_RUN_ENTRIES {
        let path = run_dir.join(name);
        let removed = match std::fs::symlink_metadata(&path) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&path),
            Ok(_) => std::fs::remove_file(&path),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e),
        };
        removed.map_err(write_err(&path))?;
    }
    Ok(())
}

/// Writes `summary.json` as one line and returns that line.
pub fn write_summary(run_dir: &Path, summary: &Summary) -> Result<String, LearnerError> {
    let path = run_dir.join("summary.json");
    // One line: the last line of the file is the JSON object.
    let line = serde_json::to_string(summary).expect("summaries serialize");
    std::fs::write(&path, format!("{line}\n")).map_err(write_err(&path))?;
    Ok(line)
}

/// Appends JSON lines, CSV rows and TensorBoard scalars of one table.
#[derive(Debug)]
pub struct Log {
    jsonl: std::fs::File,
    csv: std::fs::File,
    tb: EventWriter,
    /// The CSV's columns, from the first row written (`None` until then):
    /// every later row is written in that order, a column it lacks left
    /// empty and a key the header lacks left out (it stays in the JSONL),
    /// so the CSV stays aligned when a resumed run of an older build adds
    /// a field.
    columns: Option<Vec<String>>,
    jsonl_path: std::path::PathBuf,
}

impl Log {
    /// Opens `<name>.jsonl` and `<name>.csv` in `dir`, truncated, and a new
    /// TensorBoard event file in `dir/tb/` (tags `<tb_prefix>/<field>`): a
    /// fresh run's logs start empty. A resumed run passes the checkpoint's
    /// env steps: the rows up to that checkpoint are written back, those
    /// after it (by the session that stopped) are dropped, so a resumed
    /// run's logs read as a straight run's.
    pub fn open(
        dir: &Path,
        name: &str,
        tb_prefix: &'static str,
        resumed_at: Option<u64>,
    ) -> Result<Log, LearnerError> {
        let jsonl_path = dir.join(format!("{name}.jsonl"));
        let csv_path = dir.join(format!("{name}.csv"));
        let kept: Vec<serde_json::Value> = match resumed_at {
            Some(limit) if jsonl_path.exists() => std::fs::read_to_string(&jsonl_path)
                .map_err(write_err(&jsonl_path))?
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .filter(|v| v["env_steps"].as_u64().is_some_and(|n| n <= limit))
                .collect(),
            _ => Vec::new(),
        };
        let open = |p: &Path| {
            std::fs::OpenOptions::new()
                .create(true)
                .write(true)
                .truncate(true)
                .open(p)
                .map_err(write_err(p))
        };
        let mut log = Log {
            jsonl: open(&jsonl_path)?,
            csv: open(&csv_path)?,
            tb: EventWriter::create(dir, name, tb_prefix)?,
            columns: None,
            jsonl_path,
        };
        for row in &kept {
            log.write(row)?;
        }
        Ok(log)
    }

    /// Appends one row to both files and the table's TensorBoard events.
    pub fn write(&mut self, row: &impl Serialize) -> Result<(), LearnerError> {
        let value = serde_json::to_value(row).expect("rows serialize");
        self.write_row(&value)
            .map_err(write_err(&self.jsonl_path))?;
        self.tb.write_row(&value)
    }

    fn write_row(&mut self, value: &serde_json::Value) -> std::io::Result<()> {
        writeln!(self.jsonl, "{value}")?;
        let Some(map) = value.as_object() else {
            return Ok(());
        };
        let columns = match &self.columns {
            Some(columns) => columns,
            None => {
                let columns: Vec<String> = map.keys().cloned().collect();
                writeln!(self.csv, "{}", columns.join(","))?;
                self.columns.insert(columns)
            }
        };
        let cells: Vec<String> = columns
            .iter()
            .map(|k| {
                map.get(k)
                    .map_or_else(String::new, |v| v.to_string().trim_matches('"').to_owned())
            })
            .collect();
        writeln!(self.csv, "{}", cells.join(","))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_csv_keeps_the_first_rows_columns_when_later_rows_differ() {
        let dir = std::env::temp_dir().join(format!("dialnav-log-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut log = Log::open(&dir, "evals", "eval", None).unwrap();
        // As a run of an older build resumed by this one: its kept rows lack
        // a field the new rows have.
        log.write(&serde_json::json!({"env_steps": 1, "success_rate": 0.5}))
            .unwrap();
        log.write(&serde_json::json!({"env_steps": 2, "success_rate": 0.75, "wall_seconds": 9.0}))
            .unwrap();
        log.write(&serde_json::json!({"env_steps": 3})).unwrap();
        drop(log);
        let csv = std::fs::read_to_string(dir.join("evals.csv")).unwrap();
        assert_eq!(csv, "env_steps,success_rate\n1,0.5\n2,0.75\n3,\n");
        let jsonl = std::fs::read_to_string(dir.join("evals.jsonl")).unwrap();
        assert!(
            jsonl
                .lines()
                .nth(1)
                .unwrap()
                .contains("\"wall_seconds\":9.0"),
            "{jsonl}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
