//! The learner's subcommands, each a function from parsed options to its
//! output on stdout.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use dialnav_common::agent::model_agent::ModelAgent;
use dialnav_common::agent::policy::ActorCritic;
use dialnav_common::agent::rollout::StalenessPolicy;
use dialnav_common::env::act::{Action, feedback_act};
use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::domain::{Domain, DomainError, PAPER_DOMAIN_TOML};
use dialnav_common::env::eval::{
    Agent, RulePolicy, StepRecord, evaluate, evaluate_rule, run_episode,
};
use dialnav_common::env::generate::{GenerateError, GenerateSpec};
use dialnav_common::env::ids::{EntityId, HouseId};
use dialnav_common::env::seeds::eval_episode_seed;
use dialnav_common::env::sim::Sim;
use dialnav_common::env::stats::EvalReport;
use dialnav_proto::auth::BearerToken;

use crate::LearnerError;
use crate::cli::{
    AccessArgs, BaselinesArgs, Command, EnvArgs, EvalArgs, GenerateArgs, HousesCommand, ModeName,
    PlayArgs, PlayPolicy, PolicyKind, Resume, RunArgs, ServeArgs, ServePolicyArgs, TranscriptArgs,
};
use crate::config::{Method, RunConfig};
use crate::device::{DeviceChoice, cuda_device_count, cuda_library_loaded, device_name};
use crate::engine::RunOptions;
use crate::learned::{evaluate_model, load_policy, model_episodes};
use crate::local::{StopRequest, run_local_until};
use crate::policy_server::client::RemoteAgent;
use crate::policy_server::{PolicyServerOptions, ServedPolicy};
use crate::ppo::Chunks;
use crate::report;
use crate::run_dir::{self, RunDirContents, Summary};
use crate::serve::{Listeners, ServeOptions};

/// Runs one subcommand.
pub fn run(command: Command, out: &mut impl Write) -> Result<(), LearnerError> {
    match command {
        Command::Eval(args) => eval(&args, out),
        Command::Baselines(args) => baselines(&args, out),
        Command::Transcript(args) => transcript(&args, out),
        Command::Local(args) => local(&args, out).map(|_| ()),
        Command::Serve(args) => serve(&args, out).map(|_| ()),
        Command::ServePolicy(args) => serve_policy(&args, out),
        Command::Play(args) => play(&args, &mut std::io::stdin().lock(), out),
        Command::Plot(args) => {
            crate::plot::plot(&args.runs, &args.out, &args.title, args.group_by)?;
            writeln!(out, "wrote {}", args.out.display())?;
            Ok(())
        }
        Command::Report(args) => {
            let bars = crate::bar_charts::report(&args.dirs, &args.out, &args.title)?;
            for b in &bars {
                writeln!(
                    out,
                    "{}: success {:.3} ± {:.3}, length {:.2} ± {:.2}, proximity {:.3} ± {:.3} ({} report{})",
                    b.label,
                    b.report.success_rate,
                    b.report.success_se,
                    b.report.episode_length,
                    b.report.length_se,
                    b.report.proximity_rate,
                    b.report.proximity_se,
                    b.runs,
                    if b.runs == 1 { "" } else { "s" }
                )?;
            }
            writeln!(out, "wrote {}", args.out.display())?;
            Ok(())
        }
        Command::Sweep(args) => {
            check_episodes(args.episodes)?;
            let sweep = crate::sweep::sweep(
                &args.checkpoint,
                args.param,
                &args.values,
                args.episodes,
                args.seed,
            )?;
            sweep.write(&args.out)?;
            for p in &sweep.points {
                let row: Vec<String> = p
                    .reports
                    .iter()
                    .map(|r| format!("{} {:.3} ± {:.3}", r.policy, r.success_rate, r.success_se))
                    .collect();
                writeln!(
                    out,
                    "{} = {}: {}",
                    args.param.name(),
                    p.value,
                    row.join(", ")
                )?;
            }
            writeln!(
                out,
                "wrote {}/sweep.json, sweep.csv and sweep.svg",
                args.out.display()
            )?;
            Ok(())
        }
        Command::Info => info(out),
        Command::Houses(HousesCommand::Generate(args)) => houses_generate(&args, out),
    }
}

