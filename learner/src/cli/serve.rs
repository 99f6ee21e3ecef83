//! `learner serve`: binds the listeners, prints their addresses, trains
//! behind gRPC until the total steps or SIGTERM / Ctrl-C (then a final
//! checkpoint).

use std::io::Write;

use crate::cli::args::ServeArgs;
use crate::cli::validate;
use crate::net;
use crate::run::error::LearnerError;
use crate::run::run_dir::Summary;

/// Serves the run; returns its summary.
pub fn run(args: &ServeArgs, out: &mut impl Write) -> Result<Summary, LearnerError> {
    let (config, opts) = validate::run(&args.run, "serve", validate::chunks(args.mode))?;
    let options = validate::serve(args)?;
    let open_to_all = options.tls.is_none() && options.token.is_none();
    validate::serve_on(
        &args.listen,
        args.metrics_listen.as_deref(),
        open_to_all,
        "join and push",
        out,
        |listeners| crate::serve::serve(listeners, config, opts, options, net::stop_signal()),
    )
}
