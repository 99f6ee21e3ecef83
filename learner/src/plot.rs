//! Learning curves as SVG: evaluation success rate against environment
//! steps, one line per run directory (its `evals.jsonl`).

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::LearnerError;

/// One run's curve: `(env steps, success rate)` per evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// The legend label (the run directory's name).
    pub label: String,
    /// The points, in file order.
    pub points: Vec<(f64, f64)>,
}

/// Reads `RUN_DIR/evals.jsonl`.
pub fn read_curve(run_dir: &Path) -> Result<Curve, LearnerError> {
    let path = run_dir.join("evals.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|source| LearnerError::Option {
        option: "RUN_DIR",
        message: format!("{}: {source}", path.display()),
    })?;
    let mut points = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let bad = |what: &str| LearnerError::Option {
            option: "RUN_DIR",
            message: format!("{} line {}: {what}", path.display(), i + 1),
        };
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| bad(&e.to_string()))?;
        let steps = v["env_steps"].as_f64().ok_or_else(|| bad("no env_steps"))?;
        let success = v["success_rate"]
            .as_f64()
            .ok_or_else(|| bad("no success_rate"))?;
        points.push((steps, success));
    }
    let label = run_dir.file_name().map_or_else(
        || run_dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    Ok(Curve { label, points })
}

/// Draws the curves into an SVG file.
pub fn write_svg(curves: &[Curve], out: &Path, title: &str) -> Result<(), LearnerError> {
    let draw_err = |e: String| LearnerError::Write {
        path: out.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let max_x = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let root = SVGBackend::new(out, (900, 540)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..max_x * 1.02, 0.0..1.0)
        .map_err(|e| draw_err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc("evaluation success rate")
        .x_labels(8)
        .x_label_formatter(&|x| format!("{:.2}M", x / 1e6))
        .draw()
        .map_err(|e| draw_err(e.to_string()))?;
    for (i, c) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(
                c.points.iter().copied(),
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

/// `learner plot`: the learning curves of `runs` into `out`.
pub fn plot(runs: &[PathBuf], out: &Path, title: &str) -> Result<(), LearnerError> {
    let curves = runs
        .iter()
        .map(|r| read_curve(r))
        .collect::<Result<Vec<_>, _>>()?;
    write_svg(&curves, out, title)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_are_read_and_drawn() {
        let dir = std::env::temp_dir().join(format!("dialnav-plot-{}", std::process::id()));
        let run = dir.join("run-a");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(
            run.join("evals.jsonl"),
            "{\"env_steps\":100000,\"success_rate\":0.1}\n{\"env_steps\":200000,\"success_rate\":0.4}\n",
        )
        .unwrap();
        let curve = read_curve(&run).unwrap();
        assert_eq!(curve.label, "run-a");
        assert_eq!(curve.points, vec![(100000.0, 0.1), (200000.0, 0.4)]);
        let out = dir.join("curve.svg");
        plot(std::slice::from_ref(&run), &out, "test").unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("run-a") && svg.contains("<polyline"),
            "{}",
            &svg[..200.min(svg.len())]
        );
        std::fs::write(run.join("evals.jsonl"), "{\"env_steps\":1}\n").unwrap();
        assert!(
            read_curve(&run)
                .unwrap_err()
                .to_string()
                .contains("success_rate")
        );
    }
}
