//! The `learner` command line as clap types: what each subcommand accepts,
//! parsed but not yet validated ([`crate::cli::validate`] does that once).
//! Domain enums are parsed by their own names ([`one_of`]), so no type
//! below this layer knows clap.

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::policies::{Method, PolicyKind};
use crate::report::plot::GroupBy;
use crate::report::sweep::SweepParam;
use crate::serve::options::WhenDone;
use crate::train::config::Preset;
use crate::train::device::DeviceChoice;

/// A parser of one of `all`, each known by `name` (the help lists them).
pub fn one_of<T: Copy + Send + Sync + 'static>(
    all: &'static [T],
    name: fn(T) -> &'static str,
) -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(all.iter().map(|&v| name(v))).map(move |s| {
        *all.iter()
            .find(|&&v| name(v) == s)
            .expect("clap accepts only the listed names")
    })
}

/// Learns and evaluates joint dialog-and-navigation policies on the paper's
/// real-estate agent domain.
#[derive(Debug, Parser)]
#[command(name = "learner", version = dialnav_proto::build_info::LONG_VERSION, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Evaluate a policy on the fixed evaluation episodes and print a table
    /// (or JSON with --json).
    Eval(EvalArgs),
    /// Evaluate every rule-based policy (and learned ones with --checkpoint)
    /// and print one table; optionally write JSON and CSV.
    Baselines(BaselinesArgs),
    /// Print one episode as the paper's dialog example.
    Transcript(TranscriptArgs),
    /// Write a checkpoint's actor as an ONNX model with its recurrent state
    /// explicit (obs, h, c → logits, h_out, c_out), and a sidecar JSON that
    /// says what every input index and output means.
    Export(ExportArgs),
    /// Train a learned policy (RecurrentPPO) in single-process local mode.
    Local(RunArgs),
    /// Train behind gRPC: remote `actor --connect` processes run the
    /// simulator and stream trajectories; weights are broadcast back.
    Serve(Box<ServeArgs>),
    /// Serve a trained policy to robots over gRPC (`dialnav.v1.Policy`): one
    /// session per conversation, the tracker and the input encoding on the
    /// server, concurrent sessions batched.
    ServePolicy(ServePolicyArgs),
    /// Plot learning curves (evaluation success against env steps) of run
    /// directories as SVG.
    Plot(PlotArgs),
    /// Draw the paper's Fig. 3 — success rate, episode length, proximity
    /// rate as bar charts with error bars, one bar per method — from
    /// `learner baselines --out` directories.
    Report(ReportArgs),
    /// Evaluate a checkpoint and the rule baselines while one `[env]`
    /// probability varies; write a table (JSON, CSV) and an SVG plot.
    Sweep(SweepArgs),
    /// Play the user yourself: the robot is a checkpoint's policy or a
    /// baseline; you answer and move in the terminal.
    Play(PlayArgs),
    /// Print the libtorch build this binary runs on, and check it loads.
    Info,
    /// Domains beyond the paper's three rooms.
    #[command(subcommand)]
    Houses(HousesCommand),
}

/// `learner houses ...`.
#[derive(Debug, Subcommand)]
pub enum HousesCommand {
    /// Write a generated domain file (ENV_SPEC §1's schema: what `--domain`
    /// reads): N rooms in a topology, houses differing in values and in
    /// which room sits where; the same for the same seed.
    Generate(GenerateArgs),
}

/// `learner houses generate`.
#[derive(Debug, Clone, Args)]
pub struct GenerateArgs {
    /// Rooms per house (2..=32; the first is the entrance).
    #[arg(long, value_name = "N")]
    pub rooms: usize,
    /// Slots per room, three values each (1..=8; at most 64 entities).
    #[arg(long, value_name = "K", default_value_t = 4)]
    pub slots: usize,
    /// Houses.
    #[arg(long, value_name = "H", default_value_t = 10)]
    pub houses: usize,
    /// How each house's rooms are joined.
    #[arg(long, value_enum)]
    pub topology: TopologyName,
    /// The generator's seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The domain file to write.
    #[arg(long, value_name = "FILE.toml")]
    pub out: PathBuf,
}

