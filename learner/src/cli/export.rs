//! `learner export`: a checkpoint's actor as an ONNX model and its sidecar
//! JSON (and, with `--trace-episodes`, a trace of evaluation episodes);
//! prints where each went.

use std::io::Write;

use crate::cli::args::ExportArgs;
use crate::cli::validate;
use crate::export::export;
use crate::run::error::LearnerError;

/// `learner export`: one line per file written.
pub fn run(args: &ExportArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let opset = validate::opset(args.opset)?;
    validate::onnx_out(&args.out)?;
    let done = export(&args.checkpoint, &args.out, opset, args.trace_episodes)?;
    writeln!(
        out,
        "model: {} ({} policy, {} env steps, opset {})",
        done.model.display(),
        done.method.name(),
        done.env_steps,
        opset.version()
    )?;
    writeln!(out, "sidecar: {}", done.sidecar.display())?;
    if let Some(trace) = &done.trace {
        writeln!(
            out,
            "trace: {} ({} episodes)",
            trace.display(),
            args.trace_episodes
        )?;
    }
    Ok(())
}
