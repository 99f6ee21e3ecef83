//! Checkpoints: a directory with the weights (`model.safetensors`), Adam's
//! moments (`optimizer.safetensors`), counters, generator states and the
//! rollout worker's snapshot (`state.json`), the run config (`config.toml`)
//! and the domain (`domain.toml`). Written atomically: into a temporary
//! directory, every file fsynced, then renamed into place, the previous
//! checkpoint kept as `<name>.prev`.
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
use tch::{Device, Tensor};

use crate::config::RunConfig;
use crate::optim::Adam;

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
        source: crate::optim::OptimStateError,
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

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

fn sync_file(path: &Path) -> Result<(), CheckpointError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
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
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("checkpoint");
    let parent = dir.parent().unwrap_or(Path::new("."));
    let tmp = parent.join(format!(".{name}.tmp"));
    let prev = parent.join(format!("{name}.prev"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let model_path = tmp.join("model.safetensors");
    let mut weights: Vec<(String, Tensor)> = model.var_store().variables().into_iter().collect();
    weights.sort_by(|a, b| a.0.cmp(&b.0));
    write_cpu_tensors(&model_path, &weights)?;
    let opt_path = tmp.join("optimizer.safetensors");
    write_cpu_tensors(&opt_path, &opt.state_tensors())?;
    write_synced(
        &tmp.join("state.json"),
        &serde_json::to_vec(state).expect("run state serializes"),
    )?;
    write_synced(&tmp.join("config.toml"), config.to_toml().as_bytes())?;
    write_synced(&tmp.join("domain.toml"), domain_toml.as_bytes())?;
    if dir.exists() {
        if prev.exists() {
            fs::remove_dir_all(&prev).map_err(io(&prev))?;
        }
        fs::rename(dir, &prev).map_err(io(dir))?;
    }
    fs::rename(&tmp, dir).map_err(io(dir))?;
    File::open(parent)
        .and_then(|d| d.sync_all())
        .map_err(io(parent))
}

/// Writes `tensors` as safetensors from CPU copies (a no-op copy for CPU
/// tensors), fsynced.
fn write_cpu_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<(), CheckpointError> {
    let cpu: Vec<(&str, Tensor)> = tensors
        .iter()
        .map(|(n, t)| (n.as_str(), t.to_device(Device::Cpu).contiguous()))
        .collect();
    Tensor::write_safetensors(&cpu, path).map_err(|e| invalid(path, e.to_string()))?;
    sync_file(path)
}

/// The directory to read a checkpoint from: `dir`, or, when a crash
/// interrupted a rotation after the old checkpoint moved aside and before
/// the new one moved in, the previous one (`<dir>.prev`).
pub fn resolve(dir: &Path) -> PathBuf {
    if dir.join("model.safetensors").exists() {
        return dir.to_path_buf();
    }
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("checkpoint");
    let prev = dir.with_file_name(format!("{name}.prev"));
    if !dir.exists() && prev.join("model.safetensors").exists() {
        tracing::warn!(checkpoint = %dir.display(), fallback = %prev.display(), "checkpoint missing; using the previous one");
        return prev;
    }
    dir.to_path_buf()
}

/// The run config and domain text a checkpoint was trained with.
pub fn read_config(dir: &Path) -> Result<(RunConfig, String), CheckpointError> {
    let dir = &resolve(dir);
    let config_path = dir.join("config.toml");
    let text = fs::read_to_string(&config_path).map_err(io(&config_path))?;
    let config = RunConfig::from_toml_str(&text, &config_path.display().to_string())
        .map_err(|e| invalid(&config_path, e.to_string()))?;
    let domain_path = dir.join("domain.toml");
    let domain = fs::read_to_string(&domain_path).map_err(io(&domain_path))?;
    Ok((config, domain))
}

/// Loads the weights into `model`, on whatever device it lives on: the
/// file's CPU tensors are copied to each variable's device.
pub fn load_model(dir: &Path, model: &mut ActorCritic) -> Result<(), CheckpointError> {
    let dir = &resolve(dir);
    let path = dir.join("model.safetensors");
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
pub fn read_state(dir: &Path) -> Result<RunState, CheckpointError> {
    let dir = &resolve(dir);
    let state_path = dir.join("state.json");
    let text = fs::read(&state_path).map_err(io(&state_path))?;
    let FormatOnly { format } =
        serde_json::from_slice(&text).map_err(|e| invalid(&state_path, e.to_string()))?;
    if format != FORMAT {
        return Err(invalid(
            &state_path,
            format!(
                "format {format} (this build reads {FORMAT}; a run of another format cannot resume)"
            ),
        ));
    }
    serde_json::from_slice(&text).map_err(|e| invalid(&state_path, e.to_string()))
}

/// Loads Adam's moments (onto their parameters' device) and the run state.
pub fn load_training(dir: &Path, opt: &mut Adam) -> Result<RunState, CheckpointError> {
    let state = read_state(dir)?;
    let dir = &resolve(dir);
    let opt_path = dir.join("optimizer.safetensors");
    let tensors =
        Tensor::read_safetensors(&opt_path).map_err(|e| invalid(&opt_path, e.to_string()))?;
    opt.load_state(&tensors, state.adam_steps)
        .map_err(|source| CheckpointError::Optimizer {
            path: opt_path.clone(),
            source,
        })?;
    Ok(state)
}

#[cfg(test)]
mod tests {
    use dialnav_common::env::domain::PAPER_DOMAIN_TOML;
    use rand::SeedableRng;

    use super::*;
    use crate::train::Learner;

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
        }
    }

    /// A checkpoint holds CPU tensors whatever device the model was on, and
    /// loads onto whatever device the target lives on (CPU → CPU here; CPU
    /// ↔ CUDA too where a GPU is visible).
    #[test]
    fn a_checkpoint_loads_onto_any_device() {
        let mut config = RunConfig::default();
        config.policy.lstm_hidden = 16;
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
                load_model(&dir, loaded.model_mut()).unwrap();
                let run = load_training(&dir, loaded.optimizer_mut()).unwrap();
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
            c.policy.lstm_hidden = 16;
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
        let e = load_model(&dir, other.model_mut()).unwrap_err();
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(e.to_string().contains("has shape"), "{e}");
        let _ = fs::remove_dir_all(&dir);
    }

    /// A `state.json` of format 1 (one sampling generator per worker) is
    /// refused by its format, not by a field serde misses.
    #[test]
    fn a_state_of_another_format_is_refused_by_its_format() {
        let dir = std::env::temp_dir().join(format!("dialnav-ckpt-format-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let mut old = serde_json::to_value(state()).unwrap();
        old["format"] = 1.into();
        old["worker"] = serde_json::json!({"rng": [1, 2, 3, 4]});
        fs::write(dir.join("state.json"), old.to_string()).unwrap();
        let e = read_state(&dir).unwrap_err();
        assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
        assert!(
            e.to_string().contains("format 1 (this build reads 2"),
            "{e}"
        );
        fs::write(
            dir.join("state.json"),
            serde_json::to_vec(&state()).unwrap(),
        )
        .unwrap();
        assert_eq!(read_state(&dir).unwrap(), state());
        let _ = fs::remove_dir_all(&dir);
    }
}
