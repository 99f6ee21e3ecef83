//! Checkpoints: a directory with the weights (`model.safetensors`), Adam's
//! moments (`optimizer.safetensors`), counters, generator states and the
//! rollout worker's snapshot (`state.json`), the run config (`config.toml`),
//! the domain (`domain.toml`) and `manifest.json`, the size and SHA-256 of
//! each of those five files. Written atomically: into a temporary directory
//! (`.<name>.tmp`), every file fsynced, the manifest last, then renamed into
//! place, the previous checkpoint kept as `<name>.prev`.
//!
//! Every read opens the checkpoint first ([`Checkpoint::open`]), which
//! checks the manifest once: a checkpoint whose files are
//! missing, truncated or altered falls back to `<name>.prev` (a warning
//! names what failed), and when both fail the error names both. A crash at
//! any point of a save leaves the new checkpoint or the previous one
//! loadable, never a mix (the unit tests stop a save after each of its
//! steps).
//!
//! Device-independent: tensors are written from CPU copies and loaded onto
//! whatever device the model and the optimizer live on, so a run trained on
//! a GPU resumes or evaluates on a CPU and the reverse.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::agent::rollout::WorkerSnapshot;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Device, Tensor};

use crate::train::config::RunConfig;
use crate::train::optim::Adam;

/// The format this code writes and reads. Format 2: each rollout
/// environment samples from its own env slot's stream (format 1 had one
/// generator per worker, so its episodes cannot continue exactly).
pub const FORMAT: u32 = 2;

/// Just the format of a `state.json`, read before the rest.
#[derive(Deserialize)]
struct FormatOnly {
    format: u32,
}

/// The best evaluation so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Best {
    /// Environment steps at that evaluation.
    pub env_steps: u64,
    /// Its success rate.
    pub success_rate: f64,
    /// Its mean episode length.
    pub episode_length: f64,
    /// Its proximity rate.
    pub proximity_rate: f64,
}

impl Best {
    /// Better by success rate, ties broken by shorter episodes.
    pub fn beats(&self, other: &Best) -> bool {
        self.success_rate > other.success_rate
            || (self.success_rate == other.success_rate
                && self.episode_length < other.episode_length)
    }
}

/// Counters and generator states of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// The checkpoint format.
    pub format: u32,
    /// Environment steps trained on.
    pub env_steps: u64,
    /// Updates done (= the policy version).
    pub updates: u64,
    /// Adam's step count.
    pub adam_steps: i64,
    /// The learner's minibatch generator.
    pub learner_rng: Xoshiro256PlusPlus,
    /// The local rollout worker, to continue its episodes exactly (absent
    /// for distributed runs, whose actors are stateless).
    pub worker: Option<WorkerSnapshot>,
    /// Wall-clock seconds trained before this checkpoint.
    pub wall_seconds: f64,
    /// The next evaluation is due at this many env steps.
    pub next_eval_at: u64,
    /// The best evaluation so far.
    pub best: Option<Best>,
    /// Whether the update computed in bf16 when this was written (what
    /// `ppo.bf16` resolved to on that machine; absent in checkpoints of
    /// older builds): a resume that resolves otherwise is warned of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bf16: Option<bool>,
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// File system trouble.
    #[error("checkpoint {}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Adam's saved moments do not fit the model's parameters.
    #[error("checkpoint {}: {source}", path.display())]
    Optimizer {
        /// `optimizer.safetensors`.
        path: PathBuf,
        /// Which moment does not fit.
        source: crate::train::optim::OptimStateError,
    },
    /// A file is not what this code wrote.
    #[error("checkpoint {}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn invalid(path: &Path, message: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// The files of a checkpoint the manifest covers, in writing order.
pub const FILES: [&str; 5] = [
    "model.safetensors",
    "optimizer.safetensors",
    "state.json",
    "config.toml",
    "domain.toml",
];

/// The manifest's name.
const MANIFEST: &str = "manifest.json";

/// One file's size and digest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDigest {
    bytes: u64,
    sha256: String,
}

/// `manifest.json`: each file's size and SHA-256.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    files: std::collections::BTreeMap<String, FileDigest>,
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn digest_of(path: &Path) -> Result<FileDigest, CheckpointError> {
    let bytes = fs::read(path).map_err(io(path))?;
    Ok(FileDigest {
        bytes: bytes.len() as u64,
        sha256: sha256_hex(&bytes),
    })
}

