//! Local mode: one process, the learner on the calling thread and one
//! rollout worker on its own thread, talking through in-process channels —
//! the [`Transport`] the distributed mode implements over gRPC. Sync: each
//! rollout is collected with the current policy version, so a run with a
//! fixed seed is reproducible.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::Instant;

use dialnav_common::env::domain::Domain;
use dialnav_common::agent::model_agent::ModelAgent;
use dialnav_common::env::eval::evaluate;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::stats::EvalReport;
use dialnav_common::agent::policy::{ActorCritic, FlatWeights};
use dialnav_common::agent::rollout::{
    PolicyVersion, RolloutWorker, TrajectoryChunk, WorkerSnapshot, policy_actions,
};
use dialnav_common::env::sim::Sim;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use tch::Device;

use crate::LearnerError;
use crate::checkpoint::{self, Best, RunState};
use crate::config::{Method, RunConfig};
use crate::ppo::scheduled_value;
use crate::train::{Learner, UpdateStats};

/// The evaluation set learned policies are evaluated on during training.
pub const TRAINING_EVAL_SET: u64 = 0;

/// Why the transport failed.
#[derive(Debug, thiserror::Error)]
#[error("rollout transport: {0}")]
pub struct TransportError(pub String);

/// The engine's narrow interface to its rollout workers.
pub trait Transport {
    /// Makes `weights` the policy the workers act with from their next chunk.
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError>;
    /// The next rollout batch for an update, or `None` when the run should
    /// stop now (a shutdown request: the engine checkpoints and returns).
    fn next_chunk(&mut self) -> Result<Option<TrajectoryChunk>, TransportError>;
    /// The workers' state, when the transport can give it (local mode), for
    /// an exact resume.
    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError>;
}

/// What the engine reports as it goes (the distributed mode's Prometheus
/// metrics); every method defaults to doing nothing.
pub trait EngineObserver {
    /// The run starts at `env_steps` and `version` (non-zero when resumed).
    fn started(&self, _env_steps: u64, _version: PolicyVersion) {}
    /// An update on `chunk` finished; the run is at `env_steps`.
    fn updated(&self, _env_steps: u64, _chunk: &TrajectoryChunk, _stats: &UpdateStats, _sps: f64) {}
    /// An evaluation finished.
    fn evaluated(&self, _report: &EvalReport) {}
    /// `RUN_DIR/last` was written.
    fn checkpointed(&self) {}
}

/// Observes nothing (local mode).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoObserver;

impl EngineObserver for NoObserver {}

/// How the engine was started, for building its transport.
#[derive(Debug)]
pub struct EngineStart {
    /// The run's simulator.
    pub sim: Arc<Sim>,
    /// The policy input.
    pub kind: InputKind,
    /// The workers' state saved in the checkpoint (local mode only).
    pub worker: Option<WorkerSnapshot>,
    /// The run continues from a checkpoint.
    pub resumed: bool,
}

/// The engine's hooks besides the transport.
pub struct EngineHooks<'a> {
    /// Told of updates, evaluations and checkpoints.
    pub observer: &'a dyn EngineObserver,
    /// Also write `RUN_DIR/last` when this many seconds passed since the
    /// last one (besides every evaluation); `None`: only at evaluations.
    pub checkpoint_seconds: Option<f64>,
}

enum ToWorker {
    Weights(PolicyVersion, Arc<FlatWeights>),
    Snapshot,
}

enum FromWorker {
    Chunk(Box<TrajectoryChunk>),
    Snapshot(Box<WorkerSnapshot>),
    Failed(String),
}

/// One rollout worker on its own thread.
pub struct LocalTransport {
    to: Option<Sender<ToWorker>>,
    from: Receiver<FromWorker>,
    thread: Option<JoinHandle<()>>,
}

