//! `learner serve-policy`: loads the checkpoint, binds the listeners,
//! prints their addresses, serves the policy until SIGTERM or Ctrl-C.

use std::io::Write;

use crate::cli::args::ServePolicyArgs;
use crate::cli::validate;
use crate::net;
use crate::policy_server::ServedPolicy;
use crate::run::error::LearnerError;
use crate::run::learned::load_policy;

/// Serves until the stop signal.
pub fn run(args: &ServePolicyArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let options = validate::serve_policy(args)?;
    let open_to_all = options.tls.is_none() && options.token.is_none();
    let (config, sim, model) = load_policy(&args.checkpoint)?;
    validate::serve_on(
        &args.listen,
        args.metrics_listen.as_deref(),
        open_to_all,
        "open sessions",
        out,
        |listeners| {
            tracing::info!(checkpoint = %args.checkpoint.display(), method = config.train.method.name(), "serving the policy");
            crate::policy_server::serve_policy(
                listeners,
                ServedPolicy {
                    method: config.train.method,
                    sim,
                    model,
                },
                options,
                net::stop_signal(),
            )
        },
    )
}
