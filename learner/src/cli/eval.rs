//! `learner eval`: one policy on the fixed evaluation episodes — a rule,
//! a checkpoint's learned policy, or a policy server's — as a table or one
//! JSON object.

use std::io::Write;

use dialnav_common::env::eval::evaluate;
use dialnav_common::env::stats::EvalReport;

use crate::cli::args::EvalArgs;
use crate::cli::validate;
use crate::policies::PolicyKind;
use crate::policy_server::client::RemoteAgent;
use crate::report::tables::table;
use crate::run::error::{LearnerError, write_err};
use crate::run::learned::model_episodes;

/// `learner eval`: a table, or one JSON object on the last line.
pub fn run(args: &EvalArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    validate::episodes(args.episodes)?;
    if let Some(n) = validate::threads(args.threads)? {
        tch::set_num_threads(n);
    }
    let kind = args.policy;
    let (name, episodes) = match kind {
        PolicyKind::Rule(policy) => {
            if args.policy_server.is_some() {
                return Err(LearnerError::Option {
                    option: "--policy-server",
                    message: format!("policy {} is rule-based: it runs here", policy.name()),
                });
            }
            let sim = validate::sim(&args.env)?;
            tracing::info!(
                policy = policy.name(),
                episodes = args.episodes,
                seed = args.seed,
                "evaluating"
            );
            let mut agent = policy.agent(&sim);
            (
                policy.name(),
                evaluate(&sim, &mut agent, args.episodes, args.seed),
            )
        }
        PolicyKind::Learned(method) => match &args.policy_server {
            Some(url) => {
                let sim = validate::sim(&args.env)?;
                let token = validate::token_file(args.token_file.as_deref())?;
                let mut agent = RemoteAgent::connect(url, token, method.name(), &sim)?;
                let episodes = evaluate(&sim, &mut agent, args.episodes, args.seed);
                agent.finish()?;
                (method.name(), episodes)
            }
            None => {
                let (sim, method, model) =
                    validate::learned(Some(method), args.checkpoint.as_deref(), &args.env)?;
                (
                    method.name(),
                    model_episodes(&sim, method, model, args.episodes, args.seed),
                )
            }
        },
    };
    if let Some(path) = &args.episodes_out {
        let mut text = String::new();
        for e in &episodes {
            text.push_str(&serde_json::to_string(e).expect("episode stats serialize"));
            text.push('\n');
        }
        std::fs::write(path, text).map_err(write_err(path))?;
    }
    let r = EvalReport::from_episodes(name, &episodes);
    if args.json {
        writeln!(
            out,
            "{}",
            serde_json::to_string(&r).expect("reports serialize")
        )?;
    } else {
        writeln!(out, "{}", table(&[(kind.paper_name().to_owned(), r)]))?;
    }
    Ok(())
}
