//! The training engine both modes share: RecurrentPPO updates on the
//! batches a [`Transport`] delivers, evaluations every `eval_interval`,
//! best/last checkpoints, the run directory's logs and `summary.json`.
//!
//! The engine is an [`Engine`] whose steps are methods — [`Engine::start`]
//! (fresh or resumed), [`Engine::collect`], [`Engine::update`],
//! [`Engine::evaluate`], [`Engine::checkpoint`], [`Engine::finish`] — and
//! [`run_engine`] is the loop over them. It never learns which transport it
//! has: local mode's worker thread and serve's gRPC intake look the same.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use dialnav_common::agent::rollout::{PolicyVersion, TrajectoryChunk, WorkerSnapshot};
use dialnav_common::env::domain::Domain;
use dialnav_common::env::input::RunShape;
use dialnav_common::env::sim::Sim;
use dialnav_common::env::stats::EvalReport;
use indicatif::{ProgressBar, ProgressStyle};
use tch::Device;

use crate::run::checkpoint::{self, Best, Checkpoint, RunState};
use crate::run::error::LearnerError;
use crate::run::learned::{TRAINING_EVAL_SET, evaluate_model};
use crate::run::run_dir::{self, EvalRow, Log, Provenance, Summary, UpdateRow};
use crate::run::transport::Transport;
use crate::train::config::RunConfig;
use crate::train::device::device_name;
use crate::train::ppo::{precision_name, scheduled_value};
use crate::train::update::{Learner, UpdateStats};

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

/// What a training run needs besides its config, in either mode.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Continue the run of this checkpoint (`RUN_DIR/last`, opened once:
    /// its manifest checked where the run was resolved); `None`: a fresh
    /// run.
    pub resume: Option<Checkpoint>,
    /// A fresh run into a non-empty run directory: start over there (the
    /// old checkpoints and `summary.json` are removed, the logs truncated)
    /// instead of refusing it. Ignored on resume (the command line refuses
    /// both).
    pub overwrite: bool,
    /// The domain's TOML text (recorded in checkpoints).
    pub domain_toml: String,
    /// Where the model, its update and Adam's moments live (`--device`,
    /// resolved). Weights still leave the engine as CPU `FlatWeights`,
    /// checkpoints hold CPU tensors, evaluation runs on a CPU copy.
    pub device: Device,
    /// A fresh run's starting weights: the policy of this checkpoint
    /// directory (`--init-from`); `None`: the seed's initialisation.
    /// Ignored on resume.
    pub init_from: Option<PathBuf>,
}

impl RunOptions {
    /// The run's simulator: its domain with the config's `[env]`.
    pub fn sim(&self, config: &RunConfig) -> Result<Arc<Sim>, LearnerError> {
        let domain = Domain::from_toml_str(&self.domain_toml, "domain")?;
        Ok(Arc::new(Sim::new(
            Arc::new(domain),
            config.env.clone(),
            "run config [env]",
        )?))
    }
}

/// Loads the policy of the checkpoint `source` into a fresh run's `learner`
/// (`--init-from`), once its method and `[policy]` are the run's; the
/// weights' names and shapes are checked by the loader (another domain's
/// input width or action count is refused there). `source` is resolved
/// once (to `<source>.prev` where `source` fails its manifest), so the
/// config, the weights and the recorded counters come from one checkpoint.
fn init_from(
    source: &Path,
    config: &RunConfig,
    learner: &mut Learner,
) -> Result<run_dir::InitFrom, LearnerError> {
    let refused = |message: String| LearnerError::InitFrom {
        checkpoint: source.to_path_buf(),
        message,
    };
    let opened = Checkpoint::open(source).map_err(|e| refused(e.to_string()))?;
    let (trained, _) = opened.read_config().map_err(|e| refused(e.to_string()))?;
    if trained.train.method != config.train.method {
        return Err(refused(format!(
            "the checkpoint is a {} policy, this run trains {}",
            trained.train.method.name(),
            config.train.method.name()
        )));
    }
    if trained.policy != config.policy {
        return Err(refused(format!(
            "the checkpoint's [policy] ({:?}) differs from this run's ({:?}): the networks would not match",
            trained.policy, config.policy
        )));
    }
    opened
        .load_model(learner.model_mut())
        .map_err(|e| refused(e.to_string()))?;
    let state = opened.read_state().map_err(|e| refused(e.to_string()))?;
    let dir = opened.dir();
    tracing::info!(checkpoint = %dir.display(), env_steps = state.env_steps, "initialised from a checkpoint");
    Ok(run_dir::InitFrom {
        checkpoint: dir.display().to_string(),
        env_steps: state.env_steps,
        policy_version: state.updates,
    })
}