/// Test-only fault injection: a save stops (as if the process died) at
/// its `n`-th step — after a file's write, its fsync, a removal or a rename.
#[cfg(test)]
pub(crate) mod fault {
    use std::cell::Cell;

    thread_local! {
        static STOP_AT: Cell<Option<usize>> = const { Cell::new(None) };
        static STEPS: Cell<usize> = const { Cell::new(0) };
    }

    /// The next save on this thread stops after `n` steps (`None`: never).
    pub(crate) fn stop_after(n: Option<usize>) {
        STOP_AT.with(|s| s.set(n));
        STEPS.with(|s| s.set(0));
    }

    /// Steps taken since the last `stop_after`.
    pub(crate) fn steps() -> usize {
        STEPS.with(Cell::get)
    }

    pub(super) fn step(what: &str) -> Result<(), super::CheckpointError> {
        let n = STEPS.with(|s| {
            s.set(s.get() + 1);
            s.get()
        });
        if STOP_AT.with(Cell::get) == Some(n) {
            return Err(super::CheckpointError::Invalid {
                path: what.into(),
                message: format!("fault injected after step {n}"),
            });
        }
        Ok(())
    }
}

/// A step of a save, where the tests may stop it.
#[cfg(test)]
fn step(what: &str) -> Result<(), CheckpointError> {
    fault::step(what)
}

#[cfg(not(test))]
#[inline(always)]
fn step(_what: &str) -> Result<(), CheckpointError> {
    Ok(())
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    step("write")?;
    f.sync_all().map_err(io(path))?;
    step("fsync")
}

fn sync_file(path: &Path) -> Result<(), CheckpointError> {
    step("write")?;
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))?;
    step("fsync")
}

/// `dir`'s sibling named `<prefix><dir's name><suffix>`.
fn sibling(dir: &Path, prefix: &str, suffix: &str) -> PathBuf {
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("checkpoint");
    dir.with_file_name(format!("{prefix}{name}{suffix}"))
}

/// The temporary directory a save of `dir` writes into first.
fn tmp_dir(dir: &Path) -> PathBuf {
    sibling(dir, ".", ".tmp")
}

/// The previous checkpoint a save of `dir` keeps.
fn prev_dir(dir: &Path) -> PathBuf {
    sibling(dir, "", ".prev")
}

/// Removes what an interrupted save of `dir` left behind (its temporary
/// directory); returns whether there was any.
pub fn remove_leftovers(dir: &Path) -> Result<bool, CheckpointError> {
    let tmp = tmp_dir(dir);
    if !tmp.exists() {
        return Ok(false);
    }
    fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    Ok(true)
}

/// Writes a checkpoint to `dir` atomically, keeping the previous one as
/// `<dir>.prev`.
pub fn save(
    dir: &Path,
    model: &ActorCritic,
    opt: &Adam,
    state: &RunState,
    config: &RunConfig,
    domain_toml: &str,
) -> Result<(), CheckpointError> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    let tmp = tmp_dir(dir);
    let prev = prev_dir(dir);
    remove_leftovers(dir)?;
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let mut weights: Vec<(String, Tensor)> = model.var_store().variables().into_iter().collect();
    weights.sort_by(|a, b| a.0.cmp(&b.0));
    write_cpu_tensors(&tmp.join(FILES[0]), &weights)?;
    write_cpu_tensors(&tmp.join(FILES[1]), &opt.state_tensors())?;
    write_synced(
        &tmp.join(FILES[2]),
        &serde_json::to_vec(state).expect("run state serializes"),
    )?;
    write_synced(&tmp.join(FILES[3]), config.to_toml().as_bytes())?;
    write_synced(&tmp.join(FILES[4]), domain_toml.as_bytes())?;
    let mut files = std::collections::BTreeMap::new();
    for name in FILES {
        files.insert(name.to_owned(), digest_of(&tmp.join(name))?);
    }
    write_synced(
        &tmp.join(MANIFEST),
        &serde_json::to_vec_pretty(&Manifest { files }).expect("a manifest serializes"),
    )?;
    if dir.exists() {
        if prev.exists() {
            fs::remove_dir_all(&prev).map_err(io(&prev))?;
            step("remove prev")?;
        }
        fs::rename(dir, &prev).map_err(io(dir))?;
        step("rename to prev")?;
    }
    fs::rename(&tmp, dir).map_err(io(dir))?;
    step("rename into place")?;
    File::open(parent)
        .and_then(|d| d.sync_all())
        .map_err(io(parent))
}