/// A topology the command line can name
/// (`dialnav_common::env::generate::Topology`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TopologyName {
    /// A corridor: each room joined to the next.
    Line,
    /// Every room joined to the entrance.
    Star,
    /// Rows of ⌈√N⌉ rooms, each joined to its right and lower neighbour.
    Grid,
    /// A random spanning tree and each further pair with probability 1/N.
    Random,
}

impl From<TopologyName> for dialnav_common::env::generate::Topology {
    fn from(t: TopologyName) -> Self {
        use dialnav_common::env::generate::Topology;
        match t {
            TopologyName::Line => Topology::Line,
            TopologyName::Star => Topology::Star,
            TopologyName::Grid => Topology::Grid,
            TopologyName::Random => Topology::Random,
        }
    }
}

/// Where the simulator's domain and config come from.
#[derive(Debug, Clone, Args)]
pub struct EnvArgs {
    /// Domain file (ENV_SPEC §1 schema); default: the paper's domain.
    #[arg(long, value_name = "FILE")]
    pub domain: Option<PathBuf>,
    /// Environment config TOML (EnvConfig fields); default: ENV_SPEC's values.
    #[arg(long, value_name = "FILE")]
    pub env_config: Option<PathBuf>,
}

/// `learner eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// The policy to evaluate: random, rd-el, rd-sr, or a learned joint or
    /// dp-p (from --checkpoint or --policy-server).
    #[arg(long, value_parser = one_of(&PolicyKind::ALL, PolicyKind::name))]
    pub policy: PolicyKind,
    /// Number of evaluation episodes.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// The evaluation set: episode i uses evaluation seed (S, i), never a
    /// training seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object on the last line instead of a table.
    #[arg(long)]
    pub json: bool,
    /// The checkpoint directory of a learned policy (`RUN_DIR/best`,
    /// `RUN_DIR/last`); its own domain and env config are used unless
    /// --domain or --env-config is given.
    #[arg(long, value_name = "PATH", conflicts_with = "policy_server")]
    pub checkpoint: Option<PathBuf>,
    /// Play the learned policy through a `learner serve-policy` server
    /// (`http://HOST:PORT`), one session per episode, on the episodes of
    /// --domain / --env-config (default: the paper's).
    #[arg(long, value_name = "URL")]
    pub policy_server: Option<String>,
    /// The bearer token file the policy server asks for.
    #[arg(long, value_name = "FILE", requires = "policy_server")]
    pub token_file: Option<PathBuf>,
    /// Also write every episode's statistics, one JSON object per line.
    #[arg(long, value_name = "FILE")]
    pub episodes_out: Option<PathBuf>,
    /// Torch threads for a learned policy's forward passes (1 to 256;
    /// default: torch's own choice, one per core).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}

/// `learner baselines`.
#[derive(Debug, Clone, Args)]
pub struct BaselinesArgs {
    /// Number of evaluation episodes per policy.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// The evaluation set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write `baselines.json` and `baselines.csv` into this directory.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Also evaluate the learned policy of this checkpoint directory
    /// (repeatable), on the same episodes.
    #[arg(long = "checkpoint", value_name = "PATH")]
    pub checkpoints: Vec<PathBuf>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}

/// `learner transcript`.
#[derive(Debug, Clone, Args)]
pub struct TranscriptArgs {
    /// The policy to run: random, rd-el, rd-sr, or a learned joint or dp-p
    /// (from --checkpoint).
    #[arg(long, value_parser = one_of(&PolicyKind::ALL, PolicyKind::name))]
    pub policy: PolicyKind,
    /// Which evaluation episode (the same episode `eval --seed 0` plays as
    /// its episode S).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The checkpoint directory of a learned policy.
    #[arg(long, value_name = "PATH")]
    pub checkpoint: Option<PathBuf>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}

