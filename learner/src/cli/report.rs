//! `learner report`: the paper's Fig. 3 from `learner baselines --out`
//! directories, and a line per bar.

use std::io::Write;

use crate::cli::args::ReportArgs;
use crate::run::error::LearnerError;

/// Draws the figure and prints each bar's metrics.
pub fn run(args: &ReportArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let bars = crate::report::fig3::report(&args.dirs, &args.out, &args.title)?;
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
