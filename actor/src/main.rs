//! `actor`: parses the command line and runs the actor (`--connect`) or a
//! subcommand; bad input exits 2, a learner's refusal 1. Logs go to stderr
//! through tracing (`RUST_LOG` sets the level; default `info`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use dialnav_actor::ActorError;
use dialnav_actor::connect::{ConnectOptions, run};
use dialnav_actor::env_pipe::PipeError;
use dialnav_actor::metrics::ActorMetrics;
use dialnav_common::env::batch::EnvBatch;
use dialnav_common::env::input::InputKind;
use dialnav_common::env::sim::Sim;
use dialnav_proto::auth::BearerToken;
use dialnav_proto::shutdown::shutdown_signal;

/// Runs simulator batches for dialnav: with --connect, a stateless actor
/// streaming trajectories to `learner serve`.
#[derive(Debug, Parser)]
#[command(
    name = "actor",
    version = dialnav_proto::build_info::LONG_VERSION,
    about,
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    connect: ConnectArgs,
}

#[derive(Debug, Args)]
struct ConnectArgs {
    /// The learner's gRPC URL, e.g. http://learner:50051.
    #[arg(long, value_name = "URL")]
    connect: Option<String>,
    /// Environments to run (default: the learner's ppo.num_envs; in sync
    /// mode an equal share of its env slots among --min-actors). In sync
    /// mode the learner gives up to this many env slots per group, or none
    /// (the actor then waits idle until slots free up).
    #[arg(long)]
    envs: Option<usize>,
    /// Seed of the environments and sampling in async mode (default: the
    /// learner assigns one); in sync mode env slots play the learner's seed
    /// streams and this is unused.
    #[arg(long)]
    seed: Option<u64>,
    /// Address for Prometheus `/metrics` (none by default).
    #[arg(long, value_name = "ADDR")]
    metrics_listen: Option<String>,
    /// File holding the learner's shared bearer token.
    #[arg(long, value_name = "FILE")]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: TlsArgs,
    /// A name for the learner's logs (default: host name and pid).
    #[arg(long)]
    id: Option<String>,
    /// Seconds one rollout may run before `/healthz` (on --metrics-listen)
    /// answers 503, so a liveness probe restarts a hung actor.
    #[arg(long, default_value_t = 300.0, value_name = "SECONDS")]
    stall_timeout: f64,
}