/// `learner houses generate`: the spec checked, the domain generated (and
/// loaded back by the generator), the file written, one line printed.
fn houses_generate(args: &GenerateArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let spec = GenerateSpec {
        rooms: args.rooms,
        slots: args.slots,
        houses: args.houses,
        topology: args.topology.into(),
        seed: args.seed,
    };
    let text = spec.generate().map_err(|e| match e {
        GenerateError::Range { field, message } => LearnerError::Option {
            option: match field {
                "rooms" => "--rooms",
                "slots" => "--slots",
                _ => "--houses",
            },
            message,
        },
        GenerateError::Invalid(e) => LearnerError::Domain(e),
    })?;
    std::fs::write(&args.out, &text).map_err(run_dir::write_err(&args.out))?;
    let domain = Domain::from_toml_str(&text, &args.out.display().to_string())?;
    let (n, e) = (domain.num_rooms(), domain.num_entities());
    writeln!(
        out,
        "wrote {}: {n} rooms, {e} entities, {} actions (E + 2N + 2), {} houses",
        args.out.display(),
        e + 2 * n + 2,
        args.houses
    )?;
    Ok(())
}

/// Loads the domain and config the options name (or the defaults) and
/// builds the simulator.
pub fn load_sim(env: &EnvArgs) -> Result<Sim, LearnerError> {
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

fn check_episodes(episodes: usize) -> Result<(), LearnerError> {
    if episodes == 0 {
        return Err(LearnerError::Option {
            option: "--episodes",
            message: "must be at least 1".into(),
        });
    }
    Ok(())
}

/// A learned policy from `--checkpoint`, with the simulator to run it on:
/// the checkpoint's own domain and env config unless the options name others.
fn learned(
    method: Method,
    checkpoint: Option<&Path>,
    env: &EnvArgs,
) -> Result<(Sim, ActorCritic), LearnerError> {
    let Some(dir) = checkpoint else {
        return Err(LearnerError::Option {
            option: "--checkpoint",
            message: format!(
                "policy {} is learned: give its checkpoint directory",
                method.name()
            ),
        });
    };
    let (config, sim, model) = load_policy(dir)?;
    if config.train.method != method {
        return Err(LearnerError::Option {
            option: "--policy",
            message: format!(
                "{} holds a {} policy, not {}",
                dir.display(),
                config.train.method.name(),
                method.name()
            ),
        });
    }
    if env.domain.is_none() && env.env_config.is_none() {
        return Ok((sim, model));
    }
    let other = load_sim(env)?;
    if other.actions() != sim.actions() || other.config().max_steps != sim.config().max_steps {
        return Err(LearnerError::Option {
            option: "--domain",
            message: "the policy was trained on a domain with other rooms, entities or max_steps"
                .into(),
        });
    }
    Ok((other, model))
}

/// `learner eval`: a table, or one JSON object on the last line.
pub fn eval(args: &EvalArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    check_episodes(args.episodes)?;
    let kind = args.policy.kind();
    let (name, episodes) = match kind {
        PolicyKind::Rule(policy) => {
            if args.policy_server.is_some() {
                return Err(LearnerError::Option {
                    option: "--policy-server",
                    message: format!("policy {} is rule-based: it runs here", policy.name()),
                });
            }
            let sim = load_sim(&args.env)?;
            tracing::info!(
                policy = policy.name(),
                episodes = args.episodes,
                seed = args.seed,
                "evaluating"
            );
            let mut agent = policy.agent(&sim);
            (
                policy.name(),
                evaluate(&sim, &mut agent, args.episodes, args.seed),
            )
        }
        PolicyKind::Learned(method) => match &args.policy_server {
            Some(url) => {
                let sim = load_sim(&args.env)?;
                let token = token_file(args.token_file.as_deref())?;
                let mut agent = RemoteAgent::connect(url, token, method.name(), &sim)?;
                let episodes = evaluate(&sim, &mut agent, args.episodes, args.seed);
                agent.finish()?;
                (method.name(), episodes)
            }
            None => {
                let (sim, model) = learned(method, args.checkpoint.as_deref(), &args.env)?;
                (
                    method.name(),
                    model_episodes(&sim, method, model, args.episodes, args.seed),
                )
            }
        },
    };
    if let Some(path) = &args.episodes_out {
        let mut text = String::new();
        for e in &episodes {
            text.push_str(&serde_json::to_string(e).expect("episode stats serialize"));
            text.push('\n');
        }
        std::fs::write(path, text).map_err(|source| LearnerError::Write {
            path: path.clone(),
            source,
        })?;
    }
    let r = EvalReport::from_episodes(name, &episodes);
    if args.json {
        writeln!(
            out,
            "{}",
            serde_json::to_string(&r).expect("reports serialize")
        )?;
    } else {
        writeln!(
            out,
            "{}",
            report::table(&[(kind.paper_name().to_owned(), r)])
        )?;
    }
    Ok(())
}

/// `learner local`: trains in local mode until the total steps or SIGTERM /
/// Ctrl-C (then a final checkpoint, as `serve`); prints progress and the
/// summary.
pub fn local(args: &RunArgs, out: &mut impl Write) -> Result<Summary, LearnerError> {
    let (config, opts) = resolve_run(args, "local", Chunks::OnPolicy)?;
    // The signal is watched on a runtime thread of its own; training stays
    // on this one.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let stop = StopRequest::new();
    let watcher = runtime.spawn({
        let stop = stop.clone();
        async move {
            dialnav_proto::shutdown::shutdown_signal().await;
            tracing::warn!(
                "stop requested: the run ends after the update in progress, with a final checkpoint"
            );
            stop.request();
        }
    });
    let result = run_local_until(&config, &opts, &stop, out);
    watcher.abort();
    // Aborted, or done after setting the flag: either way it has ended.
    let _ = runtime.block_on(watcher);
    result
}

/// `learner serve`: binds the listeners, prints their addresses, trains
/// until the total steps or SIGTERM / Ctrl-C (then a final checkpoint).
pub fn serve(args: &ServeArgs, out: &mut impl Write) -> Result<Summary, LearnerError> {
    let chunks = match args.mode {
        ModeName::Sync => Chunks::OnPolicy,
        ModeName::Async => Chunks::Lagging,
    };
    let (config, opts) = resolve_run(&args.run, "serve", chunks)?;
    let option = |option: &'static str, message: String| LearnerError::Option { option, message };
    if args.queue_chunks == 0 {
        return Err(option("--queue-chunks", "must be at least 1".into()));
    }
    if !(args.checkpoint_seconds.is_finite() && args.checkpoint_seconds > 0.0) {
        return Err(option(
            "--checkpoint-seconds",
            "must be a positive number".into(),
        ));
    }
    let seconds = |name: &'static str, value: f64, least: f64| {
        if value.is_finite() && value >= least && value <= 86_400.0 {
            Ok(std::time::Duration::from_secs_f64(value))
        } else {
            Err(option(
                name,
                format!("{value}: must be a number of seconds from {least} to 86400"),
            ))
        }
    };
    let slot_wait = seconds("--slot-wait", args.slot_wait, 0.0)?;
    let handshake_timeout = seconds("--handshake-timeout", args.handshake_timeout, 0.1)?;
    let push_idle_timeout = seconds("--push-idle-timeout", args.push_idle_timeout, 0.1)?;
    let push_queue_wait = seconds("--push-queue-wait", args.push_queue_wait, 0.0)?;
    let stall_timeout = seconds("--stall-timeout", args.stall_timeout, 1.0)?;
    if args.max_connections == 0 {
        return Err(option("--max-connections", "must be at least 1".into()));
    }
    if args.max_streams_per_connection < 2 {
        return Err(option(
            "--max-streams-per-connection",
            "must be at least 2 (an actor keeps its weights stream open beside a push)".into(),
        ));
    }
    if args.ingest_only && args.run.init_from.is_some() {
        return Err(option(
            "--init-from",
            "--ingest-only trains no policy; drop one of them".into(),
        ));
    }
    if args.ingest_only && args.mode == ModeName::Sync {
        return Err(option(
            "--ingest-only",
            "needs --mode async (in sync mode each env slot delivers one chunk per policy version, and the benchmark never publishes another)".into(),
        ));
    }
    let (token, tls) = access(&args.access, handshake_timeout)?;
    let open_to_all = tls.is_none() && token.is_none();
    let options = ServeOptions {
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
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let listeners = bind_listeners(
            &args.listen,
            args.metrics_listen.as_deref(),
            open_to_all,
            "join and push",
            out,
        )
        .await?;
        crate::serve::serve(
            listeners,
            config,
            opts,
            options,
            dialnav_proto::shutdown::shutdown_signal(),
        )
        .await
    })
}