/// A fresh run's counters and schedule.
fn fresh_state(config: &RunConfig, learner: &Learner) -> RunState {
    RunState {
        format: checkpoint::FORMAT,
        env_steps: 0,
        updates: 0,
        adam_steps: 0,
        learner_rng: learner.rng().clone(),
        worker: None,
        wall_seconds: 0.0,
        next_eval_at: config.train.eval_interval,
        best: None,
        bf16: None,
    }
}

/// Removes what saves the last process did not finish (a crash, a full
/// disk) left: their temporary directories are never read.
fn remove_unfinished_saves(run_dir: &Path) -> Result<(), LearnerError> {
    for name in ["last", "best"] {
        if checkpoint::remove_leftovers(&run_dir.join(name))? {
            tracing::warn!(checkpoint = %run_dir.join(name).display(), "removed the temporary directory of an unfinished save");
        }
    }
    Ok(())
}

/// The run in `last_dir` loaded into `learner`: weights, Adam's moments,
/// counters; its state.
fn resume(last: &Checkpoint, learner: &mut Learner) -> Result<RunState, LearnerError> {
    last.load_model(learner.model_mut())?;
    let state = last.load_training(learner.optimizer_mut())?;
    let now = learner.model().bf16();
    if let Some(before) = state.bf16
        && before != now
    {
        tracing::warn!(
            before = precision_name(before),
            now = precision_name(now),
            "the update's precision differs from the checkpoint's (ppo.bf16 = \"auto\" resolves by this machine's CPU): the resumed run is not the one a single machine would give"
        );
    }
    learner.restore_counters(PolicyVersion(state.updates), state.learner_rng.clone());
    Ok(state)
}

/// A fresh run's start in its directory: refused where the directory holds
/// another run (unless `opts.overwrite`); the starting weights of
/// `opts.init_from` loaded, then an overwritten run's files removed.
fn begin_fresh(
    config: &RunConfig,
    opts: &RunOptions,
    learner: &mut Learner,
) -> Result<Option<run_dir::InitFrom>, LearnerError> {
    let run_dir = &opts.run_dir;
    if !opts.overwrite && run_dir::is_non_empty(run_dir)? {
        return Err(LearnerError::RunDirNotEmpty {
            dir: run_dir.clone(),
        });
    }
    // Read before an overwrite clears anything: a refused checkpoint leaves
    // the old run as it was, and one inside the run directory
    // (`RUN_DIR/best`) is read before it is removed.
    let init = match &opts.init_from {
        Some(source) => Some(init_from(source, config, learner)?),
        None => None,
    };
    if opts.overwrite {
        run_dir::clear_run(run_dir)?;
    }
    Ok(init)
}

/// The progress bar of a run of `total` env steps, at `at`.
fn progress_bar(total: u64, at: u64) -> ProgressBar {
    let progress = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} env steps ({per_sec}) {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    progress.set_position(at.min(total));
    progress
}

/// How the engine was started, for building its transport.
#[derive(Debug)]
pub struct EngineStart {
    /// The run's simulator.
    pub sim: Arc<Sim>,
    /// The policy's input and action sizes.
    pub shape: RunShape,
    /// The workers' state saved in the checkpoint (local mode only).
    pub worker: Option<WorkerSnapshot>,
}

