//! `actor`: parses the command line and runs the subcommand; bad input
//! exits 2.

use std::process::ExitCode;
use std::sync::Arc;

use clap::{Parser, Subcommand};
use dialnav_common::sim::Sim;

/// Runs simulator batches for dialnav.
#[derive(Debug, Parser)]
#[command(name = "actor", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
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
}

fn main() -> ExitCode {
    match Cli::parse().command {
        Command::Bench { envs, steps, seed } => {
            if envs == 0 || steps == 0 {
                eprintln!("error: --envs and --steps must be at least 1");
                return ExitCode::from(2);
            }
            let report = dialnav_actor::bench(Arc::new(Sim::paper()), envs, steps, seed);
            println!(
                "{}",
                serde_json::to_string(&report).expect("reports serialize")
            );
            ExitCode::SUCCESS
        }
    }
}
