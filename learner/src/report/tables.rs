//! Evaluation reports as people read them: a terminal table and CSV (their
//! JSON is `EvalReport`'s own serde form).

use std::fmt::Write as _;

use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use dialnav_common::env::stats::EvalReport;

/// One table row per report: each metric as mean ± standard error.
pub fn table(reports: &[(String, EvalReport)]) -> String {
    let mut t = Table::new();
    t.load_style(UTF8_FULL_CONDENSED).set_header([
        "method",
        "episodes",
        "success rate",
        "episode length",
        "proximity rate",
    ]);
    for (label, r) in reports {
        t.add_row([
            label.clone(),
            r.episodes.to_string(),
            format!("{:.3} ± {:.3}", r.success_rate, r.success_se),
            format!("{:.2} ± {:.2}", r.episode_length, r.length_se),
            format!("{:.3} ± {:.3}", r.proximity_rate, r.proximity_se),
        ]);
    }
    t.to_string()
}

/// The CSV header of a report's columns.
pub const CSV_HEADER: &str =
    "policy,episodes,success_rate,success_se,episode_length,length_se,proximity_rate,proximity_se";

/// One report as a CSV line's cells (the columns of [`CSV_HEADER`]).
pub fn csv_cells(r: &EvalReport) -> String {
    format!(
        "{},{},{},{},{},{},{},{}",
        r.policy,
        r.episodes,
        r.success_rate,
        r.success_se,
        r.episode_length,
        r.length_se,
        r.proximity_rate,
        r.proximity_se
    )
}

/// The CSV header and one line per report.
pub fn csv(reports: &[EvalReport]) -> String {
    let mut out = format!("{CSV_HEADER}\n");
    for r in reports {
        let _ = writeln!(out, "{}", csv_cells(r));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report() -> EvalReport {
        EvalReport {
            policy: "rd-el".into(),
            episodes: 4,
            success_rate: 0.5,
            success_se: 0.25,
            episode_length: 12.0,
            length_se: 1.5,
            proximity_rate: 0.75,
            proximity_se: 0.1,
        }
    }

    #[test]
    fn table_shows_mean_and_se() {
        let t = table(&[("RD+P (episode length)".into(), report())]);
        assert!(
            t.contains("RD+P (episode length)")
                && t.contains("0.500 ± 0.250")
                && t.contains("12.00 ± 1.50"),
            "{t}"
        );
    }

    #[test]
    fn csv_has_header_and_row() {
        let c = csv(&[report()]);
        let lines: Vec<_> = c.lines().collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[1], "rd-el,4,0.5,0.25,12,1.5,0.75,0.1");
    }
}
