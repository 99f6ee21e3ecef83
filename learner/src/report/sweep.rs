//! `learner sweep`: a checkpoint's learned policy and the rule baselines
//! evaluated while one probability of the simulator (`[env]`) varies — the
//! same evaluation episodes at every value — written as a table (JSON, CSV)
//! and an SVG plot of success rate against the value, ± SE.

use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;

use dialnav_common::env::config::EnvConfig;
use dialnav_common::env::eval::{RulePolicy, evaluate_rule};
use dialnav_common::env::sim::Sim;
use dialnav_common::env::stats::EvalReport;
use serde::Serialize;

use crate::policies::PolicyKind;
use crate::report::plot::{Curve, XAxis, write_svg};
use crate::run::error::{Input, LearnerError};
use crate::run::learned::{evaluate_model, load_policy};

/// A probability of `[env]` that a sweep can vary (ENV_SPEC §4's names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SweepParam {
    /// The user hears the robot in the same room.
    PHearSameRoom,
    /// The user hears the robot from another room.
    PHearOtherRoom,
    /// The user's feedback is flipped.
    PFeedbackFlip,
    /// A goto reaches the next room.
    PNavSuccess,
    /// A following user goes elsewhere.
    PUserFollowNoise,
    /// The user follows without guidance.
    PUserFollowUnguided,
    /// The user wanders off.
    PUserWander,
    /// The user starts with the robot.
    PUserStartWithRobot,
}

impl SweepParam {
    /// Every probability a sweep can vary.
    pub const ALL: [SweepParam; 8] = [
        SweepParam::PHearSameRoom,
        SweepParam::PHearOtherRoom,
        SweepParam::PFeedbackFlip,
        SweepParam::PNavSuccess,
        SweepParam::PUserFollowNoise,
        SweepParam::PUserFollowUnguided,
        SweepParam::PUserWander,
        SweepParam::PUserStartWithRobot,
    ];

    /// The `[env]` field's name.
    pub fn name(self) -> &'static str {
        match self {
            SweepParam::PHearSameRoom => "p_hear_same_room",
            SweepParam::PHearOtherRoom => "p_hear_other_room",
            SweepParam::PFeedbackFlip => "p_feedback_flip",
            SweepParam::PNavSuccess => "p_nav_success",
            SweepParam::PUserFollowNoise => "p_user_follow_noise",
            SweepParam::PUserFollowUnguided => "p_user_follow_unguided",
            SweepParam::PUserWander => "p_user_wander",
            SweepParam::PUserStartWithRobot => "p_user_start_with_robot",
        }
    }

    /// `env` with this field set to `value`.
    pub fn set(self, env: &EnvConfig, value: f64) -> EnvConfig {
        let mut env = env.clone();
        let field = match self {
            SweepParam::PHearSameRoom => &mut env.p_hear_same_room,
            SweepParam::PHearOtherRoom => &mut env.p_hear_other_room,
            SweepParam::PFeedbackFlip => &mut env.p_feedback_flip,
            SweepParam::PNavSuccess => &mut env.p_nav_success,
            SweepParam::PUserFollowNoise => &mut env.p_user_follow_noise,
            SweepParam::PUserFollowUnguided => &mut env.p_user_follow_unguided,
            SweepParam::PUserWander => &mut env.p_user_wander,
            SweepParam::PUserStartWithRobot => &mut env.p_user_start_with_robot,
        };
        *field = value;
        env
    }
}

/// One value of the sweep and every method's evaluation at it.
#[derive(Debug, Clone, Serialize)]
pub struct SweepPoint {
    /// The value of the parameter.
    pub value: f64,
    /// The learned policy's, then the rule baselines'.
    pub reports: Vec<EvalReport>,
}

/// The whole sweep (`sweep.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Sweep {
    /// The parameter varied.
    pub param: SweepParam,
    /// The checkpoint evaluated.
    pub checkpoint: String,
    /// Episodes per method and value.
    pub episodes: usize,
    /// The evaluation set.
    pub eval_set: u64,
    /// Value by value.
    pub points: Vec<SweepPoint>,
}

