//! Learning curves as SVG: evaluation success rate against environment
//! steps, one line per run directory (its `evals.jsonl`), labelled from the
//! run's own `config.toml` — method, preset, seed — or, grouped by preset or
//! by method, one line per group: the mean across its runs with a ± SE band.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::policies::Method;
use crate::policies::PolicyKind;
use crate::run::error::{Input, LearnerError};
use crate::train::config::{Preset, RunConfig};

/// One line: `(env steps, success rate, its standard error)` per point (SE
/// 0 for a single run).
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// The legend label.
    pub label: String,
    /// The points, in env-step order.
    pub points: Vec<(f64, f64, f64)>,
}

/// What a run is, from its `config.toml`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunIdentity {
    /// The method trained.
    pub method: Method,
    /// The preset its learning settings are (`None`: its own config).
    pub preset: Option<Preset>,
    /// Its seed.
    pub seed: u64,
}

impl RunIdentity {
    /// What the run of `config` is.
    pub fn of(config: &RunConfig) -> RunIdentity {
        RunIdentity {
            method: config.train.method,
            preset: Preset::of(config),
            seed: config.train.seed,
        }
    }

    /// The method's name as the paper writes it, then the preset: the
    /// label of a group of runs (`learner plot --group-by preset`,
    /// `learner baselines`' means).
    pub fn group_label(self) -> String {
        let preset = self.preset.map_or("own config", Preset::name);
        format!(
            "{} · {preset}",
            PolicyKind::Learned(self.method).paper_name()
        )
    }

    /// The legend label of one run: method · preset · seed; a run of its
    /// own config also names its directory (`name`), or several such runs
    /// would share one label.
    fn label(self, name: &str) -> String {
        match self.preset {
            Some(_) => format!("{} · seed {}", self.group_label(), self.seed),
            None => format!("{} {name} · seed {}", self.group_label(), self.seed),
        }
    }
}

/// How `learner plot --group-by` pools runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroupBy {
    /// One line per method and preset.
    Preset,
    /// One line per method.
    Method,
}

impl GroupBy {
    /// Both ways.
    pub const ALL: [GroupBy; 2] = [GroupBy::Preset, GroupBy::Method];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            GroupBy::Preset => "preset",
            GroupBy::Method => "method",
        }
    }
}

/// One run's evaluations and what it is: `RUN_DIR/evals.jsonl` and
/// `RUN_DIR/config.toml` (without one, the run is labelled by its
/// directory's name and belongs to no group).
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    /// The run directory's name.
    pub name: String,
    /// From its config, when it has one.
    pub identity: Option<RunIdentity>,
    /// `(env steps, success rate)` per evaluation, in file order.
    pub points: Vec<(f64, f64)>,
}

/// Reads `RUN_DIR/evals.jsonl` and `RUN_DIR/config.toml`.
pub fn read_run(run_dir: &Path) -> Result<Run, LearnerError> {
    let path = run_dir.join("evals.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|source| LearnerError::Invalid {
        input: Input::RunDir,
        message: format!("{}: {source}", path.display()),
    })?;
    let mut points = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let bad = |what: &str| LearnerError::Invalid {
            input: Input::RunDir,
            message: format!("{} line {}: {what}", path.display(), i + 1),
        };
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| bad(&e.to_string()))?;
        let steps = v["env_steps"].as_f64().ok_or_else(|| bad("no env_steps"))?;
        let success = v["success_rate"]
            .as_f64()
            .ok_or_else(|| bad("no success_rate"))?;
        points.push((steps, success));
    }
    let config_path = run_dir.join("config.toml");
    let identity = if config_path.exists() {
        let c = RunConfig::load(&config_path)?;
        Some(RunIdentity::of(&c))
    } else {
        None
    };
    let name = run_dir.file_name().map_or_else(
        || run_dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    Ok(Run {
        name,
        identity,
        points,
    })
}

/// One line per run, labelled method · preset · seed (with its directory's
/// name for a config of its own; only the name without a config).
pub fn run_curves(runs: &[Run]) -> Vec<Curve> {
    runs.iter()
        .map(|r| Curve {
            label: r
                .identity
                .map_or_else(|| r.name.clone(), |id| id.label(&r.name)),
            points: r.points.iter().map(|&(x, y)| (x, y, 0.0)).collect(),
        })
        .collect()
}

