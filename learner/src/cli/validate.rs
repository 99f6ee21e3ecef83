//! Every option checked and resolved, in one place: the handlers get
//! validated values (a simulator, a run config with its `RunOptions`,
//! `ServeOptions`, bound listeners, a policy's agent) and the layers below
//! never name a flag. Errors of those layers that a flag can fix are put in
//! the flag's terms here ([`in_flag_terms`]).

use std::future::Future;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use dialnav_common::agent::model_agent::ModelAgent;
use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::agent::rollout::StalenessPolicy;
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::domain::{Domain, DomainError, PAPER_DOMAIN_TOML};
use dialnav_common::env::eval::Agent;
use dialnav_common::env::ids::HouseId;
use dialnav_common::env::sim::Sim;
use dialnav_proto::auth::BearerToken;
use tonic::transport::ServerTlsConfig;

use crate::cli::args::{
    AccessArgs, EnvArgs, ModeName, Resume, RunArgs, ServeArgs, ServePolicyArgs,
};
use crate::net::Listeners;
use crate::policies::{Method, PolicyKind};
use crate::policy_server::PolicyServerOptions;
use crate::run::checkpoint::Checkpoint;
use crate::run::engine::RunOptions;
use crate::run::error::{Input, LearnerError};
use crate::run::learned::load_policy;
use crate::run::run_dir::{self, RunDirContents};
use crate::serve::options::ServeOptions;
use crate::train::config::RunConfig;
use crate::train::ppo::Chunks;

fn option(option: &'static str, message: impl Into<String>) -> LearnerError {
    LearnerError::Option {
        option,
        message: message.into(),
    }
}

/// `--episodes`: at least one.
pub fn episodes(episodes: usize) -> Result<usize, LearnerError> {
    if episodes == 0 {
        return Err(option("--episodes", "must be at least 1"));
    }
    Ok(episodes)
}

/// `--opset`: an ONNX operator set the exporter writes.
pub fn opset(version: i64) -> Result<dialnav_proto::onnx::Opset, LearnerError> {
    dialnav_proto::onnx::Opset::new(version).map_err(|e| option("--opset", e.to_string()))
}

/// `--out` of `learner export`: a file name ending in `.onnx` whose
/// directory exists.
pub fn onnx_out(out: &Path) -> Result<(), LearnerError> {
    if out.extension().and_then(|e| e.to_str()) != Some("onnx") {
        return Err(option(
            "--out",
            format!("{}: the model's file name must end in .onnx", out.display()),
        ));
    }
    let dir = out.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(dir) = dir
        && !dir.is_dir()
    {
        return Err(option(
            "--out",
            format!("{}: no directory {}", out.display(), dir.display()),
        ));
    }
    Ok(())
}

/// `--threads`: torch threads, 1 to 256.
pub fn threads(threads: Option<usize>) -> Result<Option<i32>, LearnerError> {
    match threads {
        None => Ok(None),
        Some(n @ 1..=256) => Ok(Some(n as i32)),
        Some(n) => Err(option("--threads", format!("{n}: must be from 1 to 256"))),
    }
}

/// The simulator of `--domain` and `--env-config` (default: the paper's
/// domain with ENV_SPEC's values).
pub fn sim(env: &EnvArgs) -> Result<Sim, LearnerError> {
    let domain = match &env.domain {
        Some(path) => Domain::load(path)?,
        None => Domain::paper(),
    };
    let (config, source) = match &env.env_config {
        Some(path) => (EnvConfig::load(path)?, path.display().to_string()),
        None => (EnvConfig::default(), "<defaults>".to_owned()),
    };
    Ok(Sim::new(Arc::new(domain), config, &source)?)
}

