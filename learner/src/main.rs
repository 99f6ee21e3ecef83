//! `learner`: parses the command line, runs the subcommand, maps errors to
//! exit codes (2: bad input, 1: anything else). Logs go to stderr through
//! tracing (`RUST_LOG` sets the level; default `warn`).

use std::process::ExitCode;

use clap::Parser;
use dialnav_learner::cli::args::Cli;
use dialnav_learner::run::error::LearnerError;

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    match dialnav_learner::cli::run(cli.command, &mut std::io::stdout()) {
        Ok(()) => ExitCode::SUCCESS,
        // A closed pipe (`learner ... | head`) is the reader's choice, not a failure.
        Err(LearnerError::Output(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