/// One line per group (`by`): at each env step every run of the group
/// evaluated at, the mean success and its standard error across the runs.
/// Runs without a config form no group: an error naming them.
pub fn group_curves(runs: &[Run], by: GroupBy) -> Result<Vec<Curve>, LearnerError> {
    let mut groups: BTreeMap<String, Vec<&Run>> = BTreeMap::new();
    for r in runs {
        let Some(id) = r.identity else {
            return Err(LearnerError::Invalid {
                input: Input::CurveGroups,
                message: format!("run {} has no config.toml to group it by", r.name),
            });
        };
        let key = match by {
            GroupBy::Preset => id.group_label(),
            GroupBy::Method => PolicyKind::Learned(id.method).paper_name().to_owned(),
        };
        groups.entry(key).or_default().push(r);
    }
    Ok(groups
        .into_iter()
        .map(|(key, members)| {
            let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
            for r in &members {
                for &(x, y) in &r.points {
                    at.entry(x as u64).or_default().push(y);
                }
            }
            let points = at
                .into_iter()
                .filter(|(_, ys)| ys.len() == members.len())
                .map(|(x, ys)| {
                    let (mean, se) = dialnav_common::env::stats::mean_and_se(ys.into_iter());
                    (x as f64, mean, se)
                })
                .collect();
            let n = members.len();
            Curve {
                label: format!("{key} ({n} run{})", if n == 1 { "" } else { "s" }),
                points,
            }
        })
        .collect())
}

/// What a chart's x axis shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum XAxis {
    /// Environment steps (learning curves), labelled in millions.
    EnvSteps,
    /// The values of a named parameter (sweeps).
    Value(&'static str),
}

