//! `learner local`: trains in one process until the total steps or SIGTERM
//! / Ctrl-C (then a final checkpoint); a second signal ends it at once.

use std::io::Write;

use crate::cli::args::RunArgs;
use crate::cli::validate;
use crate::net;
use crate::run::error::LearnerError;
use crate::run::local::{StopRequest, run_local_until};
use crate::run::run_dir::Summary;
use crate::train::ppo::Chunks;

/// Trains; prints progress and the summary.
pub fn run(args: &RunArgs, out: &mut impl Write) -> Result<Summary, LearnerError> {
    let (config, opts) = validate::run(args, "local", Chunks::OnPolicy)?;
    // The signal is watched on a runtime thread of its own; training stays
    // on this one.
    let runtime = net::runtime(1)?;
    let stop = StopRequest::new();
    let watcher = runtime.spawn({
        let stop = stop.clone();
        async move {
            net::stop_signal().await;
            tracing::warn!(
                "stop requested: the run ends after the update in progress, with a final checkpoint (a second Ctrl-C ends it at once)"
            );
            stop.request();
            // The update in progress cannot be interrupted: a person who
            // does not want to wait for it presses Ctrl-C again, and the
            // process ends as an unhandled SIGINT ends one, by the signal
            // (a shell reports 130). Not `exit`: its atexit handlers would
            // tear libtorch down under the update still running. The last
            // checkpoint written stays whole (saves are atomic).
            net::stop_signal().await;
            tracing::error!("second stop signal: exiting without a final checkpoint");
            let _ = signal_hook::low_level::emulate_default_handler(signal_hook::consts::SIGINT);
            // Not reached: the default action of SIGINT ends the process.
            signal_hook::low_level::abort();
        }
    });
    let result = run_local_until(&config, &opts, &stop, out);
    watcher.abort();
    // Aborted, or done after setting the flag: either way it has ended.
    let _ = runtime.block_on(watcher);
    result
}