/// TLS to the learner (an `https://` URL).
#[derive(Debug, Clone, Args)]
struct TlsArgs {
    /// The CA that signed the learner's certificate (PEM; default: the
    /// system's roots).
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// This actor's certificate, for a learner that requires one (mutual
    /// TLS; PEM, with --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

impl TlsArgs {
    /// The client TLS configuration for `url`: `None` for `http://`, an
    /// error for TLS flags with an `http://` URL.
    fn config(&self, url: &str) -> Result<Option<tonic::transport::ClientTlsConfig>, ActorError> {
        let flags = self.tls_ca.is_some() || self.tls_cert.is_some();
        if !url.starts_with("https://") {
            if flags {
                return Err(usage(format!(
                    "--tls-ca/--tls-cert need an https:// URL, not {url}"
                )));
            }
            return Ok(None);
        }
        let identity = self.tls_cert.as_deref().zip(self.tls_key.as_deref());
        dialnav_proto::tls::client_tls(url, self.tls_ca.as_deref(), identity)
            .map(Some)
            .map_err(|e| usage(e.to_string()))
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Measure simulator throughput: step a batch with random actions and
    /// print one JSON object (env steps per second on this core).
    Bench {
        /// Environments per batch.
        #[arg(long, default_value_t = 32)]
        envs: usize,
        /// Batch steps to take.
        #[arg(long, default_value_t = 200_000)]
        steps: u64,
        /// Seed of the training episodes and the random actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Step a batch of training environments over stdin and stdout (binary,
    /// little-endian; protocol in the `env_pipe` module's docs): another RL
    /// library trains on this simulator, tracker and policy input
    /// (`scripts/bench-sb3`).
    EnvPipe {
        /// Environments per batch.
        #[arg(long, default_value_t = 32)]
        envs: usize,
        /// The run seed of the training episodes.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Measure a learner's ingest: join, collect one chunk, push it over and
    /// over and print one JSON object (run the learner with
    /// `--ingest-only --mode async`).
    BenchPush {
        /// The learner's gRPC URL.
        #[arg(long, value_name = "URL")]
        connect: String,
        /// Environments in the chunk (default: the learner's).
        #[arg(long)]
        envs: Option<usize>,
        /// Concurrent push calls.
        #[arg(long, default_value_t = 2)]
        streams: usize,
        /// Seconds to push for.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// File holding the learner's shared bearer token.
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        #[command(flatten)]
        tls: TlsArgs,
    },
}

/// Bad input: exit 2.
fn usage(message: impl Into<String>) -> ActorError {
    ActorError::Options(message.into())
}

/// A flag's number of seconds, from 1 s to a day.
fn seconds(flag: &str, value: f64) -> Result<Duration, ActorError> {
    if value.is_finite() && (1.0..=86_400.0).contains(&value) {
        Ok(Duration::from_secs_f64(value))
    } else {
        Err(usage(format!(
            "{flag} {value}: must be a number of seconds from 1 to 86400"
        )))
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let result = match cli.command {
        Some(Command::Bench { envs, steps, seed }) => bench(envs, steps, seed),
        Some(Command::EnvPipe { envs, seed }) => env_pipe(envs, seed),
        Some(Command::BenchPush {
            connect,
            envs,
            streams,
            seconds,
            token_file,
            tls,
        }) => bench_push(connect, envs, streams, seconds, token_file, tls),
        None => connect(cli.connect),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn bench(envs: usize, steps: u64, seed: u64) -> Result<(), ActorError> {
    if envs == 0 || steps == 0 {
        return Err(usage("--envs and --steps must be at least 1"));
    }
    let report = dialnav_actor::bench(Arc::new(Sim::paper()), envs, steps, seed);
    println!(
        "{}",
        serde_json::to_string(&report).expect("reports serialize")
    );
    Ok(())
}

fn env_pipe(envs: usize, seed: u64) -> Result<(), ActorError> {
    if envs == 0 {
        return Err(usage("--envs must be at least 1"));
    }
    let mut batch = EnvBatch::new(Arc::new(Sim::paper()), InputKind::Joint, envs, seed);
    let (stdin, stdout) = (std::io::stdin(), std::io::stdout());
    let mut output = std::io::BufWriter::new(stdout.lock());
    match dialnav_actor::env_pipe::serve_pipe(&mut batch, &mut stdin.lock(), &mut output) {
        Ok(_) => Ok(()),
        Err(e @ PipeError::Input { .. }) => Err(usage(e.to_string())),
        Err(PipeError::Io { what, source }) => Err(ActorError::Io { what, source }),
    }
}

fn token(path: Option<&PathBuf>) -> Result<Option<BearerToken>, ActorError> {
    match path {
        Some(path) => Ok(Some(
            BearerToken::from_file(path).map_err(|e| usage(format!("--token-file: {e}")))?,
        )),
        None => Ok(None),
    }
}

fn options(
    url: String,
    envs: Option<usize>,
    token: Option<BearerToken>,
    tls: &TlsArgs,
) -> Result<ConnectOptions, ActorError> {
    Ok(ConnectOptions {
        tls: tls.config(&url)?,
        url,
        envs,
        seed: None,
        token,
        actor_id: std::env::var("HOSTNAME").unwrap_or_else(|_| "actor".into())
            + &format!("-{}", std::process::id()),
        backoff_base: Duration::from_millis(200),
        backoff_max: Duration::from_secs(10),
    })
}

fn runtime() -> Result<tokio::runtime::Runtime, ActorError> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|source| ActorError::Io {
            what: "starting the async runtime",
            source,
        })
}

fn bench_push(
    url: String,
    envs: Option<usize>,
    streams: usize,
    seconds: f64,
    token_file: Option<PathBuf>,
    tls: TlsArgs,
) -> Result<(), ActorError> {
    // At most a day: a duration must be finite (infinity would panic).
    if envs == Some(0) || streams == 0 || !(seconds > 0.0 && seconds <= 86_400.0) {
        return Err(usage(
            "--envs and --streams must be positive, --seconds in (0, 86400]",
        ));
    }
    let opts = options(url, envs, token(token_file.as_ref())?, &tls)?;
    let report = runtime()?.block_on(dialnav_actor::connect::bench_push(opts, streams, seconds))?;
    println!(
        "{}",
        serde_json::to_string(&report).expect("reports serialize")
    );
    Ok(())
}

fn connect(args: ConnectArgs) -> Result<(), ActorError> {
    let Some(url) = args.connect else {
        return Err(usage("pass --connect URL (or a subcommand: see --help)"));
    };
    if args.envs == Some(0) {
        return Err(usage("--envs must be at least 1"));
    }
    let mut opts = options(url, args.envs, token(args.token_file.as_ref())?, &args.tls)?;
    opts.seed = args.seed;
    if let Some(id) = args.id {
        opts.actor_id = id;
    }
    let stall_timeout = seconds("--stall-timeout", args.stall_timeout)?;
    let runtime = runtime()?;
    runtime.block_on(async move {
        let metrics = Arc::new(ActorMetrics::with_stall_timeout(stall_timeout));
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let metrics_task = match &args.metrics_listen {
            Some(addr) => {
                let listener = tokio::net::TcpListener::bind(addr)
                    .await
                    .map_err(|e| usage(format!("--metrics-listen {addr}: {e}")))?;
                let local = listener.local_addr().map_err(|source| ActorError::Io {
                    what: "--metrics-listen",
                    source,
                })?;
                eprintln!("metrics on http://{local}/metrics");
                let mut rx = stop_rx.clone();
                Some(tokio::spawn(dialnav_proto::metrics_http::serve_metrics(
                    listener,
                    metrics.registry.clone(),
                    None,
                    Some(metrics.rollout_watchdog.clone()),
                    async move {
                        let _ = rx.wait_for(|v| *v).await;
                    },
                )))
            }
            None => None,
        };
        let result = run(opts, metrics, shutdown_signal()).await;
        stop_tx.send_replace(true);
        if let Some(task) = metrics_task {
            let _ = task.await;
        }
        result
    })
}