impl LocalTransport {
    /// Starts the worker thread with a worker built (on that thread) by `make`.
    pub fn spawn(
        make: impl FnOnce() -> Result<RolloutWorker, String> + Send + 'static,
    ) -> LocalTransport {
        let (to, rx) = channel::<ToWorker>();
        let (tx, from) = channel::<FromWorker>();
        let thread = std::thread::spawn(move || {
            let mut worker = match make() {
                Ok(w) => w,
                Err(e) => {
                    let _ = tx.send(FromWorker::Failed(e));
                    return;
                }
            };
            while let Ok(msg) = rx.recv() {
                let reply = match msg {
                    ToWorker::Weights(version, weights) => {
                        match worker.set_weights(version, &weights) {
                            Ok(()) => FromWorker::Chunk(Box::new(worker.collect())),
                            Err(e) => FromWorker::Failed(e),
                        }
                    }
                    ToWorker::Snapshot => FromWorker::Snapshot(Box::new(worker.snapshot())),
                };
                if tx.send(reply).is_err() {
                    return;
                }
            }
        });
        LocalTransport {
            to: Some(to),
            from,
            thread: Some(thread),
        }
    }

    fn send(&self, msg: ToWorker) -> Result<(), TransportError> {
        self.to
            .as_ref()
            .and_then(|to| to.send(msg).ok())
            .ok_or_else(|| TransportError("the rollout worker stopped".into()))
    }

    fn recv(&self) -> Result<FromWorker, TransportError> {
        match self.from.recv() {
            Ok(FromWorker::Failed(e)) => Err(TransportError(e)),
            Ok(m) => Ok(m),
            Err(_) => Err(TransportError("the rollout worker stopped".into())),
        }
    }
}

impl Transport for LocalTransport {
    fn publish(
        &mut self,
        version: PolicyVersion,
        weights: Arc<FlatWeights>,
    ) -> Result<(), TransportError> {
        self.send(ToWorker::Weights(version, weights))
    }

    fn next_chunk(&mut self) -> Result<Option<TrajectoryChunk>, TransportError> {
        match self.recv()? {
            FromWorker::Chunk(c) => Ok(Some(*c)),
            _ => Err(TransportError("expected a chunk".into())),
        }
    }

    fn snapshot(&mut self) -> Result<Option<WorkerSnapshot>, TransportError> {
        self.send(ToWorker::Snapshot)?;
        match self.recv()? {
            FromWorker::Snapshot(s) => Ok(Some(*s)),
            _ => Err(TransportError("expected a snapshot".into())),
        }
    }
}

impl Drop for LocalTransport {
    fn drop(&mut self) {
        self.to.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The input kind of a method.
pub fn input_kind(method: Method) -> InputKind {
    match method {
        Method::Joint => InputKind::Joint,
        Method::DpP => InputKind::DpP,
    }
}

/// `RUN_DIR/summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The method trained.
    pub method: String,
    /// Environment steps trained on.
    pub env_steps: u64,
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
}

/// One evaluation row of `evals.jsonl`.
#[derive(Debug, Clone, Serialize)]
struct EvalRow<'a> {
    env_steps: u64,
    policy_version: u64,
    #[serde(flatten)]
    report: &'a EvalReport,
}

/// One update row of `updates.jsonl`.
#[derive(Debug, Clone, Serialize)]
struct UpdateRow<'a> {
    env_steps: u64,
    env_steps_per_second: f64,
    episodes: usize,
    rollout_success_rate: f64,
    #[serde(flatten)]
    stats: &'a UpdateStats,
}

/// Appends JSON lines and CSV rows of one table.
struct Log {
    jsonl: std::fs::File,
    csv: std::fs::File,
    header: bool,
}

impl Log {
    /// Opens `<name>.jsonl` and `<name>.csv` in `dir` for appending. A
    /// resumed run passes the checkpoint's env steps: rows written after that
    /// checkpoint (by the session that stopped) are dropped, so a resumed
    /// run's logs read as a straight run's.
    fn open(dir: &Path, name: &str, resumed_at: Option<u64>) -> Result<Log, LearnerError> {
        let jsonl_path = dir.join(format!("{name}.jsonl"));
        let csv_path = dir.join(format!("{name}.csv"));
        let err = |p: &Path| {
            let p = p.to_path_buf();
            move |source| LearnerError::Write { path: p, source }
        };
        let kept: Vec<serde_json::Value> = match resumed_at {
            Some(limit) if jsonl_path.exists() => std::fs::read_to_string(&jsonl_path)
                .map_err(err(&jsonl_path))?
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .filter(|v| v["env_steps"].as_u64().is_some_and(|n| n <= limit))
                .collect(),
            _ => Vec::new(),
        };
        let fresh = resumed_at.is_none() || !jsonl_path.exists();
        let open = |p: &Path, truncate: bool| {
            let mut o = std::fs::OpenOptions::new();
            o.create(true);
            if truncate {
                o.write(true).truncate(true)
            } else {
                o.append(true)
            };
            o.open(p).map_err(err(p))
        };
        let truncate = !fresh;
        let mut log = Log {
            jsonl: open(&jsonl_path, truncate)?,
            csv: open(&csv_path, truncate)?,
            header: truncate
                || std::fs::metadata(&csv_path)
                    .map(|m| m.len() == 0)
                    .unwrap_or(true),
        };
        for row in &kept {
            log.write(row).map_err(err(&jsonl_path))?;
        }
        Ok(log)
    }