/// `learner export`.
#[derive(Debug, Clone, Args)]
pub struct ExportArgs {
    /// The checkpoint directory of a learned policy (joint or dp-p).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The ONNX file to write; the sidecar goes beside it as FILE.json.
    #[arg(long, value_name = "FILE.onnx")]
    pub out: PathBuf,
    /// The ONNX operator set (14 to 21).
    #[arg(long, default_value_t = 17)]
    pub opset: i64,
    /// Also write FILE.trace.jsonl: this many episodes of evaluation set 1
    /// played by the checkpoint, every decision's input and logits (what a
    /// runtime running the model must reproduce).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub trace_episodes: usize,
}

/// The run options `learner local` and `learner serve` share.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Run config TOML (`[env]`, `[ppo]`, `[policy]`, `[train]`); keys it
    /// leaves out take the paper's values, or those of the preset it names
    /// on its first line (`preset = "tuned"`).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    pub config: Option<PathBuf>,
    /// A named config instead of --config: `paper` (the default),
    /// `annealed` (the learning rate decays linearly to 0), `tuned`
    /// (`annealed` with γ = 0.999) or `fast` (ours, for 1.5 M env steps: γ
    /// = 0.999, 16 environments, target KL 0.02, an annealed entropy bonus,
    /// an LSTM of 128, 5 epochs, truncated BPTT of 32 steps).
    #[arg(long, value_parser = one_of(&Preset::ALL, Preset::name))]
    pub preset: Option<Preset>,
    /// The method to train (overrides `train.method`).
    #[arg(long, value_parser = one_of(&Method::ALL, Method::name))]
    pub method: Option<Method>,
    /// Environment steps to train for (overrides `train.total_steps`; the paper: 5,000,000).
    #[arg(long)]
    pub total_steps: Option<u64>,
    /// The run's seed (overrides `train.seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Houses the evaluations play, held out from training (overrides
    /// `train.eval_houses`; comma-separated names of the domain's houses).
    #[arg(long, value_name = "HOUSE,...", value_delimiter = ',')]
    pub eval_houses: Option<Vec<String>>,
    /// The run directory; default `runs/<local|serve>-<method>-seed<S>`.
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its last checkpoint (`last/`, or
    /// `last.prev/` where a save stopped between its renames). `--resume
    /// auto`: continue where the directory holds a checkpoint, start fresh
    /// (from --config or --preset) where it is empty or absent, and refuse
    /// one that holds a run's files but no checkpoint (for restarts by a
    /// supervisor such as Kubernetes).
    #[arg(
        long,
        value_enum,
        value_name = "auto",
        num_args = 0..=1,
        require_equals = false,
        default_missing_value = "always"
    )]
    pub resume: Option<Resume>,
    /// Start a fresh run in a non-empty --run-dir: its old checkpoints
    /// (`best/`, `last/`, `*.prev/`) and `summary.json` are removed and the
    /// logs start empty (without it such a directory is refused).
    #[arg(long, conflicts_with = "resume")]
    pub overwrite: bool,
    /// Start this fresh run from the policy weights of a checkpoint
    /// directory (`RUN_DIR/best`, `RUN_DIR/last`): a curriculum, or
    /// fine-tuning under other `[env]`, `[ppo]` or `[train]` values. Its
    /// method and `[policy]` must be this run's and its domain give the same
    /// input width and action count; Adam's moments, the counters and the
    /// schedules start fresh. Recorded in `RUN_DIR/init_from.json`. A
    /// resumed run (`--resume`, or `--resume auto` finding a checkpoint)
    /// continues from its own weights instead.
    #[arg(long, value_name = "CHECKPOINT")]
    pub init_from: Option<PathBuf>,
    /// Domain file; default: the paper's domain.
    #[arg(long, value_name = "FILE")]
    pub domain: Option<PathBuf>,
    /// Where the model, the update and the optimizer live: `auto` (the
    /// first CUDA device when torch sees one, else the CPU), `cpu`, `cuda`
    /// or `cuda:N`. Not part of the run config: checkpoints load on any
    /// device. Evaluation, rollout workers and actors run on the CPU.
    #[arg(long, value_name = "DEVICE", default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
}

