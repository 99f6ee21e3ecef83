//! The paper's Fig. 3 from `learner baselines --out` results: success rate,
//! episode length and proximity rate as three bar charts side by side, one
//! bar per method with its standard error as an error bar.
//!
//! Each `DIR/baselines.json` holds one report per policy evaluated (and
//! `-mean` rows that pool a method's checkpoints; those are skipped here and
//! pooled again over every directory given). A method with one report is
//! drawn as it is, with its standard error over episodes; a method with
//! several (one per seed) as the mean of them, with the standard error
//! across them — the seeds are the independent samples.

use std::path::{Path, PathBuf};

use dialnav_common::env::stats::EvalReport;
use plotters::prelude::*;

use crate::policies::PolicyKind;
use crate::run::error::{Input, LearnerError};
use dialnav_common::env::stats::across_seeds;

/// One bar of each chart: a method and its three metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct Bar {
    /// The method as the paper names it.
    pub label: String,
    /// Its name under its bar: the paper's, shortened to fit.
    pub short: &'static str,
    /// The reports it pools.
    pub runs: usize,
    /// The metrics: the report, or the mean across reports with the SE across them.
    pub report: EvalReport,
}

/// Reads every `DIR/baselines.json` and pools each method's reports.
pub fn read_bars(dirs: &[PathBuf]) -> Result<Vec<Bar>, LearnerError> {
    // Bars in `PolicyKind::ALL`'s order: the rule baselines, then the learned.
    let mut by_method: Vec<(PolicyKind, Vec<EvalReport>)> =
        PolicyKind::ALL.iter().map(|&p| (p, Vec::new())).collect();
    for dir in dirs {
        let path = dir.join("baselines.json");
        let bad = |message: String| LearnerError::Invalid {
            input: Input::BaselinesDir,
            message: format!("{}: {message}", path.display()),
        };
        let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
        let reports: Vec<EvalReport> =
            serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        for r in reports {
            if r.policy.ends_with("-mean") {
                continue;
            }
            let name = PolicyKind::from_name(&r.policy)
                .ok_or_else(|| bad(format!("unknown policy \"{}\"", r.policy)))?;
            by_method
                .iter_mut()
                .find(|(p, _)| *p == name)
                .expect("PolicyKind::ALL lists every policy")
                .1
                .push(r);
        }
    }
    Ok(by_method
        .into_iter()
        .filter(|(_, reports)| !reports.is_empty())
        .map(|(p, reports)| {
            let runs = reports.len();
            let report = if runs == 1 {
                reports[0].clone()
            } else {
                across_seeds(&reports[0].policy, &reports.iter().collect::<Vec<_>>())
            };
            Bar {
                label: p.paper_name().to_owned(),
                short: p.short_name(),
                runs,
                report,
            }
        })
        .collect())
}

/// Draws the three charts into `out`.
pub fn write_svg(bars: &[Bar], out: &Path, title: &str) -> Result<(), LearnerError> {
    let draw_err = |e: String| LearnerError::Write {
        path: out.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let root = SVGBackend::new(out, (1200, 460)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
    let root = root
        .titled(title, ("sans-serif", 22))
        .map_err(|e| draw_err(e.to_string()))?;
    let longest = bars
        .iter()
        .map(|b| b.report.episode_length + b.report.length_se)
        .fold(1.0, f64::max);
    type Metric = fn(&EvalReport) -> (f64, f64);
    let charts: [(&str, f64, Metric); 3] = [
        ("success rate", 1.0, |r| (r.success_rate, r.success_se)),
        ("episode length", longest * 1.15, |r| {
            (r.episode_length, r.length_se)
        }),
        ("proximity rate", 1.0, |r| {
            (r.proximity_rate, r.proximity_se)
        }),
    ];
    let n = bars.len();
    for ((name, top, metric), area) in charts.into_iter().zip(root.split_evenly((1, 3))) {
        let mut chart = ChartBuilder::on(&area)
            .caption(name, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(48)
            .build_cartesian_2d(0.0..n as f64, 0.0..top)
            .map_err(|e| draw_err(e.to_string()))?;
        let labels: Vec<&str> = bars.iter().map(|b| b.short).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n * 2 + 1)
            .x_label_formatter(&|x| {
                let i = (x - 0.5).round();
                if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
                    labels[i as usize].to_owned()
                } else {
                    String::new()
                }
            })
            .x_label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| draw_err(e.to_string()))?;
        for (i, b) in bars.iter().enumerate() {
            let (mean, se) = metric(&b.report);
            let x = i as f64;
            let color = Palette99::pick(i).to_rgba();
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x + 0.15, 0.0), (x + 0.85, mean)],
                    color.mix(0.75).filled(),
                )))
                .map_err(|e| draw_err(e.to_string()))?;
            let (lo, hi) = ((mean - se).max(0.0), (mean + se).min(top));
            let whisker = [
                vec![(x + 0.5, lo), (x + 0.5, hi)],
                vec![(x + 0.4, lo), (x + 0.6, lo)],
                vec![(x + 0.4, hi), (x + 0.6, hi)],
            ];
            chart
                .draw_series(
                    whisker
                        .into_iter()
                        .map(|line| PathElement::new(line, BLACK.stroke_width(1))),
                )
                .map_err(|e| draw_err(e.to_string()))?;
        }
    }
    root.present().map_err(|e| draw_err(e.to_string()))
}