    fn write(&mut self, row: &impl Serialize) -> std::io::Result<()> {
        let value = serde_json::to_value(row).expect("rows serialize");
        writeln!(self.jsonl, "{value}")?;
        let serde_json::Value::Object(map) = value else {
            return Ok(());
        };
        if self.header {
            writeln!(
                self.csv,
                "{}",
                map.keys().cloned().collect::<Vec<_>>().join(",")
            )?;
            self.header = false;
        }
        let cells: Vec<String> = map
            .values()
            .map(|v| v.to_string().trim_matches('"').to_owned())
            .collect();
        writeln!(self.csv, "{}", cells.join(","))
    }
}

/// Evaluates `model` with the arg-max policy on `episodes` episodes of the
/// evaluation set.
pub fn evaluate_model(
    sim: &Sim,
    method: Method,
    model: ActorCritic,
    episodes: usize,
    eval_set: u64,
    name: &str,
) -> EvalReport {
    let mut agent = ModelAgent::new(model, sim, input_kind(method), true);
    EvalReport::from_episodes(name, &evaluate(sim, &mut agent, episodes, eval_set))
}

/// The width of the input `kind` on `sim`.
pub fn input_dim(kind: InputKind, sim: &Sim) -> usize {
    dialnav_common::env::input::InputLayout::new(kind, sim.actions(), sim.config().max_steps).dim
}

fn copy_model(model: &ActorCritic) -> ActorCritic {
    let mut copy = ActorCritic::new(
        model.config(),
        model.input_dim(),
        model.num_actions(),
        Device::Cpu,
    );
    copy.load_flat(&model.to_flat()).expect("same architecture");
    copy
}

/// What `learner local` needs besides the config.
#[derive(Debug, Clone)]
pub struct LocalOptions {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Continue from `RUN_DIR/last`.
    pub resume: bool,
    /// The domain's TOML text (recorded in checkpoints).
    pub domain_toml: String,
}

/// Trains in local mode until `config.train.total_steps`; writes the run
/// directory and returns the summary.
pub fn run_local(
    config: &RunConfig,
    opts: &LocalOptions,
    out: &mut impl std::io::Write,
) -> Result<Summary, LearnerError> {
    let (policy, ppo, seed) = (config.policy.clone(), config.ppo.clone(), config.train.seed);
    let make = move |start: EngineStart| {
        LocalTransport::spawn(move || {
            // One thread: batched inference over 32 environments gains
            // nothing from a second, and a second OpenMP team on this thread
            // contends with the update's (measured: the update took 3.0 s
            // instead of 1.35 s on 2 cores).
            tch::set_num_threads(1);
            match start.worker {
                Some(s) => RolloutWorker::restore(start.sim, &policy, s),
                None => Ok(RolloutWorker::new(
                    start.sim,
                    start.kind,
                    &policy,
                    ppo.num_envs,
                    ppo.n_steps,
                    seed,
                )),
            }
        })
    };
    let hooks = EngineHooks {
        observer: &NoObserver,
        checkpoint_seconds: None,
    };
    run_engine(config, opts, "local", make, &hooks, out)
}

