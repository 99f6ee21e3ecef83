//! `learner baselines`: every rule policy, and learned policies from
//! checkpoints, on the same evaluation episodes in one table, with a mean
//! across seeds for each group of checkpoints of one method and preset;
//! optionally JSON and CSV files.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::Path;

use dialnav_common::env::eval::{RulePolicy, evaluate_rule};
use dialnav_common::env::stats::{EvalReport, across_seeds};

use crate::cli::args::BaselinesArgs;
use crate::cli::validate;
use crate::policies::{Method, PolicyKind};
use crate::report::plot::RunIdentity;
use crate::report::tables;
use crate::run::error::LearnerError;
use crate::run::learned::{evaluate_model, load_policy};

/// `learner baselines`: every rule policy in one table, optionally JSON and
/// CSV files.
pub fn run(args: &BaselinesArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    validate::episodes(args.episodes)?;
    let sim = validate::sim(&args.env)?;
    let mut labelled: Vec<(String, EvalReport)> = Vec::new();
    // What each checkpoint's run is (method, preset, seed), for the means.
    let mut identities: Vec<RunIdentity> = Vec::new();
    for dir in &args.checkpoints {
        let (config, trained_on, model) = load_policy(dir)?;
        let method = config.train.method;
        if trained_on.actions() != sim.actions()
            || trained_on.config().max_steps != sim.config().max_steps
        {
            return Err(LearnerError::Option {
                option: "--checkpoint",
                message: format!("{} was trained on a domain of another shape", dir.display()),
            });
        }
        tracing::info!(
            policy = method.name(),
            episodes = args.episodes,
            "evaluating"
        );
        let r = evaluate_model(&sim, method, model, args.episodes, args.seed, method.name());
        identities.push(RunIdentity::of(&config));
        labelled.push((
            format!(
                "{} ({})",
                PolicyKind::Learned(method).paper_name(),
                dir.display()
            ),
            r,
        ));
    }
    // A mean row per group of runs pooled — one method and one preset (or
    // config of its own), as `learner plot --group-by preset` pools them —
    // of two or more checkpoints.
    let mut groups: BTreeMap<String, (Method, Vec<usize>)> = BTreeMap::new();
    for (i, id) in identities.iter().enumerate() {
        groups
            .entry(id.group_label())
            .or_insert((id.method, Vec::new()))
            .1
            .push(i);
    }
    for (label, (method, members)) in groups {
        if members.len() < 2 {
            continue;
        }
        let distinct: BTreeSet<u64> = members.iter().map(|&i| identities[i].seed).collect();
        if distinct.len() < members.len() {
            // Two checkpoints of one seed (say a run's best and last) are not
            // independent samples: no standard error across seeds from them.
            tracing::warn!(
                group = label,
                checkpoints = members.len(),
                seeds = distinct.len(),
                "checkpoints share training seeds: no mean-across-seeds row"
            );
            continue;
        }
        let runs: Vec<&EvalReport> = members.iter().map(|&i| &labelled[i].1).collect();
        let mean = across_seeds(method.name(), &runs);
        labelled.push((
            format!("{label} (mean ± SE across {} seeds)", runs.len()),
            mean,
        ));
    }
    for p in RulePolicy::ALL {
        tracing::info!(policy = p.name(), episodes = args.episodes, "evaluating");
        labelled.push((
            p.paper_name().to_owned(),
            evaluate_rule(&sim, p, args.episodes, args.seed),
        ));
    }
    writeln!(
        out,
        "{} evaluation episodes per policy on {} (evaluation set {})",
        args.episodes,
        sim.domain().source,
        args.seed
    )?;
    writeln!(out, "{}", tables::table(&labelled))?;
    if let Some(dir) = &args.out {
        let reports: Vec<EvalReport> = labelled.into_iter().map(|(_, r)| r).collect();
        write_file(
            &dir.join("baselines.json"),
            &serde_json::to_string_pretty(&reports).expect("reports serialize"),
        )?;
        write_file(&dir.join("baselines.csv"), &tables::csv(&reports))?;
        writeln!(
            out,
            "wrote {}/baselines.json and baselines.csv",
            dir.display()
        )?;
    }
    Ok(())
}

fn write_file(path: &Path, text: &str) -> Result<(), LearnerError> {
    let write = || -> std::io::Result<()> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(path, text)
    };
    write().map_err(|source| LearnerError::Write {
        path: path.to_path_buf(),
        source,
    })
}