/// Who may call a gRPC server: the bearer token and the TLS configuration
/// its flags name (`--token-file`, `--tls-cert`, `--tls-key`,
/// `--tls-client-ca`).
fn access(
    args: &AccessArgs,
    handshake_timeout: std::time::Duration,
) -> Result<
    (
        Option<BearerToken>,
        Option<tonic::transport::ServerTlsConfig>,
    ),
    LearnerError,
> {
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
fn token_file(path: Option<&Path>) -> Result<Option<BearerToken>, LearnerError> {
    path.map(|p| {
        BearerToken::from_file(p).map_err(|e| LearnerError::Option {
            option: "--token-file",
            message: e.to_string(),
        })
    })
    .transpose()
}

/// Binds `--listen` and `--metrics-listen` and prints their addresses
/// (`listening on ADDR`, `metrics on http://ADDR/metrics`); warns when an
/// open server (`open_to_all`: neither TLS nor a token) listens beyond
/// loopback, where anyone could `what`.
async fn bind_listeners(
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

/// Binds a listener for `option`'s address.
async fn bind(option: &'static str, addr: &str) -> Result<tokio::net::TcpListener, LearnerError> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| LearnerError::Option {
            option,
            message: format!("cannot listen on {addr}: {e}"),
        })
}

/// `learner serve-policy`: loads the checkpoint, binds the listeners,
/// prints their addresses, serves until SIGTERM or Ctrl-C.
pub fn serve_policy(args: &ServePolicyArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let option = |option: &'static str, message: &str| LearnerError::Option {
        option,
        message: message.into(),
    };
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
    let (token, tls) = access(&args.access, std::time::Duration::from_secs(10))?;
    let open_to_all = tls.is_none() && token.is_none();
    let (config, sim, model) = load_policy(&args.checkpoint)?;
    let options = PolicyServerOptions {
        token,
        tls,
        max_sessions: args.max_sessions,
        session_ttl: std::time::Duration::from_secs_f64(args.session_ttl),
        max_batch: args.max_batch,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let listeners = bind_listeners(
            &args.listen,
            args.metrics_listen.as_deref(),
            open_to_all,
            "open sessions",
            out,
        )
        .await?;
        tracing::info!(checkpoint = %args.checkpoint.display(), method = config.train.method.name(), "serving the policy");
        crate::policy_server::serve_policy(
            listeners,
            ServedPolicy {
                method: config.train.method,
                sim,
                model,
            },
            options,
            dialnav_proto::shutdown::shutdown_signal(),
        )
        .await
    })
}