/// Draws the curves into an SVG file: success rate (0–1) against `x`.
pub fn write_svg(curves: &[Curve], out: &Path, title: &str, x: XAxis) -> Result<(), LearnerError> {
    let draw_err = |e: String| LearnerError::Write {
        path: out.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let xs = || curves.iter().flat_map(|c| c.points.iter().map(|p| p.0));
    let (min_x, max_x) = match x {
        XAxis::EnvSteps => (0.0, xs().fold(1.0, f64::max) * 1.02),
        XAxis::Value(_) => {
            let (lo, hi) = (
                xs().fold(f64::INFINITY, f64::min),
                xs().fold(f64::NEG_INFINITY, f64::max),
            );
            let pad = ((hi - lo) * 0.05).max(1e-3);
            if lo.is_finite() {
                (lo - pad, hi + pad)
            } else {
                (0.0, 1.0)
            }
        }
    };
    let root = SVGBackend::new(out, (900, 540)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(min_x..max_x, 0.0..1.0)
        .map_err(|e| draw_err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc(match x {
            XAxis::EnvSteps => "environment steps",
            XAxis::Value(name) => name,
        })
        .y_desc("evaluation success rate")
        .x_labels(8)
        .x_label_formatter(&|v| match x {
            XAxis::EnvSteps => format!("{:.2}M", v / 1e6),
            XAxis::Value(_) => format!("{v:.2}"),
        })
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;
    for (i, c) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        if c.points.iter().any(|p| p.2 > 0.0) {
            // The ± SE band: the upper edge forwards, the lower back.
            let band: Vec<(f64, f64)> = c
                .points
                .iter()
                .map(|&(x, y, se)| (x, (y + se).min(1.0)))
                .chain(
                    c.points
                        .iter()
                        .rev()
                        .map(|&(x, y, se)| (x, (y - se).max(0.0))),
                )
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band,
                    color.mix(0.18).filled(),
                )))
                .map_err(|e| draw_err(e.to_string()))?;
        }
        chart
            .draw_series(LineSeries::new(
                c.points.iter().map(|&(x, y, _)| (x, y)),
                color.stroke_width(2),
            ))
            .map_err(|e| draw_err(e.to_string()))?
            .label(c.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;
    root.present().map_err(|e| draw_err(e.to_string()))
}

/// `learner plot`: the learning curves of `runs` into `out`, one per run
/// or, with `group_by`, one per group with its ± SE band.
pub fn plot(
    runs: &[PathBuf],
    out: &Path,
    title: &str,
    group_by: Option<GroupBy>,
) -> Result<(), LearnerError> {
    let runs = runs
        .iter()
        .map(|r| read_run(r))
        .collect::<Result<Vec<_>, _>>()?;
    let curves = match group_by {
        None => run_curves(&runs),
        Some(by) => group_curves(&runs, by)?,
    };
    write_svg(&curves, out, title, XAxis::EnvSteps)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_run(dir: &Path, name: &str, config: Option<&RunConfig>, evals: &str) -> PathBuf {
        let run = dir.join(name);
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join("evals.jsonl"), evals).unwrap();
        if let Some(c) = config {
            std::fs::write(run.join("config.toml"), c.to_toml()).unwrap();
        }
        run
    }

    fn seeded(preset: Preset, seed: u64) -> RunConfig {
        let mut c = preset.config();
        c.train.seed = seed;
        c
    }

    #[test]
    fn curves_are_read_labelled_from_their_config_and_drawn() {
        let dir = std::env::temp_dir().join(format!("dialnav-plot-{}", std::process::id()));
        let evals = "{\"env_steps\":100000,\"success_rate\":0.1}\n{\"env_steps\":200000,\"success_rate\":0.4}\n";
        let bare = write_run(&dir, "run-a", None, evals);
        let tuned = write_run(&dir, "joint-s1", Some(&seeded(Preset::Tuned, 1)), evals);
        let mut own = seeded(Preset::Tuned, 2);
        own.ppo.num_envs = 16;
        own.ppo.minibatch_size = 2048;
        let own = write_run(&dir, "envs16-s2", Some(&own), evals);
        let run = read_run(&bare).unwrap();
        assert_eq!(run.points, vec![(100000.0, 0.1), (200000.0, 0.4)]);
        let labels: Vec<String> =
            run_curves(&[run, read_run(&tuned).unwrap(), read_run(&own).unwrap()])
                .into_iter()
                .map(|c| c.label)
                .collect();
        assert_eq!(
            labels,
            [
                "run-a",
                "Joint Policy · tuned · seed 1",
                "Joint Policy · own config envs16-s2 · seed 2"
            ]
        );
        let out = dir.join("curve.svg");
        plot(&[bare.clone(), tuned], &out, "test", None).unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("tuned · seed 1") && svg.contains("<polyline"),
            "{}",
            &svg[..200.min(svg.len())]
        );
        std::fs::write(bare.join("evals.jsonl"), "{\"env_steps\":1}\n").unwrap();
        assert!(
            read_run(&bare)
                .unwrap_err()
                .to_string()
                .contains("success_rate")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Two tuned seeds and one annealed: grouped by preset, two lines, the
    /// tuned one the mean of its two runs with their standard error (0.2
    /// and 0.4: mean 0.3, SE 0.1) at the steps both evaluated; by method,
    /// one line of three runs. A run without a config is refused by name.
    #[test]
    fn groups_are_means_with_standard_errors() {
        let dir = std::env::temp_dir().join(format!("dialnav-plot-groups-{}", std::process::id()));
        let runs = [
            write_run(
                &dir,
                "a",
                Some(&seeded(Preset::Tuned, 1)),
                "{\"env_steps\":100,\"success_rate\":0.2}\n{\"env_steps\":200,\"success_rate\":0.5}\n",
            ),
            write_run(
                &dir,
                "b",
                Some(&seeded(Preset::Tuned, 2)),
                "{\"env_steps\":100,\"success_rate\":0.4}\n",
            ),
            write_run(
                &dir,
                "c",
                Some(&seeded(Preset::Annealed, 1)),
                "{\"env_steps\":100,\"success_rate\":0.6}\n",
            ),
        ];
        let runs: Vec<Run> = runs.iter().map(|r| read_run(r).unwrap()).collect();
        let by_preset = group_curves(&runs, GroupBy::Preset).unwrap();
        assert_eq!(by_preset.len(), 2);
        let tuned = by_preset
            .iter()
            .find(|c| c.label.contains("tuned"))
            .unwrap();
        assert_eq!(tuned.label, "Joint Policy · tuned (2 runs)");
        assert_eq!(tuned.points.len(), 1, "only step 100 has both runs");
        let (x, mean, se) = tuned.points[0];
        assert_eq!(x, 100.0);
        assert!(
            (mean - 0.3).abs() < 1e-12 && (se - 0.1).abs() < 1e-12,
            "{mean} ± {se}"
        );
        let by_method = group_curves(&runs, GroupBy::Method).unwrap();
        assert_eq!(by_method.len(), 1);
        assert_eq!(by_method[0].label, "Joint Policy (3 runs)");
        let bare = read_run(&write_run(
            &dir,
            "bare",
            None,
            "{\"env_steps\":100,\"success_rate\":0.6}\n",
        ))
        .unwrap();
        let e = group_curves(&[bare], GroupBy::Method)
            .unwrap_err()
            .to_string();
        assert!(e.contains("bare") && e.contains("config.toml"), "{e}");
        let out = dir.join("groups.svg");
        write_svg(&by_preset, &out, "groups", XAxis::EnvSteps).unwrap();
        assert!(std::fs::read_to_string(&out).unwrap().contains("<polygon"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