/// A learned policy from `--checkpoint` (of `method`, where one is asked
/// for), with the simulator to run it on: the checkpoint's own domain and
/// env config unless `--domain` or `--env-config` name others of the same
/// shape.
pub fn learned(
    method: Option<Method>,
    checkpoint: Option<&Path>,
    env: &EnvArgs,
) -> Result<(Sim, Method, ActorCritic), LearnerError> {
    let Some(dir) = checkpoint else {
        return Err(option(
            "--checkpoint",
            format!(
                "policy {} is learned: give its checkpoint directory",
                method.map_or("joint", Method::name)
            ),
        ));
    };
    let (config, sim, model) = load_policy(dir)?;
    let trained = config.train.method;
    if let Some(method) = method
        && trained != method
    {
        return Err(option(
            "--policy",
            format!(
                "{} holds a {} policy, not {}",
                dir.display(),
                trained.name(),
                method.name()
            ),
        ));
    }
    if env.domain.is_none() && env.env_config.is_none() {
        return Ok((sim, trained, model));
    }
    let other = self::sim(env)?;
    if other.actions() != sim.actions() || other.config().max_steps != sim.config().max_steps {
        return Err(option(
            "--domain",
            "the policy was trained on a domain with other rooms, entities or max_steps",
        ));
    }
    Ok((other, trained, model))
}

/// The policy `kind` as an agent that plays one episode at a time: a rule
/// on `--domain` / `--env-config`, or a learned policy from `--checkpoint`
/// ([`learned`]) acting arg-max.
pub fn agent(
    kind: PolicyKind,
    checkpoint: Option<&Path>,
    env: &EnvArgs,
) -> Result<(Sim, Box<dyn Agent>), LearnerError> {
    match kind {
        PolicyKind::Rule(policy) => {
            let sim = sim(env)?;
            let agent = policy.agent(&sim);
            Ok((sim, Box::new(agent)))
        }
        PolicyKind::Learned(method) => {
            let (sim, _, agent) = learned_agent(Some(method), checkpoint, env)?;
            Ok((sim, agent))
        }
    }
}

/// A learned policy ([`learned`]) as an agent acting arg-max.
pub fn learned_agent(
    method: Option<Method>,
    checkpoint: Option<&Path>,
    env: &EnvArgs,
) -> Result<(Sim, Method, Box<dyn Agent>), LearnerError> {
    let (sim, method, model) = learned(method, checkpoint, env)?;
    let agent = ModelAgent::new(model, &sim, method.input_kind(), true);
    Ok((sim, method, Box::new(agent)))
}

/// `--house`: a house of `sim`'s domain by name.
pub fn house(sim: &Sim, name: Option<&str>) -> Result<Option<HouseId>, LearnerError> {
    let Some(name) = name else {
        return Ok(None);
    };
    sim.domain().house_by_name(name).map(Some).ok_or_else(|| {
        let names: Vec<&str> = sim
            .domain()
            .houses
            .iter()
            .map(|h| h.name.as_str())
            .collect();
        option(
            "--house",
            format!(
                "no house {name:?} in the domain (houses: {})",
                names.join(", ")
            ),
        )
    })
}

/// A number of seconds from `least` to a day.
fn seconds(name: &'static str, value: f64, least: f64) -> Result<Duration, LearnerError> {
    if value.is_finite() && value >= least && value <= 86_400.0 {
        Ok(Duration::from_secs_f64(value))
    } else {
        Err(option(
            name,
            format!("{value}: must be a number of seconds from {least} to 86400"),
        ))
    }
}