fn format_error(state_path: &Path, format: u32) -> CheckpointError {
    invalid(
        state_path,
        format!(
            "format {format} (this build reads {FORMAT}; a run of another format cannot resume)"
        ),
    )
}

/// Why `dir` is not a checkpoint to trust: a missing or unreadable
/// manifest, a file missing, of another size or another digest.
fn verify(dir: &Path) -> Result<(), CheckpointError> {
    if !dir.is_dir() {
        return Err(CheckpointError::Io {
            path: dir.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such directory"),
        });
    }
    let path = dir.join(MANIFEST);
    if !path.exists() {
        // A checkpoint of format 1 had no manifest: name its format.
        let state_path = dir.join(FILES[2]);
        if let Ok(text) = fs::read(&state_path)
            && let Ok(FormatOnly { format }) = serde_json::from_slice(&text)
            && format != FORMAT
        {
            return Err(format_error(&state_path, format));
        }
        return Err(invalid(&path, "missing: not a checkpoint directory"));
    }
    let text = fs::read(&path).map_err(io(&path))?;
    let manifest: Manifest =
        serde_json::from_slice(&text).map_err(|e| invalid(&path, e.to_string()))?;
    for name in FILES {
        let file = dir.join(name);
        let Some(want) = manifest.files.get(name) else {
            return Err(invalid(&path, format!("does not list {name}")));
        };
        let got = digest_of(&file)?;
        if got.bytes != want.bytes {
            return Err(invalid(
                &file,
                format!(
                    "{} bytes, the manifest says {} (truncated or altered)",
                    got.bytes, want.bytes
                ),
            ));
        }
        if got.sha256 != want.sha256 {
            return Err(invalid(
                &file,
                "its SHA-256 differs from the manifest's (corrupt)",
            ));
        }
    }
    Ok(())
}

/// Writes `tensors` as safetensors from CPU copies (a no-op copy for CPU
/// tensors), fsynced.
fn write_cpu_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<(), CheckpointError> {
    let cpu: Vec<(&str, Tensor)> = tensors
        .iter()
        .map(|(n, t)| (n.as_str(), t.to_device(Device::Cpu).contiguous()))
        .collect();
    Tensor::write_safetensors(&cpu, path).map_err(|e| match e {
        // A full disk or a failing device is I/O (exit 1), not a bad file.
        tch::TchError::SafeTensorError {
            err: safetensors::SafeTensorError::IoError(source),
            ..
        } => CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        },
        e => invalid(path, e.to_string()),
    })?;
    sync_file(path)
}

/// A checkpoint opened for reading: the directory whose manifest held when
/// it was opened ([`Checkpoint::open`]), so the config, the weights, the
/// optimizer and the counters read from it come from one checkpoint and the
/// manifest is checked once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Checkpoint {
    dir: PathBuf,
}

impl Checkpoint {
    /// `dir` when its manifest holds, else the previous one (`<dir>.prev`:
    /// a crash between the two renames of a save, or a damaged `dir`) with
    /// a warning naming what failed; an error naming both when neither
    /// holds.
    pub fn open(dir: &Path) -> Result<Checkpoint, CheckpointError> {
        let first = match verify(dir) {
            Ok(()) => {
                return Ok(Checkpoint {
                    dir: dir.to_path_buf(),
                });
            }
            Err(e) => e,
        };
        let prev = prev_dir(dir);
        if !prev.exists() {
            return Err(first);
        }
        match verify(&prev) {
            Ok(()) => {
                tracing::warn!(checkpoint = %dir.display(), error = %first, fallback = %prev.display(), "checkpoint unusable; using the previous one");
                Ok(Checkpoint { dir: prev })
            }
            Err(second) => Err(invalid(
                dir,
                format!(
                    "unusable ({first}), and so is {} ({second})",
                    prev.display()
                ),
            )),
        }
    }

    /// The directory read: the one asked for, or its `.prev`.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// When it was written (its manifest's modification time).
    pub fn written_at(&self) -> Option<std::time::SystemTime> {
        fs::metadata(self.dir.join(MANIFEST)).ok()?.modified().ok()
    }

    /// The run config and domain text it was trained with.
    pub fn read_config(&self) -> Result<(RunConfig, String), CheckpointError> {
        let config_path = self.dir.join("config.toml");
        let text = fs::read_to_string(&config_path).map_err(io(&config_path))?;
        let config = RunConfig::from_toml_str(&text, &config_path.display().to_string())
            .map_err(|e| invalid(&config_path, e.to_string()))?;
        let domain_path = self.dir.join("domain.toml");
        let domain = fs::read_to_string(&domain_path).map_err(io(&domain_path))?;
        Ok((config, domain))
    }