/// When `--resume` continues a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Resume {
    /// Always (`--resume` alone): the run directory must hold a checkpoint.
    #[value(hide = true)]
    Always,
    /// Where the run directory holds a checkpoint; fresh where it is empty.
    Auto,
}

/// How updates treat chunks of older policy versions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeName {
    /// Only chunks of the current version (reproducible with fixed seeds).
    Sync,
    /// Chunks up to --max-policy-lag versions old.
    Async,
}

/// `learner serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub run: RunArgs,
    /// gRPC address to listen on.
    #[arg(long, default_value = "0.0.0.0:50051", value_name = "ADDR")]
    pub listen: String,
    /// Address for Prometheus `/metrics` (none by default).
    #[arg(long, value_name = "ADDR")]
    pub metrics_listen: Option<String>,
    /// Actors to wait for before the first update.
    #[arg(long, default_value_t = 1)]
    pub min_actors: usize,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub access: AccessArgs,
    /// sync: updates use only the current version's chunks; async: chunks
    /// up to --max-policy-lag versions old.
    #[arg(long, value_enum, default_value_t = ModeName::Sync)]
    pub mode: ModeName,
    /// Async mode: most versions a chunk may lag the learner.
    #[arg(long, default_value_t = 2)]
    pub max_policy_lag: u32,
    /// Chunks the queue between the service and the engine holds.
    #[arg(long, default_value_t = 8)]
    pub queue_chunks: usize,
    /// Write RUN_DIR/last at least this often, in seconds (besides evaluations).
    #[arg(long, default_value_t = 60.0)]
    pub checkpoint_seconds: f64,
    /// Benchmark: accept and count chunks without training (the learner's
    /// ingest capacity; needs `--mode async`; pair with `actor bench-push`).
    #[arg(long)]
    pub ingest_only: bool,
    /// Sync mode: seconds env slots may stay free (their actor left, or too
    /// few actors joined) before the actors present take them over.
    #[arg(long, default_value_t = 5.0, value_name = "SECONDS")]
    pub slot_wait: f64,
    /// Open connections at most; one past it is closed at once.
    #[arg(long, default_value_t = 256, value_name = "N")]
    pub max_connections: usize,
    /// Calls (HTTP/2 streams) one connection may have open at once.
    #[arg(long, default_value_t = 16, value_name = "N")]
    pub max_streams_per_connection: u32,
    /// Seconds a new connection has to send the HTTP/2 preface and a first
    /// complete request before it is closed.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub handshake_timeout: f64,
    /// Seconds a push stream may go without a complete frame before it is
    /// ended (DEADLINE_EXCEEDED).
    #[arg(long, default_value_t = 60.0, value_name = "SECONDS")]
    pub push_idle_timeout: f64,
    /// Seconds a push may wait for a place in the learner's queue before it
    /// is refused (RESOURCE_EXHAUSTED: load shedding).
    #[arg(long, default_value_t = 30.0, value_name = "SECONDS")]
    pub push_queue_wait: f64,
    /// When the run reaches its total: `exit` (after telling the actors), or
    /// `hold` — keep `/metrics` (the final values) and the health service
    /// up, `dialnav.v1.Learner` NOT_SERVING, until SIGTERM or Ctrl-C (for a
    /// supervisor that would restart an exited learner).
    #[arg(long, value_parser = one_of(&WhenDone::ALL, WhenDone::name), default_value = "exit")]
    pub when_done: WhenDone,
    /// Seconds the engine may spend on one update (with its evaluation and
    /// checkpoint) before it counts as hung: `/healthz` on --metrics-listen
    /// answers 503 and `dialnav.v1.Learner`'s health NOT_SERVING. Waiting
    /// for actors never counts.
    #[arg(long, default_value_t = 300.0, value_name = "SECONDS")]
    pub stall_timeout: f64,
}

