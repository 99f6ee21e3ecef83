//! The `learner` command line: [`args`] (clap types), [`validate`] (every
//! option checked and resolved, once) and one handler per subcommand, each
//! a function from parsed options to its output on stdout.

pub mod args;
mod baselines;
mod eval;
mod export;
mod houses;
mod info;
mod local;
mod play;
mod plot;
mod report;
mod serve;
mod serve_policy;
mod sweep;
mod transcript;
pub mod validate;

use std::io::Write;

use crate::cli::args::{Command, HousesCommand};
use crate::run::error::LearnerError;

/// Runs one subcommand.
pub fn run(command: Command, out: &mut impl Write) -> Result<(), LearnerError> {
    let done = match command {
        Command::Eval(args) => eval::run(&args, out),
        Command::Baselines(args) => baselines::run(&args, out),
        Command::Transcript(args) => transcript::run(&args, out),
        Command::Export(args) => export::run(&args, out),
        Command::Local(args) => local::run(&args, out).map(|_| ()),
        Command::Serve(args) => serve::run(&args, out).map(|_| ()),
        Command::ServePolicy(args) => serve_policy::run(&args, out),
        Command::Play(args) => play::run(&args, &mut std::io::stdin().lock(), out),
        Command::Plot(args) => plot::run(&args, out),
        Command::Report(args) => report::run(&args, out),
        Command::Sweep(args) => sweep::run(&args, out),
        Command::Info => info::run(out),
        Command::Houses(HousesCommand::Generate(args)) => houses::generate(&args, out),
    };
    done.map_err(validate::in_flag_terms)
}