/// The engine's hooks besides the transport.
pub struct EngineHooks<'a> {
    /// Told of updates, evaluations and checkpoints.
    pub observer: &'a dyn EngineObserver,
    /// Also write `RUN_DIR/last` when this many seconds passed since the
    /// last one (besides every evaluation); `None`: only at evaluations.
    pub checkpoint_seconds: Option<f64>,
}

/// A training run in progress.
pub struct Engine<'a, T: Transport> {
    config: &'a RunConfig,
    opts: &'a RunOptions,
    hooks: &'a EngineHooks<'a>,
    /// What the evaluations play: the run's simulator, or on
    /// `train.eval_houses` when it holds houses out.
    eval_sim: Arc<Sim>,
    learner: Learner,
    state: RunState,
    transport: T,
    updates_log: Log,
    evals_log: Log,
    progress: ProgressBar,
    session_start: Instant,
    /// Wall-clock seconds of the sessions before this one.
    wall_before: f64,
    /// Env steps at the start of this session.
    started_steps: u64,
    last_checkpoint: Instant,
    /// The env steps `RUN_DIR/last` was last written at, this session.
    checkpointed_at: Option<u64>,
}

impl<'a, T: Transport> Engine<'a, T> {
    /// Starts a run on `sim`: a fresh one (refused where the run directory
    /// exists and is not empty, unless `opts.overwrite`: then the old run's
    /// checkpoints and summary are removed and the logs start empty) or,
    /// with `opts.resume`, the run of that checkpoint;
    /// writes `config.toml`, builds the transport, opens the logs. `mode`
    /// names the mode in output.
    pub fn start(
        config: &'a RunConfig,
        opts: &'a RunOptions,
        sim: Arc<Sim>,
        mode: &str,
        make_transport: impl FnOnce(EngineStart) -> T,
        hooks: &'a EngineHooks<'a>,
        out: &mut impl std::io::Write,
    ) -> Result<Engine<'a, T>, LearnerError> {
        let method = config.train.method;
        tch::set_num_threads(config.ppo.threads_per_pass());
        let shape = RunShape::new(method.input_kind(), &sim);
        let eval_sim = if config.train.eval_houses.is_empty() {
            sim.clone()
        } else {
            Arc::new(Sim::new(
                sim.domain_arc(),
                config.eval_env(),
                "run config [train] eval_houses",
            )?)
        };
        let run_dir = &opts.run_dir;
        let mut learner = Learner::new(
            &config.policy,
            &config.ppo,
            shape.input_dim,
            shape.num_actions,
            config.train.seed,
            opts.device,
        );
        remove_unfinished_saves(run_dir)?;
        let (mut state, init) = if let Some(last) = &opts.resume {
            (resume(last, &mut learner)?, None)
        } else {
            let fresh = fresh_state(config, &learner);
            (fresh, begin_fresh(config, opts, &mut learner)?)
        };
        run_dir::prepare(run_dir, config)?;
        if let Some(init) = &init {
            run_dir::write_init_from(run_dir, init)?;
        }

        let transport = make_transport(EngineStart {
            sim: sim.clone(),
            shape,
            worker: state.worker.take(),
        });
        hooks.observer.started(state.env_steps, learner.version());

