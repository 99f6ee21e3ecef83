//! The learner's subcommands, each a function from parsed options to its
//! output on stdout.

use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use dialnav_common::act::{Action, feedback_act};
use dialnav_common::config::EnvConfig;
use dialnav_common::domain::Domain;
use dialnav_common::eval::{RulePolicy, StepRecord, evaluate_rule, run_episode};
use dialnav_common::ids::{EntityId, HouseId};
use dialnav_common::metrics::EvalReport;
use dialnav_common::seeds::eval_episode_seed;
use dialnav_common::sim::Sim;

use crate::LearnerError;
use crate::cli::{BaselinesArgs, Command, EnvArgs, EvalArgs, TranscriptArgs};
use crate::report;

/// Runs one subcommand.
pub fn run(command: Command, out: &mut impl Write) -> Result<(), LearnerError> {
    match command {
        Command::Eval(args) => eval(&args, out),
        Command::Baselines(args) => baselines(&args, out),
        Command::Transcript(args) => transcript(&args, out),
        Command::Info => info(out),
    }
}

/// Loads the domain and config the options name (or the defaults) and
/// builds the simulator.
pub fn load_sim(env: &EnvArgs) -> Result<Sim, LearnerError> {
    let domain = match &env.domain {
        Some(path) => Domain::load(path)?,
        None => Domain::paper(),
    };
    let (config, source) = match &env.env_config {
        Some(path) => (EnvConfig::load(path)?, path.display().to_string()),
        None => (EnvConfig::default(), "<defaults>".to_owned()),
    };
    Ok(Sim::new(Arc::new(domain), config, &source)?)
}

fn check_episodes(episodes: usize) -> Result<(), LearnerError> {
    if episodes == 0 {
        return Err(LearnerError::Option {
            option: "--episodes",
            message: "must be at least 1".into(),
        });
    }
    Ok(())
}

/// `learner eval`: a table, or one JSON object on the last line.
pub fn eval(args: &EvalArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    check_episodes(args.episodes)?;
    let sim = load_sim(&args.env)?;
    let policy = RulePolicy::from(args.policy);
    tracing::info!(
        policy = policy.name(),
        episodes = args.episodes,
        seed = args.seed,
        "evaluating"
    );
    let r = evaluate_rule(&sim, policy, args.episodes, args.seed);
    if args.json {
        writeln!(
            out,
            "{}",
            serde_json::to_string(&r).expect("reports serialize")
        )?;
    } else {
        writeln!(
            out,
            "{}",
            report::table(&[(policy.paper_name().to_owned(), r)])
        )?;
    }
    Ok(())
}

/// Every rule-based policy.
pub const RULE_POLICIES: [RulePolicy; 3] = [RulePolicy::Random, RulePolicy::RdEl, RulePolicy::RdSr];

/// `learner baselines`: every rule policy in one table, optionally JSON and
/// CSV files.
pub fn baselines(args: &BaselinesArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    check_episodes(args.episodes)?;
    let sim = load_sim(&args.env)?;
    let reports: Vec<EvalReport> = RULE_POLICIES
        .iter()
        .map(|&p| {
            tracing::info!(policy = p.name(), episodes = args.episodes, "evaluating");
            evaluate_rule(&sim, p, args.episodes, args.seed)
        })
        .collect();
    let labelled: Vec<(String, EvalReport)> = RULE_POLICIES
        .iter()
        .zip(&reports)
        .map(|(p, r)| (p.paper_name().to_owned(), r.clone()))
        .collect();
    writeln!(
        out,
        "{} evaluation episodes per policy on {} (evaluation set {})",
        args.episodes,
        sim.domain().source,
        args.seed
    )?;
    writeln!(out, "{}", report::table(&labelled))?;
    if let Some(dir) = &args.out {
        write_file(
            &dir.join("baselines.json"),
            &serde_json::to_string_pretty(&reports).expect("reports serialize"),
        )?;
        write_file(&dir.join("baselines.csv"), &report::csv(&reports))?;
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

/// `learner transcript`: one episode as the paper's dialog example.
pub fn transcript(args: &TranscriptArgs, out: &mut impl Write) -> Result<(), LearnerError> {
    let sim = load_sim(&args.env)?;
    let policy = RulePolicy::from(args.policy);
    let seed = eval_episode_seed(0, args.seed);
    let d = sim.domain();
    let start = sim.new_state(seed);
    let house = start.house();
    let requirements: Vec<String> = start
        .requirements()
        .map(|e: EntityId| {
            let entity = &d.entities[e.index()];
            let wanted = &entity.values[usize::from(start.required_value(e).unwrap_or(0))];
            format!(
                "{}-{}={} (house: {})",
                d.room_name(entity.room),
                entity.slot,
                wanted,
                d.value_name(house, e)
            )
        })
        .collect();
    let mut lines = vec![
        format!(
            "{} on evaluation episode {} (seed {seed:#018x})",
            policy.paper_name(),
            args.seed
        ),
        format!(
            "house {}; the user requires {}",
            d.house(house).name,
            requirements.join(", ")
        ),
        format!(
            "start: robot in {}, user in {}",
            d.room_name(start.robot_room()),
            d.room_name(start.user_room())
        ),
    ];
    let mut ret = 0.0f32;
    let mut last = Action::Stay;
    let mut agent = policy.agent(&sim);
    let (end, stats) = run_episode(&sim, &mut agent, seed, |_, s: &StepRecord| {
        ret += s.reward;
        last = s.action;
        lines.push(step_lines(&sim, house, s));
    });
    let (delivered, required) = end.delivered_count();
    lines.push(format!(
        "outcome: {} after {} steps ({}), {delivered}/{required} requirements delivered, proximity rate {:.2}, return {ret:.2}",
        if stats.success { "success" } else { "failure" },
        stats.length,
        if last == Action::Report { "reported" } else { "truncated" },
        stats.proximity_rate,
    ));
    for line in lines {
        writeln!(out, "{line}")?;
    }
    Ok(())
}

fn step_lines(sim: &Sim, house: HouseId, s: &StepRecord) -> String {
    let d = sim.domain();
    format!(
        "t={:>2}  Robot: [{}]\n      User:  [{}] [{}]\n      rooms: robot {}, user {}; reward {:+.2}",
        s.t,
        s.action.act(d, house),
        feedback_act(d, house, s.action, s.feedback),
        s.user_move.act(d),
        d.room_name(s.robot_room),
        d.room_name(s.user_room),
        s.reward,
    )
}

/// `learner info`: the libtorch this binary loaded, and a tensor computed
/// with it.
pub fn info(out: &mut impl Write) -> Result<(), LearnerError> {
    let t = tch::Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
    let sum = t.f_sum(tch::Kind::Float)?.f_double_value(&[])?;
    writeln!(out, "dialnav {}", env!("CARGO_PKG_VERSION"))?;
    writeln!(out, "libtorch: loaded, 1 + 2 + 3 = {sum}")?;
    writeln!(
        out,
        "threads: {} intra-op, {} inter-op",
        tch::get_num_threads(),
        tch::get_num_interop_threads()
    )?;
    writeln!(
        out,
        "cuda: {} ({} device(s)), mkl: {}, openmp: {}",
        tch::Cuda::is_available(),
        tch::Cuda::device_count(),
        tch::utils::has_mkl(),
        tch::utils::has_openmp()
    )?;
    Ok(())
}