/// The run a `local` or `serve` command line describes: a resumed run's own
/// config and domain, or the given (default: the paper's) with overrides;
/// the run directory defaults to `runs/<mode>-<method>-seed<S>`. `--resume
/// auto` resumes where the directory holds a checkpoint, starts the given
/// run where it is empty, and refuses anything else. What the config leaves
/// to the mode is set for `chunks` ([`crate::train::ppo::PpoConfig::resolve_for`]).
pub fn run(
    args: &RunArgs,
    mode: &str,
    chunks: Chunks,
) -> Result<(RunConfig, RunOptions), LearnerError> {
    let default_dir = |method: Method, seed: u64| {
        PathBuf::from(format!("runs/{mode}-{}-seed{seed}", method.name()))
    };
    let (mut config, domain_toml, run_dir, resume) = match args.resume {
        None => {
            let (config, domain, run_dir) = given_run(args, default_dir)?;
            (config, domain, run_dir, None)
        }
        Some(Resume::Always) => {
            if args.init_from.is_some() {
                return Err(option(
                    "--init-from",
                    "starts a fresh run; a resumed run continues from its own weights (drop --init-from, or use --resume auto)",
                ));
            }
            if args.config.is_some()
                || args.preset.is_some()
                || args.domain.is_some()
                || args.eval_houses.is_some()
            {
                return Err(option(
                    "--resume",
                    "a resumed run keeps its own config and domain; drop --config, --preset, --domain and --eval-houses (or use --resume auto)",
                ));
            }
            let run_dir = args.run_dir.clone().unwrap_or_else(|| {
                default_dir(args.method.unwrap_or(Method::Joint), args.seed.unwrap_or(0))
            });
            let (config, domain, last) = resumed_run(args, &run_dir)?;
            (config, domain, run_dir, Some(last))
        }
        Some(Resume::Auto) => {
            let (mut given, given_domain, run_dir) = given_run(args, default_dir)?;
            given.ppo.resolve_for(chunks);
            match run_dir::contents(&run_dir)? {
                RunDirContents::Empty => (given, given_domain, run_dir, None),
                RunDirContents::Checkpoint => {
                    let (config, domain, last) = resumed_run(args, &run_dir)?;
                    if config != given || domain != given_domain {
                        tracing::warn!(run_dir = %run_dir.display(), "continuing the run with its own config and domain; the ones given for a fresh start differ and are not used");
                    }
                    (config, domain, run_dir, Some(last))
                }
                RunDirContents::NoCheckpoint(names) => {
                    return Err(option(
                        "--resume",
                        format!(
                            "auto: {} holds {} but no checkpoint (last/ or last.prev/) to continue from; pass --overwrite to start over there, or choose another --run-dir",
                            run_dir.display(),
                            names.join(", ")
                        ),
                    ));
                }
            }
        }
    };
    if resume.is_some()
        && let Some(init) = &args.init_from
    {
        tracing::warn!(init_from = %init.display(), run_dir = %run_dir.display(), "continuing the run from its own weights; --init-from applies only to a fresh start and is not used");
    }
    config.ppo.resolve_for(chunks);
    if let Some(n) = args.total_steps {
        config.train.total_steps = n;
    }
    config.validate("command line")?;
    let device = args.device.resolve()?;
    Ok((
        config,
        RunOptions {
            run_dir,
            resume,
            overwrite: args.overwrite,
            domain_toml,
            device,
            init_from: args.init_from.clone(),
        },
    ))
}

/// The run in `run_dir`'s checkpoint: its config and domain, checked
/// against --method and --seed.
fn resumed_run(
    args: &RunArgs,
    run_dir: &Path,
) -> Result<(RunConfig, String, Checkpoint), LearnerError> {
    let last = Checkpoint::open(&run_dir.join("last"))?;
    let (config, domain) = last.read_config()?;
    for (option, differs) in [
        (
            "--method",
            args.method.is_some_and(|m| m != config.train.method),
        ),
        ("--seed", args.seed.is_some_and(|s| s != config.train.seed)),
    ] {
        if differs {
            return Err(self::option(option, "differs from the run being resumed"));
        }
    }
    Ok((config, domain, last))
}

/// The run the command line gives (--config or --preset, --method, --seed,
/// --domain; the paper's by default) and its run directory.
fn given_run(
    args: &RunArgs,
    default_dir: impl Fn(Method, u64) -> PathBuf,
) -> Result<(RunConfig, String, PathBuf), LearnerError> {
    let mut config = match (&args.config, args.preset) {
        (Some(path), _) => RunConfig::load(path)?,
        (None, Some(preset)) => preset.config(),
        (None, None) => RunConfig::default(),
    };
    if let Some(m) = args.method {
        config.train.method = m;
    }
    if let Some(s) = args.seed {
        config.train.seed = s;
    }
    if let Some(houses) = &args.eval_houses {
        config.train.eval_houses = houses.clone();
    }
    config.validate("command line")?;
    let domain = match &args.domain {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|source| {
                LearnerError::Domain(DomainError::Read {
                    file: path.clone(),
                    source,
                })
            })?;
            Domain::from_toml_str(&text, &path.display().to_string())?;
            text
        }
        None => PAPER_DOMAIN_TOML.to_owned(),
    };
    let source = args.domain.as_ref().map_or_else(
        || "the paper's domain".to_owned(),
        |p| p.display().to_string(),
    );
    config.hold_out_houses(&Domain::from_toml_str(&domain, &source)?, "command line")?;
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| default_dir(config.train.method, config.train.seed));
    Ok((config, domain, run_dir))
}