/// Who may call a gRPC server (`serve`, `serve-policy`): a shared token,
/// TLS, mutual TLS.
#[derive(Debug, Clone, Args)]
pub struct AccessArgs {
    /// File holding the shared bearer token every call must carry.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Serve gRPC over TLS with this certificate (PEM; with --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The TLS certificate's private key (PEM; with --tls-cert).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: clients must present a certificate signed by this CA
    /// (PEM; needs --tls-cert).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
}

/// `learner serve-policy`.
#[derive(Debug, Clone, Args)]
pub struct ServePolicyArgs {
    /// The checkpoint directory of the policy (`RUN_DIR/best`,
    /// `RUN_DIR/last`); its own domain and `[env]` (`max_steps`).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// gRPC address to listen on.
    #[arg(long, default_value = "127.0.0.1:50052", value_name = "ADDR")]
    pub listen: String,
    /// Address for Prometheus `/metrics` (none by default).
    #[arg(long, value_name = "ADDR")]
    pub metrics_listen: Option<String>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub access: AccessArgs,
    /// Sessions open at most; `OpenSession` past it is RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 1024, value_name = "N")]
    pub max_sessions: usize,
    /// Seconds a session may stay idle before it expires.
    #[arg(long, default_value_t = 600.0, value_name = "SECONDS")]
    pub session_ttl: f64,
    /// Turns of concurrent sessions decided in one forward pass at most.
    #[arg(long, default_value_t = 64, value_name = "N")]
    pub max_batch: usize,
}

/// The robot's policy in `learner play`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlayPolicy {
    /// RD+P (episode length).
    RdEl,
    /// RD+P (success rate).
    RdSr,
}

/// `learner play`.
#[derive(Debug, Clone, Args)]
#[group(id = "robot", required = true, args = ["checkpoint", "policy"])]
pub struct PlayArgs {
    /// The robot is this checkpoint's learned policy (its own domain and
    /// `[env]`).
    #[arg(long, value_name = "DIR", conflicts_with = "policy")]
    pub checkpoint: Option<PathBuf>,
    /// The robot is a rule baseline (on --domain / --env-config).
    #[arg(long, value_enum)]
    pub policy: Option<PlayPolicy>,
    /// Which episode: your requirements, where you start (evaluation
    /// episode S).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Tour this house instead of the episode's.
    #[arg(long, value_name = "NAME")]
    pub house: Option<String>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub env: EnvArgs,
}

/// `learner sweep`.
#[derive(Debug, Clone, Args)]
pub struct SweepArgs {
    /// The checkpoint directory of the learned policy (its own domain and
    /// `[env]`; its evaluation houses where it holds some out).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The `[env]` probability to vary.
    #[arg(long, value_parser = one_of(&SweepParam::ALL, SweepParam::name))]
    pub param: SweepParam,
    /// Its values, comma-separated (each within the field's range).
    #[arg(long, value_name = "V,...", value_delimiter = ',', required = true)]
    pub values: Vec<f64>,
    /// Evaluation episodes per method and value.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// The evaluation set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The directory for sweep.json, sweep.csv and sweep.svg.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

/// `learner report`.
#[derive(Debug, Clone, Args)]
pub struct ReportArgs {
    /// Directories `learner baselines --out` wrote (each with
    /// `baselines.json`); a method found in several is pooled across them.
    #[arg(required = true, value_name = "DIR")]
    pub dirs: Vec<PathBuf>,
    /// The SVG file to write.
    #[arg(long, value_name = "FILE.svg")]
    pub out: PathBuf,
    /// The figure's title.
    #[arg(
        long,
        default_value = "Success rate, episode length and proximity rate"
    )]
    pub title: String,
}