        let resumed_at = opts.resume.is_some().then_some(state.env_steps);
        let updates_log = Log::open(run_dir, "updates", "train", resumed_at)?;
        let evals_log = Log::open(run_dir, "evals", "eval", resumed_at)?;
        let progress = progress_bar(config.train.total_steps, state.env_steps);
        let device = device_name(opts.device);
        let precision = precision_name(learner.model().bf16());
        tracing::info!(method = method.name(), mode, device = %device, precision, "training");
        writeln!(
            out,
            "training {} in {mode} mode on {device} ({precision} update); run directory {}",
            method.name(),
            run_dir.display()
        )?;
        Ok(Engine {
            config,
            opts,
            hooks,
            eval_sim,
            wall_before: state.wall_seconds,
            started_steps: state.env_steps,
            learner,
            state,
            transport,
            updates_log,
            evals_log,
            progress,
            session_start: Instant::now(),
            last_checkpoint: Instant::now(),
            checkpointed_at: None,
        })
    }

    /// The run has reached `train.total_steps`.
    pub fn done(&self) -> bool {
        self.state.env_steps >= self.config.train.total_steps
    }

    /// Publishes the current policy and takes the next rollout batch from
    /// the transport; `None` when a stop was requested.
    pub fn collect(&mut self) -> Result<Option<TrajectoryChunk>, LearnerError> {
        let weights = Arc::new(self.learner.model().to_flat());
        self.transport.publish(self.learner.version(), weights)?;
        Ok(self.transport.next_chunk()?)
    }

    /// One RecurrentPPO update on `chunk` at the scheduled learning rate and
    /// entropy weight; logs the update's row.
    pub fn update(&mut self, chunk: &TrajectoryChunk) -> Result<(), LearnerError> {
        let (ppo, total) = (&self.config.ppo, self.config.train.total_steps);
        let at = self.state.env_steps;
        self.learner
            .optimizer_mut()
            .set_learning_rate(scheduled_value(
                ppo.learning_rate,
                ppo.lr_schedule,
                at,
                total,
            ));
        self.learner
            .set_ent_coef(scheduled_value(ppo.ent_coef, ppo.ent_schedule, at, total));
        let stats = self.learner.update(chunk);
        self.state.env_steps += chunk.env_steps;
        self.state.updates = self.learner.version().0;
        let elapsed = self.session_start.elapsed().as_secs_f64();
        let sps = (self.state.env_steps - self.started_steps) as f64 / elapsed.max(1e-9);
        let successes = chunk.episodes.iter().filter(|e| e.success).count();
        self.updates_log.write(&UpdateRow {
            env_steps: self.state.env_steps,
            env_steps_per_second: sps,
            episodes: chunk.episodes.len(),
            rollout_success_rate: successes as f64 / chunk.episodes.len().max(1) as f64,
            stats: &stats,
        })?;
        tracing::debug!(
            env_steps = self.state.env_steps,
            version = stats.policy_version,
            loss = stats.policy_loss,
            "update"
        );
        self.progress.set_position(self.state.env_steps.min(total));
        self.hooks
            .observer
            .updated(self.state.env_steps, chunk, &stats, sps);
        Ok(())
    }

    /// An evaluation is due: `eval_interval` passed, or the run is done.
    pub fn evaluation_due(&self) -> bool {
        self.state.env_steps >= self.state.next_eval_at || self.done()
    }

    /// `RUN_DIR/last` is due by time (`checkpoint_seconds`).
    pub fn checkpoint_due(&self) -> bool {
        self.hooks
            .checkpoint_seconds
            .is_some_and(|s| self.last_checkpoint.elapsed().as_secs_f64() >= s)
    }

    /// Evaluates the current policy (arg-max, `eval_episodes` episodes of
    /// the training evaluation set), logs it and writes `RUN_DIR/best` when
    /// it beats the best so far.
    pub fn evaluate(&mut self) -> Result<(), LearnerError> {
        let (train, state) = (&self.config.train, &mut self.state);
        while state.next_eval_at <= state.env_steps {
            state.next_eval_at += train.eval_interval;
        }
        let method = train.method;
        let report = evaluate_model(
            &self.eval_sim,
            method,
            self.learner.model().cpu_copy(),
            train.eval_episodes,
            TRAINING_EVAL_SET,
            method.name(),
        );
        self.evals_log.write(&EvalRow {
            env_steps: self.state.env_steps,
            policy_version: self.learner.version().0,
            wall_seconds: self.wall_seconds(),
            report: &report,
        })?;
        self.progress.set_message(format!(
            "eval: success {:.2}, length {:.1}, proximity {:.2}",
            report.success_rate, report.episode_length, report.proximity_rate
        ));
        tracing::info!(
            env_steps = self.state.env_steps,
            success = report.success_rate,
            "evaluation"
        );
        let candidate = Best {
            env_steps: self.state.env_steps,
            success_rate: report.success_rate,
            episode_length: report.episode_length,
            proximity_rate: report.proximity_rate,
        };
        self.record_counters();
        self.state.worker = None;
        self.hooks.observer.evaluated(&report);
        if self.state.best.is_none_or(|b| candidate.beats(&b)) {
            self.state.best = Some(candidate);
            self.save(&self.opts.run_dir.join("best"))?;
        }
        Ok(())
    }

    /// Writes `RUN_DIR/last`: weights, optimizer, counters, generators and
    /// the workers' state as of now.
    pub fn checkpoint(&mut self) -> Result<(), LearnerError> {
        self.record_counters();
        self.state.worker = self.transport.snapshot()?;
        self.save(&self.opts.run_dir.join("last"))?;
        self.state.worker = None;
        self.hooks.observer.checkpointed();
        self.last_checkpoint = Instant::now();
        self.checkpointed_at = Some(self.state.env_steps);
        Ok(())
    }

    /// Ends the run: closes the transport, writes `summary.json` and prints
    /// it as the output's last line.
    pub fn finish(self, out: &mut impl std::io::Write) -> Result<Summary, LearnerError> {
        self.progress.finish_and_clear();
        let (complete, wall_seconds) = (self.done(), self.wall_seconds());
        drop(self.transport);
        let session = self.session_start.elapsed().as_secs_f64();
        let summary = Summary {
            method: self.config.train.method.name().to_owned(),
            env_steps: self.state.env_steps,
            complete,
            updates: self.state.updates,
            wall_seconds,
            env_steps_per_second: (self.state.env_steps - self.started_steps) as f64
                / session.max(1e-9),
            best: self.state.best,
            run_dir: self.opts.run_dir.display().to_string(),
            provenance: Provenance::here(),
        };
        let line = run_dir::write_summary(&self.opts.run_dir, &summary)?;
        writeln!(out, "{line}")?;
        Ok(summary)
    }

    /// The run's wall-clock seconds so far, earlier sessions included.
    fn wall_seconds(&self) -> f64 {
        self.wall_before + self.session_start.elapsed().as_secs_f64()
    }

    /// The counters a checkpoint records, brought up to now.
    fn record_counters(&mut self) {
        self.state.wall_seconds = self.wall_seconds();
        self.state.adam_steps = self.learner.optimizer().steps();
        self.state.learner_rng = self.learner.rng().clone();
        self.state.bf16 = Some(self.learner.model().bf16());
    }

    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        Ok(checkpoint::save(
            dir,
            self.learner.model(),
            self.learner.optimizer(),
            &self.state,
            self.config,
            &self.opts.domain_toml,
        )?)
    }
}