    /// Loads the weights into `model`, on whatever device it lives on: the
    /// file's CPU tensors are copied to each variable's device.
    pub fn load_model(&self, model: &mut ActorCritic) -> Result<(), CheckpointError> {
        let path = self.dir.join("model.safetensors");
        if !path.exists() {
            return Err(invalid(&path, "missing: not a checkpoint directory"));
        }
        let tensors = Tensor::read_safetensors(&path).map_err(|e| invalid(&path, e.to_string()))?;
        let find = |name: &str| tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t);
        let vars = model.var_store().variables();
        for (name, var) in &vars {
            let Some(t) = find(name) else {
                return Err(invalid(&path, format!("lacks the weight `{name}`")));
            };
            if t.size() != var.size() {
                return Err(invalid(
                    &path,
                    format!(
                        "weight `{name}` has shape {:?}, the model {:?}",
                        t.size(),
                        var.size()
                    ),
                ));
            }
        }
        tch::no_grad(|| {
            for (name, var) in &vars {
                let src = find(name).expect("checked above");
                var.shallow_clone()
                    .copy_(&src.to_kind(var.kind()).to_device(var.device()));
            }
        });
        Ok(())
    }

    /// The run state alone (counters, generators), without the optimiser.
    pub fn read_state(&self) -> Result<RunState, CheckpointError> {
        let state_path = self.dir.join("state.json");
        let text = fs::read(&state_path).map_err(io(&state_path))?;
        let FormatOnly { format } =
            serde_json::from_slice(&text).map_err(|e| invalid(&state_path, e.to_string()))?;
        if format != FORMAT {
            return Err(format_error(&state_path, format));
        }
        serde_json::from_slice(&text).map_err(|e| invalid(&state_path, e.to_string()))
    }

    /// Loads Adam's moments (onto their parameters' device) and the run
    /// state.
    pub fn load_training(&self, opt: &mut Adam) -> Result<RunState, CheckpointError> {
        let state = self.read_state()?;
        let opt_path = self.dir.join("optimizer.safetensors");
        let tensors =
            Tensor::read_safetensors(&opt_path).map_err(|e| invalid(&opt_path, e.to_string()))?;
        opt.load_state(&tensors, state.adam_steps)
            .map_err(|source| CheckpointError::Optimizer {
                path: opt_path.clone(),
                source,
            })?;
        Ok(state)
    }
}

#[cfg(test)]
mod tests {
    use dialnav_common::env::domain::PAPER_DOMAIN_TOML;
    use rand::SeedableRng;

    use super::*;
    use crate::train::update::Learner;

    /// The devices this machine can test on: the CPU, and the first CUDA
    /// device where torch sees one.
    fn devices() -> Vec<Device> {
        let mut d = vec![Device::Cpu];
        if tch::Cuda::is_available() {
            d.push(Device::Cuda(0));
        }
        d
    }

    fn learner(config: &RunConfig, seed: u64, device: Device) -> Learner {
        Learner::new(&config.policy, &config.ppo, 79, 20, seed, device)
    }

    fn state() -> RunState {
        RunState {
            format: FORMAT,
            env_steps: 7,
            updates: 1,
            adam_steps: 3,
            learner_rng: Xoshiro256PlusPlus::seed_from_u64(1),
            worker: None,
            wall_seconds: 0.0,
            next_eval_at: 10,
            best: None,
            bf16: Some(false),
        }
    }