/// `learner play`: the robot from a checkpoint or a baseline, the person at
/// `input` / `out` as the user.
pub fn play(
    args: &PlayArgs,
    input: &mut impl std::io::BufRead,
    out: &mut impl Write,
) -> Result<(), LearnerError> {
    let (sim, mut agent, name): (Sim, Box<dyn Agent>, &str) = match (&args.checkpoint, args.policy)
    {
        (Some(dir), _) => {
            let (config, sim, model) = load_policy(dir)?;
            let method = config.train.method;
            let agent = ModelAgent::new(model, &sim, method.input_kind(), true);
            let name = match method {
                Method::Joint => "the Joint Policy",
                Method::DpP => "DP+P",
            };
            (sim, Box::new(agent), name)
        }
        (None, policy) => {
            let sim = load_sim(&args.env)?;
            let rule = match policy {
                Some(PlayPolicy::RdSr) => RulePolicy::RdSr,
                _ => RulePolicy::RdEl,
            };
            let agent = rule.agent(&sim);
            (sim, Box::new(agent), rule.paper_name())
        }
    };
    let house = match &args.house {
        None => None,
        Some(name) => Some(sim.domain().house_by_name(name).ok_or_else(|| {
            let names: Vec<&str> = sim
                .domain()
                .houses
                .iter()
                .map(|h| h.name.as_str())
                .collect();
            LearnerError::Option {
                option: "--house",
                message: format!(
                    "no house {name:?} in the domain (houses: {})",
                    names.join(", ")
                ),
            }
        })?),
    };
    crate::play::play(&sim, &mut *agent, name, args.seed, house, input, out)?;
    Ok(())
}