/// Evaluates the checkpoint in `dir` and the rule baselines at each of
/// `values` of `param` (the checkpoint's own `[env]` otherwise, its
/// evaluation houses), `episodes` arg-max episodes of evaluation set
/// `eval_set` each. A value out of the field's range is refused (exit 2)
/// before anything runs.
pub fn sweep(
    dir: &Path,
    param: SweepParam,
    values: &[f64],
    episodes: usize,
    eval_set: u64,
) -> Result<Sweep, LearnerError> {
    let (config, sim, model) = load_policy(dir)?;
    let method = config.train.method;
    let envs = values
        .iter()
        .map(|&v| {
            let env = param.set(sim.config(), v);
            Sim::new(sim.domain_arc(), env, "sweep").map_err(|e| LearnerError::Invalid {
                input: Input::SweepValue,
                message: format!("{} = {v}: {e}", param.name()),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut points = Vec::new();
    for (&value, sim) in values.iter().zip(envs) {
        tracing::info!(param = param.name(), value, "evaluating");
        let sim = Arc::new(sim);
        let mut reports = vec![evaluate_model(
            &sim,
            method,
            model.cpu_copy(),
            episodes,
            eval_set,
            method.name(),
        )];
        for p in RulePolicy::ALL {
            reports.push(evaluate_rule(&sim, p, episodes, eval_set));
        }
        points.push(SweepPoint { value, reports });
    }
    Ok(Sweep {
        param,
        checkpoint: dir.display().to_string(),
        episodes,
        eval_set,
        points,
    })
}

impl Sweep {
    /// One CSV row per value and method: the value, then a report's
    /// columns ([`crate::report::tables::CSV_HEADER`]).
    pub fn csv(&self) -> String {
        let mut out = format!(
            "{},{}\n",
            self.param.name(),
            crate::report::tables::CSV_HEADER
        );
        for p in &self.points {
            for r in &p.reports {
                let _ = writeln!(out, "{},{}", p.value, crate::report::tables::csv_cells(r));
            }
        }
        out
    }

    /// Success rate against the value, one line per method (± SE band).
    pub fn curves(&self) -> Vec<Curve> {
        let Some(first) = self.points.first() else {
            return Vec::new();
        };
        (0..first.reports.len())
            .map(|i| {
                let policy = &first.reports[i].policy;
                let label = policy_label(policy);
                Curve {
                    label,
                    points: self
                        .points
                        .iter()
                        .map(|p| (p.value, p.reports[i].success_rate, p.reports[i].success_se))
                        .collect(),
                }
            })
            .collect()
    }

    /// Writes `sweep.json`, `sweep.csv` and `sweep.svg` into `out`.
    pub fn write(&self, out: &Path) -> Result<(), LearnerError> {
        std::fs::create_dir_all(out).map_err(crate::run::error::write_err(out))?;
        let json = serde_json::to_string_pretty(self).expect("sweeps serialize");
        for (name, text) in [("sweep.json", json + "\n"), ("sweep.csv", self.csv())] {
            let path = out.join(name);
            std::fs::write(&path, text).map_err(crate::run::error::write_err(&path))?;
        }
        write_svg(
            &self.curves(),
            &out.join("sweep.svg"),
            &format!(
                "Success rate as {} varies ({} episodes per point)",
                self.param.name(),
                self.episodes
            ),
            XAxis::Value(self.param.name()),
        )
    }
}

/// A report's policy as the paper names it.
fn policy_label(policy: &str) -> String {
    PolicyKind::from_name(policy).map_or_else(|| policy.to_owned(), |p| p.paper_name().to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_param_sets_its_own_field() {
        for p in SweepParam::ALL {
            let env = p.set(&EnvConfig::default(), 0.123);
            let text = toml::to_string(&env).unwrap();
            let line = format!("{} = 0.123", p.name());
            assert!(text.contains(&line), "{p:?}: {text}");
            assert_eq!(
                text.matches("0.123").count(),
                1,
                "{p:?} set another field too"
            );
            assert_eq!(
                SweepParam::ALL
                    .iter()
                    .filter(|q| q.name() == p.name())
                    .count(),
                1
            );
        }
    }
}