/// `learner report`: Fig. 3 of the baselines results in `dirs`.
pub fn report(dirs: &[PathBuf], out: &Path, title: &str) -> Result<Vec<Bar>, LearnerError> {
    let bars = read_bars(dirs)?;
    if bars.is_empty() {
        return Err(LearnerError::Invalid {
            input: Input::BaselinesDir,
            message: "no reports in any baselines.json given".into(),
        });
    }
    write_svg(&bars, out, title)?;
    Ok(bars)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(policy: &str, success: f64, se: f64) -> EvalReport {
        EvalReport {
            policy: policy.into(),
            episodes: 1000,
            success_rate: success,
            success_se: se,
            episode_length: 20.0,
            length_se: 0.3,
            proximity_rate: 0.8,
            proximity_se: 0.01,
        }
    }

    /// Two directories (two seeds' checkpoints of the Joint Policy, the
    /// baselines in each): a joint bar of mean 0.8 and SE 0.1 across the
    /// two (0.7 and 0.9), `-mean` rows skipped, rule bars pooled likewise,
    /// in the paper's order; the SVG has a rectangle per bar and chart.
    #[test]
    fn bars_pool_each_method_over_the_directories() {
        let dir = std::env::temp_dir().join(format!("dialnav-bars-{}", std::process::id()));
        let write = |name: &str, reports: Vec<EvalReport>| {
            let d = dir.join(name);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(
                d.join("baselines.json"),
                serde_json::to_string(&reports).unwrap(),
            )
            .unwrap();
            d
        };
        let a = write(
            "s1",
            vec![
                report("joint", 0.7, 0.01),
                report("joint-mean", 0.0, 0.0),
                report("rd-el", 0.3, 0.01),
            ],
        );
        let b = write(
            "s2",
            vec![report("joint", 0.9, 0.01), report("rd-el", 0.3, 0.01)],
        );
        let bars = read_bars(&[a.clone(), b]).unwrap();
        let labels: Vec<&str> = bars.iter().map(|b| b.label.as_str()).collect();
        assert_eq!(labels, ["RD+P (episode length)", "Joint Policy"]);
        let joint = &bars[1];
        assert_eq!(joint.runs, 2);
        assert!((joint.report.success_rate - 0.8).abs() < 1e-12);
        assert!((joint.report.success_se - 0.1).abs() < 1e-12);
        let out = dir.join("fig3.svg");
        super::report(&[a], &out, "Fig. 3").unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(svg.contains("success rate") && svg.contains("RD+P (EL)"));
        assert!(svg.matches("<rect").count() >= 2 * 3, "two bars per chart");
        let bad = write("bad", vec![report("sarsa", 0.1, 0.0)]);
        let e = read_bars(&[bad]).unwrap_err().to_string();
        assert!(e.contains("sarsa") && e.contains("baselines.json"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
