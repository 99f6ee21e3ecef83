//! `learner plot`: learning curves of run directories as SVG.

use std::io::Write;

use crate::cli::args::PlotArgs;
use crate::run::error::LearnerError;

/// Writes the SVG and says where.
pub fn run(args: &PlotArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    crate::report::plot::plot(&args.runs, &args.out, &args.title, args.group_by)?;
    writeln!(out, "wrote {}", args.out.display())?;
    Ok(())
}