/// Trains until `config.train.total_steps` (or until the transport says
/// stop: then a final `RUN_DIR/last`), evaluating and checkpointing as due;
/// returns the summary.
pub fn run_engine<T: Transport>(
    config: &RunConfig,
    opts: &RunOptions,
    sim: Arc<Sim>,
    mode: &str,
    make_transport: impl FnOnce(EngineStart) -> T,
    hooks: &EngineHooks<'_>,
    out: &mut impl std::io::Write,
) -> Result<Summary, LearnerError> {
    let mut engine = Engine::start(config, opts, sim, mode, make_transport, hooks, out)?;
    while !engine.done() {
        let Some(chunk) = engine.collect()? else {
            tracing::warn!(
                env_steps = engine.state.env_steps,
                "stop requested: final checkpoint"
            );
            // Not twice at one step: a second save would rotate the first
            // into `last.prev`, losing the older fallback.
            if engine.checkpointed_at != Some(engine.state.env_steps) {
                engine.checkpoint()?;
            }
            break;
        };
        engine.update(&chunk)?;
        let evaluate = engine.evaluation_due();
        if evaluate {
            engine.evaluate()?;
        }
        if evaluate || engine.checkpoint_due() {
            engine.checkpoint()?;
        }
    }
    engine.finish(out)
}