/// The chunks an update of `mode` takes.
pub fn chunks(mode: ModeName) -> Chunks {
    match mode {
        ModeName::Sync => Chunks::OnPolicy,
        ModeName::Async => Chunks::Lagging,
    }
}

/// `learner serve`'s options, every one checked.
pub fn serve(args: &ServeArgs) -> Result<ServeOptions, LearnerError> {
    if args.queue_chunks == 0 {
        return Err(option("--queue-chunks", "must be at least 1"));
    }
    if !(args.checkpoint_seconds.is_finite() && args.checkpoint_seconds > 0.0) {
        return Err(option("--checkpoint-seconds", "must be a positive number"));
    }
    let slot_wait = seconds("--slot-wait", args.slot_wait, 0.0)?;
    let handshake_timeout = seconds("--handshake-timeout", args.handshake_timeout, 0.1)?;
    let push_idle_timeout = seconds("--push-idle-timeout", args.push_idle_timeout, 0.1)?;
    let push_queue_wait = seconds("--push-queue-wait", args.push_queue_wait, 0.0)?;
    let stall_timeout = seconds("--stall-timeout", args.stall_timeout, 1.0)?;
    if args.max_connections == 0 {
        return Err(option("--max-connections", "must be at least 1"));
    }
    if args.max_streams_per_connection < 2 {
        return Err(option(
            "--max-streams-per-connection",
            "must be at least 2 (an actor keeps its weights stream open beside a push)",
        ));
    }
    if args.ingest_only && args.run.init_from.is_some() {
        return Err(option(
            "--init-from",
            "--ingest-only trains no policy; drop one of them",
        ));
    }
    if args.ingest_only && args.mode == ModeName::Sync {
        return Err(option(
            "--ingest-only",
            "needs --mode async (in sync mode each env slot delivers one chunk per policy version, and the benchmark never publishes another)",
        ));
    }
    let (token, tls) = access(&args.access, handshake_timeout)?;
    Ok(ServeOptions {
        token,
        tls,
        staleness: match args.mode {
            ModeName::Sync => StalenessPolicy::Sync,
            ModeName::Async => StalenessPolicy::Async {
                max_policy_lag: args.max_policy_lag,
            },
        },
        min_actors: args.min_actors,
        queue_chunks: args.queue_chunks,
        checkpoint_seconds: args.checkpoint_seconds,
        ingest_only: args.ingest_only,
        slot_wait,
        max_connections: args.max_connections,
        max_streams_per_connection: args.max_streams_per_connection,
        handshake_timeout,
        push_idle_timeout,
        push_queue_wait,
        when_done: args.when_done,
        stall_timeout,
        ..ServeOptions::default()
    })
}

/// `learner serve-policy`'s options, every one checked.
pub fn serve_policy(args: &ServePolicyArgs) -> Result<PolicyServerOptions, LearnerError> {
    if args.max_sessions == 0 {
        return Err(option("--max-sessions", "must be at least 1"));
    }
    if !(1..=4096).contains(&args.max_batch) {
        return Err(option("--max-batch", "must be between 1 and 4096"));
    }
    if !(args.session_ttl.is_finite() && args.session_ttl >= 0.01 && args.session_ttl <= 604_800.0)
    {
        return Err(option(
            "--session-ttl",
            "must be a number of seconds between 0.01 and 604800 (a week)",
        ));
    }
    let (token, tls) = access(&args.access, Duration::from_secs(10))?;
    Ok(PolicyServerOptions {
        token,
        tls,
        max_sessions: args.max_sessions,
        session_ttl: Duration::from_secs_f64(args.session_ttl),
        max_batch: args.max_batch,
    })
}