/// `learner plot`.
#[derive(Debug, Clone, Args)]
pub struct PlotArgs {
    /// Run directories (each with `evals.jsonl`).
    #[arg(required = true, value_name = "RUN_DIR")]
    pub runs: Vec<PathBuf>,
    /// The SVG file to write.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// The chart's title.
    #[arg(long, default_value = "Evaluation success rate")]
    pub title: String,
    /// One line per group instead of per run: the mean across its runs
    /// with a ± SE band (`preset`: per method and preset; `method`: per
    /// method).
    #[arg(long, value_parser = one_of(&GroupBy::ALL, GroupBy::name), value_name = "preset|method")]
    pub group_by: Option<GroupBy>,
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    fn device_of(args: &[&str]) -> Result<DeviceChoice, clap::Error> {
        let cli = Cli::try_parse_from(std::iter::once("learner").chain(args.iter().copied()))?;
        match cli.command {
            Command::Local(run) => Ok(run.device),
            Command::Serve(serve) => Ok(serve.run.device),
            other => panic!("not a run: {other:?}"),
        }
    }

    #[test]
    fn device_parses_on_local_and_serve() {
        for sub in ["local", "serve"] {
            assert_eq!(device_of(&[sub]).unwrap(), DeviceChoice::Auto, "{sub}");
            for (value, choice) in [
                ("auto", DeviceChoice::Auto),
                ("cpu", DeviceChoice::Cpu),
                ("cuda", DeviceChoice::Cuda(None)),
                ("cuda:0", DeviceChoice::Cuda(Some(0))),
                ("cuda:3", DeviceChoice::Cuda(Some(3))),
            ] {
                assert_eq!(device_of(&[sub, "--device", value]).unwrap(), choice);
            }
        }
    }

    #[test]
    fn overwrite_parses_on_local_and_serve_and_conflicts_with_resume() {
        for sub in ["local", "serve"] {
            let cli = Cli::try_parse_from(["learner", sub, "--overwrite"]).unwrap();
            let run = match cli.command {
                Command::Local(run) => run,
                Command::Serve(serve) => serve.run,
                other => panic!("not a run: {other:?}"),
            };
            assert!(run.overwrite && run.resume.is_none(), "{sub}");
            let e = Cli::try_parse_from(["learner", sub, "--overwrite", "--resume"]).unwrap_err();
            assert_eq!(e.kind(), clap::error::ErrorKind::ArgumentConflict, "{sub}");
            assert_eq!(e.exit_code(), 2, "{sub}");
        }
    }

    #[test]
    fn resume_alone_always_resumes_and_takes_auto() {
        let resume_of = |args: &[&str]| -> Result<Option<Resume>, clap::Error> {
            let cli = Cli::try_parse_from(std::iter::once("learner").chain(args.iter().copied()))?;
            match cli.command {
                Command::Local(run) => Ok(run.resume),
                Command::Serve(serve) => Ok(serve.run.resume),
                other => panic!("not a run: {other:?}"),
            }
        };
        for sub in ["local", "serve"] {
            assert_eq!(resume_of(&[sub]).unwrap(), None);
            assert_eq!(resume_of(&[sub, "--resume"]).unwrap(), Some(Resume::Always));
            assert_eq!(
                resume_of(&[sub, "--resume", "--seed", "3"]).unwrap(),
                Some(Resume::Always)
            );
            assert_eq!(
                resume_of(&[sub, "--resume", "auto"]).unwrap(),
                Some(Resume::Auto)
            );
            assert_eq!(
                resume_of(&[sub, "--resume=auto"]).unwrap(),
                Some(Resume::Auto)
            );
            let e = resume_of(&[sub, "--resume", "sometimes"]).unwrap_err();
            assert_eq!(e.exit_code(), 2);
            assert!(e.to_string().contains("sometimes"), "{e}");
        }
    }

    #[test]
    fn a_bad_device_is_a_usage_error_naming_the_value() {
        for value in ["gpu", "cuda:", "cuda:-1", "Cuda"] {
            let e = device_of(&["local", "--device", value]).unwrap_err();
            assert_eq!(e.exit_code(), 2, "{value}");
            let text = e.to_string();
            assert!(text.contains(value) && text.contains("--device"), "{text}");
        }
    }
}