    /// A checkpoint holds CPU tensors whatever device the model was on, and
    /// loads onto whatever device the target lives on (CPU → CPU here; CPU
    /// ↔ CUDA too where a GPU is visible).
    #[test]
    fn a_checkpoint_loads_onto_any_device() {
        let mut config = RunConfig::default();
        config.policy.hidden = 16;
        config.policy.mlp_hidden = 8;
        let root = std::env::temp_dir().join(format!("dialnav-ckpt-dev-{}", std::process::id()));
        for from in devices() {
            let mut saved = learner(&config, 1, from);
            assert_eq!(saved.device(), from);
            // Non-zero moments: one Adam step on some loss.
            saved.optimizer_mut().zero_grad();
            let loss: Tensor = saved
                .model()
                .var_store()
                .variables()
                .values()
                .map(|v| v.square().sum(tch::Kind::Float))
                .fold(Tensor::zeros([], (tch::Kind::Float, from)), |a, b| a + b);
            loss.backward();
            saved.optimizer_mut().step();
            let dir = root.join(format!("{from:?}"));
            save(
                &dir,
                saved.model(),
                saved.optimizer(),
                &state(),
                &config,
                PAPER_DOMAIN_TOML,
            )
            .unwrap();
            for (_, t) in Tensor::read_safetensors(dir.join("optimizer.safetensors")).unwrap() {
                assert_eq!(t.device(), Device::Cpu);
            }
            for to in devices() {
                let mut loaded = learner(&config, 2, to);
                assert_ne!(loaded.model().to_flat(), saved.model().to_flat());
                let checkpoint = Checkpoint::open(&dir).unwrap();
                checkpoint.load_model(loaded.model_mut()).unwrap();
                let run = checkpoint.load_training(loaded.optimizer_mut()).unwrap();
                assert_eq!(run, state(), "{from:?} → {to:?}");
                assert_eq!(loaded.model().to_flat(), saved.model().to_flat());
                for (_, v) in loaded.model().var_store().variables() {
                    assert_eq!(v.device(), to, "{from:?} → {to:?}");
                }
                let (a, b) = (
                    saved.optimizer().state_tensors(),
                    loaded.optimizer().state_tensors(),
                );
                assert_eq!(a.len(), b.len());
                for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
                    assert_eq!(na, nb);
                    assert_eq!(tb.device(), to, "{nb}: {from:?} → {to:?}");
                    assert!(
                        ta.to_device(Device::Cpu).equal(&tb.to_device(Device::Cpu)),
                        "{na}: {from:?} → {to:?}"
                    );
                }
            }
        }
        let _ = fs::remove_dir_all(&root);
    }

    #[test]
    fn a_model_file_of_another_shape_is_refused_by_name() {
        let config = RunConfig::default();
        let small = {
            let mut c = config.clone();
            c.policy.hidden = 16;
            c
        };
        let dir = std::env::temp_dir().join(format!("dialnav-ckpt-shape-{}", std::process::id()));
        let l = learner(&small, 1, Device::Cpu);
        save(
            &dir,
            l.model(),
            l.optimizer(),
            &state(),
            &small,
            PAPER_DOMAIN_TOML,
        )
        .unwrap();
        let mut other = learner(&config, 1, Device::Cpu);
        let e = Checkpoint::open(&dir)
            .unwrap()
            .load_model(other.model_mut())
            .unwrap_err();
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(e.to_string().contains("has shape"), "{e}");
        let _ = fs::remove_dir_all(&dir);
    }

    /// A `state.json` of format 1 (one sampling generator per worker) is
    /// refused by its format, not by a field serde misses.
    #[test]
    fn a_state_of_another_format_is_refused_by_its_format() {
        let dir = std::env::temp_dir().join(format!("dialnav-ckpt-format-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let (config, l) = small(1);
        save(
            &dir,
            l.model(),
            l.optimizer(),
            &state(),
            &config,
            PAPER_DOMAIN_TOML,
        )
        .unwrap();
        assert_eq!(
            Checkpoint::open(&dir).unwrap().read_state().unwrap(),
            state()
        );
        // Format 1 had no manifest and one sampling generator per worker.
        fs::remove_file(dir.join("manifest.json")).unwrap();
        let mut old = serde_json::to_value(state()).unwrap();
        old["format"] = 1.into();
        old["worker"] = serde_json::json!({"rng": [1, 2, 3, 4]});
        fs::write(dir.join("state.json"), old.to_string()).unwrap();
        let e = Checkpoint::open(&dir)
            .and_then(|c| c.read_state())
            .unwrap_err();
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(
            e.to_string().contains("format 1 (this build reads 2"),
            "{e}"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    /// A small learner whose weights depend on `seed`.
    fn small(seed: u64) -> (RunConfig, Learner) {
        let mut config = RunConfig::default();
        config.policy.hidden = 16;
        config.policy.mlp_hidden = 8;
        let l = learner(&config, seed, Device::Cpu);
        (config, l)
    }

    fn state_at(env_steps: u64) -> RunState {
        RunState {
            env_steps,
            ..state()
        }
    }

    fn save_at(dir: &Path, seed: u64) {
        let (config, l) = small(seed);
        save(
            dir,
            l.model(),
            l.optimizer(),
            &state_at(seed),
            &config,
            PAPER_DOMAIN_TOML,
        )
        .unwrap();
    }

    /// The seed of the checkpoint `dir` resolves to, read back from both
    /// its state and its weights: they must agree (never a mix).
    fn loaded_seed(dir: &Path) -> u64 {
        let checkpoint = Checkpoint::open(dir).unwrap();
        let seed = checkpoint.read_state().unwrap().env_steps;
        let (_, mut l) = small(999);
        checkpoint.load_model(l.model_mut()).unwrap();
        assert_eq!(
            l.model().to_flat(),
            small(seed).1.model().to_flat(),
            "the weights are those of the state's save"
        );
        seed
    }

    fn flip_a_byte(path: &Path) {
        let mut bytes = fs::read(path).unwrap();
        let i = bytes.len() / 2;
        bytes[i] ^= 0x40;
        fs::write(path, bytes).unwrap();
    }

    #[test]
    fn a_damaged_last_falls_back_to_prev_and_two_damaged_ones_are_named() {
        let root = std::env::temp_dir().join(format!("dialnav-ckpt-digest-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        let last = root.join("last");
        for damage in ["flip", "truncate", "manifest", "missing"] {
            let _ = fs::remove_dir_all(&root);
            save_at(&last, 1);
            save_at(&last, 2);
            assert_eq!(loaded_seed(&last), 2);
            match damage {
                "flip" => flip_a_byte(&last.join("model.safetensors")),
                "truncate" => {
                    let f = fs::OpenOptions::new()
                        .write(true)
                        .open(last.join("optimizer.safetensors"))
                        .unwrap();
                    f.set_len(100).unwrap();
                }
                "manifest" => fs::remove_file(last.join("manifest.json")).unwrap(),
                _ => fs::remove_file(last.join("state.json")).unwrap(),
            }
            assert_eq!(loaded_seed(&last), 1, "{damage}: the previous checkpoint");
            let mut opt = small(1).1;
            Checkpoint::open(&last)
                .unwrap()
                .load_training(opt.optimizer_mut())
                .unwrap();
        }
        // Both damaged: an error naming both (bad input, exit 2).
        flip_a_byte(&root.join("last.prev").join("state.json"));
        let e = Checkpoint::open(&last)
            .and_then(|c| c.read_state())
            .unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(
            text.contains("last.prev") && text.contains("state.json") && text.contains("SHA-256"),
            "{text}"
        );
        assert_eq!(
            crate::run::error::LearnerError::Checkpoint(e).exit_code(),
            2
        );
        let _ = fs::remove_dir_all(&root);
    }

    /// A save stopped after each of its steps (every write, fsync, removal
    /// and rename) leaves a checkpoint that loads as the new save or as the
    /// previous one, never a mix; the next save or start removes what it
    /// left.
    #[test]
    fn a_save_stopped_at_any_step_leaves_the_new_or_the_previous_checkpoint() {
        let root = std::env::temp_dir().join(format!("dialnav-ckpt-crash-{}", std::process::id()));
        let last = root.join("last");
        let _ = fs::remove_dir_all(&root);
        save_at(&last, 1);
        save_at(&last, 2);
        fault::stop_after(None);
        save_at(&last, 3);
        let steps = fault::steps();
        assert!(steps >= 15, "{steps} steps in a save");
        let mut seen = std::collections::BTreeSet::new();
        for n in 1..=steps {
            let _ = fs::remove_dir_all(&root);
            save_at(&last, 1);
            save_at(&last, 2);
            fault::stop_after(Some(n));
            let (config, l) = small(3);
            let stopped = save(
                &last,
                l.model(),
                l.optimizer(),
                &state_at(3),
                &config,
                PAPER_DOMAIN_TOML,
            );
            fault::stop_after(None);
            assert!(stopped.is_err(), "step {n} of {steps} stops the save");
            let seed = loaded_seed(&last);
            assert!(
                seed == 2 || seed == 3,
                "step {n}: loaded the save of seed {seed}"
            );
            seen.insert(seed);
            remove_leftovers(&last).unwrap();
            assert!(!root.join(".last.tmp").exists());
            save_at(&last, 4);
            assert_eq!(
                loaded_seed(&last),
                4,
                "step {n}: a save after the crash works"
            );
        }
        assert_eq!(
            seen.into_iter().collect::<Vec<_>>(),
            vec![2, 3],
            "early stops keep the old, the last ones the new"
        );
        let _ = fs::remove_dir_all(&root);
    }
}