/// Who may call a gRPC server: the bearer token and the TLS configuration
/// its flags name (`--token-file`, `--tls-cert`, `--tls-key`,
/// `--tls-client-ca`).
fn access(
    args: &AccessArgs,
    handshake_timeout: Duration,
) -> Result<(Option<BearerToken>, Option<ServerTlsConfig>), LearnerError> {
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => Some(dialnav_proto::tls::server_tls(
            cert,
            key,
            args.tls_client_ca.as_deref(),
            handshake_timeout,
        )?),
        _ => None,
    };
    Ok((token_file(args.token_file.as_deref())?, tls))
}

/// The bearer token `--token-file` names, if any.
pub fn token_file(path: Option<&Path>) -> Result<Option<BearerToken>, LearnerError> {
    path.map(|p| BearerToken::from_file(p).map_err(|e| option("--token-file", e.to_string())))
        .transpose()
}

/// Binds `--listen` and `--metrics-listen` and prints their addresses
/// (`listening on ADDR`, `metrics on http://ADDR/metrics`); warns when an
/// open server (`open_to_all`: neither TLS nor a token) listens beyond
/// loopback, where anyone could `what`.
pub async fn listeners(
    listen: &str,
    metrics_listen: Option<&str>,
    open_to_all: bool,
    what: &str,
    out: &mut impl Write,
) -> Result<Listeners, LearnerError> {
    let grpc = bind("--listen", listen).await?;
    if open_to_all && grpc.local_addr().is_ok_and(|a| !a.ip().is_loopback()) {
        tracing::warn!(%listen, "serving a non-loopback address with neither TLS (--tls-cert) nor a token (--token-file): anyone who reaches it can {what}");
    }
    let metrics = match metrics_listen {
        Some(addr) => Some(bind("--metrics-listen", addr).await?),
        None => None,
    };
    writeln!(out, "listening on {}", grpc.local_addr()?)?;
    if let Some(m) = &metrics {
        writeln!(out, "metrics on http://{}/metrics", m.local_addr()?)?;
    }
    out.flush()?;
    Ok(Listeners { grpc, metrics })
}

/// Runs a gRPC server to its end on a runtime of two threads: binds
/// `--listen` and `--metrics-listen` ([`listeners`]), then awaits `serve`
/// on them.
pub fn serve_on<T, F>(
    listen: &str,
    metrics_listen: Option<&str>,
    open_to_all: bool,
    what: &str,
    out: &mut impl Write,
    serve: impl FnOnce(Listeners) -> F,
) -> Result<T, LearnerError>
where
    F: Future<Output = Result<T, LearnerError>>,
{
    crate::net::runtime(2)?.block_on(async {
        let bound = listeners(listen, metrics_listen, open_to_all, what, out).await?;
        serve(bound).await
    })
}

/// Binds a listener for `option`'s address.
async fn bind(name: &'static str, addr: &str) -> Result<tokio::net::TcpListener, LearnerError> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| option(name, format!("cannot listen on {addr}: {e}")))
}

/// An error of the layers below in the terms of the flag that fixes it: a
/// non-empty run directory (`--run-dir`, `--resume`, `--overwrite`), a
/// checkpoint a fresh run cannot start from (`--init-from`), and the other
/// inputs they refuse ([`Input`]).
pub fn in_flag_terms(e: LearnerError) -> LearnerError {
    match e {
        LearnerError::RunDirNotEmpty { dir } => option(
            "--run-dir",
            format!(
                "{} is not empty; pass --resume to continue it, --overwrite to start over, or choose another directory",
                dir.display()
            ),
        ),
        LearnerError::InitFrom {
            checkpoint,
            message,
        } => option(
            "--init-from",
            format!("{}: {message}", checkpoint.display()),
        ),
        LearnerError::Invalid { input, message } => option(
            match input {
                Input::PolicyServer => "--policy-server",
                Input::SweepValue => "--values",
                Input::CurveGroups => "--group-by",
                Input::BaselinesDir => "DIR",
                Input::RunDir => "RUN_DIR",
                Input::Checkpoint => "--checkpoint",
            },
            message,
        ),
        e => e,
    }
}
