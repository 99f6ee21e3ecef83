//! `learner sweep`: a checkpoint and the baselines as one `[env]`
//! probability varies; a line per value and the files written.

use std::io::Write;

use crate::cli::args::SweepArgs;
use crate::cli::validate;
use crate::run::error::LearnerError;

/// Runs the sweep, writes its files, prints a line per value.
pub fn run(args: &SweepArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let episodes = validate::episodes(args.episodes)?;
    let sweep = crate::report::sweep::sweep(
        &args.checkpoint,
        args.param,
        &args.values,
        episodes,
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