/// The run a `local` or `serve` command line describes: a resumed run's own
/// config and domain, or the given (default: the paper's) with overrides;
/// the run directory defaults to `runs/<mode>-<method>-seed<S>`. `--resume
/// auto` resumes where the directory holds a checkpoint, starts the given
/// run where it is empty, and refuses anything else. What the config leaves
/// to the mode is set for `chunks` ([`crate::ppo::PpoConfig::resolve_for`]).
pub fn resolve_run(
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
            (config, domain, run_dir, false)
        }
        Some(Resume::Always) => {
            if args.init_from.is_some() {
                return Err(LearnerError::Option {
                    option: "--init-from",
                    message: "starts a fresh run; a resumed run continues from its own weights (drop --init-from, or use --resume auto)".into(),
                });
            }
            if args.config.is_some()
                || args.preset.is_some()
                || args.domain.is_some()
                || args.eval_houses.is_some()
            {
                return Err(LearnerError::Option {
                    option: "--resume",
                    message:
                        "a resumed run keeps its own config and domain; drop --config, --preset, --domain and --eval-houses (or use --resume auto)"
                            .into(),
                });
            }
            let run_dir = args.run_dir.clone().unwrap_or_else(|| {
                default_dir(args.method.unwrap_or(Method::Joint), args.seed.unwrap_or(0))
            });
            let (config, domain) = resumed_run(args, &run_dir)?;
            (config, domain, run_dir, true)
        }
        Some(Resume::Auto) => {
            let (mut given, given_domain, run_dir) = given_run(args, default_dir)?;
            given.ppo.resolve_for(chunks);
            match run_dir::contents(&run_dir)? {
                RunDirContents::Empty => (given, given_domain, run_dir, false),
                RunDirContents::Checkpoint => {
                    let (config, domain) = resumed_run(args, &run_dir)?;
                    if config != given || domain != given_domain {
                        tracing::warn!(run_dir = %run_dir.display(), "continuing the run with its own config and domain; the ones given for a fresh start differ and are not used");
                    }
                    (config, domain, run_dir, true)
                }
                RunDirContents::NoCheckpoint(names) => {
                    return Err(LearnerError::Option {
                        option: "--resume",
                        message: format!(
                            "auto: {} holds {} but no checkpoint (last/ or last.prev/) to continue from; pass --overwrite to start over there, or choose another --run-dir",
                            run_dir.display(),
                            names.join(", ")
                        ),
                    });
                }
            }
        }
    };
    if resume && let Some(init) = &args.init_from {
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
fn resumed_run(args: &RunArgs, run_dir: &Path) -> Result<(RunConfig, String), LearnerError> {
    let (config, domain) =
        crate::checkpoint::Checkpoint::open(&run_dir.join("last"))?.read_config()?;
    for (option, differs) in [
        (
            "--method",
            args.method.is_some_and(|m| m != config.train.method),
        ),
        ("--seed", args.seed.is_some_and(|s| s != config.train.seed)),
    ] {
        if differs {
            return Err(LearnerError::Option {
                option,
                message: "differs from the run being resumed".into(),
            });
        }
    }
    Ok((config, domain))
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

/// Every rule-based policy.
pub const RULE_POLICIES: [RulePolicy; 3] = [RulePolicy::Random, RulePolicy::RdEl, RulePolicy::RdSr];

/// `learner baselines`: every rule policy in one table, optionally JSON and
/// CSV files.
pub fn baselines(args: &BaselinesArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    check_episodes(args.episodes)?;
    let sim = load_sim(&args.env)?;
    let mut labelled: Vec<(String, EvalReport)> = Vec::new();
    let mut seeds: Vec<u64> = Vec::new(); // the training seed of each checkpoint's run
    for dir in &args.checkpoints {
        let (config, trained_on, model) = load_policy(dir)?;
        let method = config.train.method;
        if trained_on.actions() != sim.actions()
            || trained_on.config().max_steps != sim.config().max_steps
        {
            return Err(LearnerError::Option {
                option: "--checkpoint",
                message: format!("{} was trained on a domain of another shape", dir.display()),
            });
        }
        tracing::info!(
            policy = method.name(),
            episodes = args.episodes,
            "evaluating"
        );
        let r = evaluate_model(&sim, method, model, args.episodes, args.seed, method.name());
        seeds.push(config.train.seed);
        labelled.push((
            format!(
                "{} ({})",
                PolicyKind::Learned(method).paper_name(),
                dir.display()
            ),
            r,
        ));
    }
    for method in [Method::Joint, Method::DpP] {
        // Only the checkpoints' rows (the first `seeds.len()`), not a mean row.
        let (runs, run_seeds): (Vec<&EvalReport>, Vec<u64>) = labelled[..seeds.len()]
            .iter()
            .zip(&seeds)
            .filter(|((_, r), _)| r.policy == method.name())
            .map(|((_, r), &seed)| (r, seed))
            .unzip();
        if runs.len() < 2 {
            continue;
        }
        let distinct: std::collections::BTreeSet<u64> = run_seeds.into_iter().collect();
        if distinct.len() < runs.len() {
            // Two checkpoints of one seed (say a run's best and last) are not
            // independent samples: no standard error across seeds from them.
            tracing::warn!(
                policy = method.name(),
                checkpoints = runs.len(),
                seeds = distinct.len(),
                "checkpoints share training seeds: no mean-across-seeds row"
            );
            continue;
        }
        let name = format!(
            "{} (mean ± SE across {} seeds)",
            PolicyKind::Learned(method).paper_name(),
            runs.len()
        );
        labelled.push((name, report::across_seeds(method.name(), &runs)));
    }
    for &p in &RULE_POLICIES {
        tracing::info!(policy = p.name(), episodes = args.episodes, "evaluating");
        labelled.push((
            p.paper_name().to_owned(),
            evaluate_rule(&sim, p, args.episodes, args.seed),
        ));
    }
    writeln!(
        out,
        "{} evaluation episodes per policy on {} (evaluation set {})",
        args.episodes,
        sim.domain().source,
        args.seed
    )?;
    writeln!(out, "{}", report::table(&labelled))?;
    if let Some(dir) = &args.out {
        let reports: Vec<EvalReport> = labelled.into_iter().map(|(_, r)| r).collect();
        write_file(
            &dir.join("baselines.json"),
            &serde_json::to_string_pretty(&reports).expect("reports serialize"),
        )?;
        write_file(&dir.join("baselines.csv"), &report::csv(&reports))?;
        writeln!(
            out,
            "wrote {}/baselines.json and baselines.csv",
            dir.display()
        )?;
    }
    Ok(())
}

fn write_file(path: &Path, text: &str) -> Result<(), LearnerError> {
    let write = || -> std::io::Result<()> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(path, text)
    };
    write().map_err(|source| LearnerError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// `learner transcript`: one episode as the paper's dialog example.
pub fn transcript(args: &TranscriptArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let kind = args.policy.kind();
    match kind {
        PolicyKind::Rule(policy) => {
            let sim = load_sim(&args.env)?;
            let mut agent = policy.agent(&sim);
            write_transcript(&sim, &mut agent, kind.paper_name(), args.seed, out)
        }
        PolicyKind::Learned(method) => {
            let (sim, model) = learned(method, args.checkpoint.as_deref(), &args.env)?;
            let mut agent = ModelAgent::new(model, &sim, method.input_kind(), true);
            write_transcript(&sim, &mut agent, kind.paper_name(), args.seed, out)
        }
    }
}

fn write_transcript(
    sim: &Sim,
    agent: &mut impl Agent,
    name: &str,
    episode: u64,
    out: &mut impl Write,
) -> Result<(), LearnerError> {
    let seed = eval_episode_seed(0, episode);
    let d = sim.domain();
    let start = sim.new_state(seed);
    let house = start.house();
    let requirements: Vec<String> = start
        .requirements()
        .map(|e: EntityId| {
            let entity = &d.entities[e.index()];
            let wanted = &entity.values[usize::from(start.required_value(e).unwrap_or(0))];
            format!(
                "{}-{}={} (house: {})",
                d.room_name(entity.room),
                entity.slot,
                wanted,
                d.value_name(house, e)
            )
        })
        .collect();
    let mut lines = vec![
        format!("{name} on evaluation episode {episode} (seed {seed:#018x})"),
        format!(
            "house {}; the user requires {}",
            d.house(house).name,
            requirements.join(", ")
        ),
        format!(
            "start: robot in {}, user in {}",
            d.room_name(start.robot_room()),
            d.room_name(start.user_room())
        ),
    ];
    let mut ret = 0.0f32;
    let mut last = Action::Stay;
    let (end, stats) = run_episode(sim, agent, seed, |_, s: &StepRecord| {
        ret += s.reward;
        last = s.action;
        lines.push(step_lines(sim, house, s));
    });
    let (delivered, required) = end.delivered_count();
    lines.push(format!(
        "outcome: {} after {} steps ({}), {delivered}/{required} requirements delivered, proximity rate {:.2}, return {ret:.2}",
        if stats.success { "success" } else { "failure" },
        stats.length,
        if last == Action::Report { "reported" } else { "truncated" },
        stats.proximity_rate,
    ));
    for line in lines {
        writeln!(out, "{line}")?;
    }
    Ok(())
}

fn step_lines(sim: &Sim, house: HouseId, s: &StepRecord) -> String {
    let d = sim.domain();
    format!(
        "t={:>2}  Robot: [{}]\n      User:  [{}] [{}]\n      rooms: robot {}, user {}; reward {:+.2}",
        s.t,
        s.action.act(d, house),
        feedback_act(d, house, s.action, s.feedback),
        s.user_move.act(d),
        d.room_name(s.robot_room),
        d.room_name(s.user_room),
        s.reward,
    )
}

/// `learner info`: the libtorch this binary loaded, a tensor computed with
/// it, the CPU and its instruction sets, whether the CUDA library is loaded
/// and the devices it sees, the device `--device auto` trains on here and
/// the precision `ppo.bf16 = "auto"` picks on it.
pub fn info(out: &mut impl Write) -> Result<(), LearnerError> {
    let t = tch::Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
    let sum = t.f_sum(tch::Kind::Float)?.f_double_value(&[])?;
    writeln!(out, "dialnav {}", env!("CARGO_PKG_VERSION"))?;
    writeln!(out, "libtorch: loaded, 1 + 2 + 3 = {sum}")?;
    writeln!(
        out,
        "threads: {} intra-op, {} inter-op",
        tch::get_num_threads(),
        tch::get_num_interop_threads()
    )?;
    writeln!(out, "cpu: {}", crate::device::this_cpu())?;
    writeln!(
        out,
        "mkl: {}, openmp: {}",
        tch::utils::has_mkl(),
        tch::utils::has_openmp()
    )?;
    let library = match cuda_library_loaded() {
        Some(true) => "libtorch_cuda.so loaded",
        Some(false) => "libtorch_cuda.so not loaded",
        None => "libtorch_cuda.so unknown (no /proc/self/maps)",
    };
    let count = cuda_device_count();
    writeln!(
        out,
        "cuda: {library}, {count} device(s) visible, cudnn: {}",
        count > 0 && tch::Cuda::cudnn_is_available()
    )?;
    let auto = DeviceChoice::Auto.resolve()?;
    writeln!(out, "device: --device auto trains on {}", device_name(auto))?;
    let bf16 = crate::ppo::Bf16::Auto.resolve_with(auto, crate::device::this_cpu_has_bf16);
    writeln!(
        out,
        "bf16: ppo.bf16 = \"auto\" computes the update in {} here",
        crate::ppo::precision_name(bf16)
    )?;
    Ok(())
}