/// The training engine both modes share: RecurrentPPO updates on the
/// transport's batches until `config.train.total_steps` (or until the
/// transport says stop), evaluations every `eval_interval`, best/last
/// checkpoints, logs and `summary.json`. `mode` names the mode in output.
pub fn run_engine<T: Transport>(
    config: &RunConfig,
    opts: &LocalOptions,
    mode: &str,
    make_transport: impl FnOnce(EngineStart) -> T,
    hooks: &EngineHooks<'_>,
    out: &mut impl std::io::Write,
) -> Result<Summary, LearnerError> {
    let method = config.train.method;
    let domain = Domain::from_toml_str(&opts.domain_toml, "domain")?;
    let sim = Arc::new(Sim::new(
        Arc::new(domain),
        config.env.clone(),
        "run config [env]",
    )?);
    tch::set_num_threads(config.ppo.torch_threads);
    let kind = input_kind(method);
    let dim = input_dim(kind, &sim);
    let num_actions = policy_actions(kind, &sim);
    let seed = config.train.seed;
    let run_dir = &opts.run_dir;
    let last_dir = run_dir.join("last");
    let write_err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LearnerError::Write { path, source }
    };

    let mut learner = Learner::new(&config.policy, &config.ppo, dim, num_actions, seed);
    let mut state = RunState {
        format: checkpoint::FORMAT,
        env_steps: 0,
        updates: 0,
        adam_steps: 0,
        learner_rng: learner.rng().clone(),
        worker: None,
        wall_seconds: 0.0,
        next_eval_at: config.train.eval_interval,
        best: None,
    };
    if opts.resume {
        checkpoint::load_model(&last_dir, learner.model_mut())?;
        state = checkpoint::load_training(&last_dir, learner.optimizer_mut())?;
        learner.restore_counters(PolicyVersion(state.updates), state.learner_rng.clone());
    } else if last_dir.exists() {
        return Err(LearnerError::Option {
            option: "--run-dir",
            message: format!(
                "{} already holds a run; pass --resume to continue it or choose another directory",
                run_dir.display()
            ),
        });
    }
    std::fs::create_dir_all(run_dir).map_err(write_err(run_dir))?;
    std::fs::write(run_dir.join("config.toml"), config.to_toml())
        .map_err(write_err(&run_dir.join("config.toml")))?;

    let mut transport = make_transport(EngineStart {
        sim: sim.clone(),
        kind,
        worker: state.worker.take(),
        resumed: opts.resume,
    });
    hooks.observer.started(state.env_steps, learner.version());

    let resumed_at = opts.resume.then_some(state.env_steps);
    let save = |dir: &Path, learner: &Learner, state: &RunState| {
        checkpoint::save(
            dir,
            learner.model(),
            learner.optimizer(),
            state,
            config,
            &opts.domain_toml,
        )
    };
    let mut updates_log = Log::open(run_dir, "updates", resumed_at)?;
    let mut evals_log = Log::open(run_dir, "evals", resumed_at)?;
    let total = config.train.total_steps;
    let progress = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} env steps ({per_sec}) {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    progress.set_position(state.env_steps.min(total));
    writeln!(
        out,
        "training {} in {mode} mode; run directory {}",
        method.name(),
        run_dir.display()
    )?;
    let session_start = Instant::now();
    let wall_before = state.wall_seconds;
    let started_steps = state.env_steps;

    // `RUN_DIR/last`: counters, RNG and the worker's state as of now.
    let save_last =
        |learner: &Learner, state: &mut RunState, transport: &mut T| -> Result<(), LearnerError> {
            state.wall_seconds = wall_before + session_start.elapsed().as_secs_f64();
            state.adam_steps = learner.optimizer().steps();
            state.learner_rng = learner.rng().clone();
            state.worker = transport.snapshot().map_err(LearnerError::Worker)?;
            save(&last_dir, learner, state)?;
            state.worker = None;
            hooks.observer.checkpointed();
            Ok(())
        };
    let mut last_checkpoint = Instant::now();
    let mut stopped = false;
    while state.env_steps < total {
        transport
            .publish(learner.version(), Arc::new(learner.model().to_flat()))
            .map_err(LearnerError::Worker)?;
        let Some(chunk) = transport.next_chunk().map_err(LearnerError::Worker)? else {
            stopped = true;
            break;
        };
        learner.optimizer_mut().set_learning_rate(scheduled_value(
            config.ppo.learning_rate,
            config.ppo.lr_schedule,
            state.env_steps,
            total,
        ));
        learner.set_ent_coef(scheduled_value(
            config.ppo.ent_coef,
            config.ppo.ent_schedule,
            state.env_steps,
            total,
        ));
        let stats = learner.update(&chunk);
        state.env_steps += chunk.env_steps;
        state.updates = learner.version().0;
        let elapsed = session_start.elapsed().as_secs_f64();
        let sps = (state.env_steps - started_steps) as f64 / elapsed.max(1e-9);
        let successes = chunk.episodes.iter().filter(|e| e.success).count();
        updates_log
            .write(&UpdateRow {
                env_steps: state.env_steps,
                env_steps_per_second: sps,
                episodes: chunk.episodes.len(),
                rollout_success_rate: successes as f64 / chunk.episodes.len().max(1) as f64,
                stats: &stats,
            })
            .map_err(write_err(&run_dir.join("updates.jsonl")))?;
        tracing::debug!(
            env_steps = state.env_steps,
            version = stats.policy_version,
            loss = stats.policy_loss,
            "update"
        );
        progress.set_position(state.env_steps.min(total));
        hooks.observer.updated(state.env_steps, &chunk, &stats, sps);

        let due = state.env_steps >= state.next_eval_at || state.env_steps >= total;
        if due {
            while state.next_eval_at <= state.env_steps {
                state.next_eval_at += config.train.eval_interval;
            }
            let report = evaluate_model(
                &sim,
                method,
                copy_model(learner.model()),
                config.train.eval_episodes,
                TRAINING_EVAL_SET,
                method.name(),
            );
            evals_log
                .write(&EvalRow {
                    env_steps: state.env_steps,
                    policy_version: learner.version().0,
                    report: &report,
                })
                .map_err(write_err(&run_dir.join("evals.jsonl")))?;
            progress.set_message(format!(
                "eval: success {:.2}, length {:.1}, proximity {:.2}",
                report.success_rate, report.episode_length, report.proximity_rate
            ));
            tracing::info!(
                env_steps = state.env_steps,
                success = report.success_rate,
                "evaluation"
            );
            let candidate = Best {
                env_steps: state.env_steps,
                success_rate: report.success_rate,
                episode_length: report.episode_length,
                proximity_rate: report.proximity_rate,
            };
            state.wall_seconds = wall_before + session_start.elapsed().as_secs_f64();
            state.adam_steps = learner.optimizer().steps();
            state.learner_rng = learner.rng().clone();
            state.worker = None;
            hooks.observer.evaluated(&report);
            if state.best.is_none_or(|b| candidate.beats(&b)) {
                state.best = Some(candidate);
                save(&run_dir.join("best"), &learner, &state)?;
            }
        }
        let timely = hooks
            .checkpoint_seconds
            .is_some_and(|s| last_checkpoint.elapsed().as_secs_f64() >= s);
        if due || timely {
            save_last(&learner, &mut state, &mut transport)?;
            last_checkpoint = Instant::now();
        }
    }
    if stopped {
        tracing::info!(
            env_steps = state.env_steps,
            "stop requested: final checkpoint"
        );
        save_last(&learner, &mut state, &mut transport)?;
    }
    progress.finish_and_clear();
    drop(transport);
    let wall_seconds = wall_before + session_start.elapsed().as_secs_f64();
    let summary = Summary {
        method: method.name().to_owned(),
        env_steps: state.env_steps,
        updates: state.updates,
        wall_seconds,
        env_steps_per_second: (state.env_steps - started_steps) as f64
            / session_start.elapsed().as_secs_f64().max(1e-9),
        best: state.best,
        run_dir: run_dir.display().to_string(),
    };
    let path = run_dir.join("summary.json");
    // One line: the last line of the file is the JSON object.
    let line = serde_json::to_string(&summary).expect("summaries serialize");
    std::fs::write(&path, format!("{line}\n")).map_err(write_err(&path))?;
    writeln!(out, "{line}")?;
    Ok(summary)
}

/// Loads a learned policy from a checkpoint directory (its own config and
/// domain), for `eval` and `transcript`.
pub fn load_policy(dir: &Path) -> Result<(RunConfig, Sim, ActorCritic), LearnerError> {
    let (config, domain_toml) = checkpoint::read_config(dir)?;
    let domain =
        Domain::from_toml_str(&domain_toml, &dir.join("domain.toml").display().to_string())?;
    let sim = Sim::new(
        Arc::new(domain),
        config.env.clone(),
        &dir.join("config.toml").display().to_string(),
    )?;
    let kind = input_kind(config.train.method);
    let dim = input_dim(kind, &sim);
    let mut model = ActorCritic::new(&config.policy, dim, policy_actions(kind, &sim), Device::Cpu);
    checkpoint::load_model(dir, &mut model)?;
    Ok((config, sim, model))
}
