//! The statistics of ENV_SPEC §8 over an evaluation: the mean and standard error
//! of success, episode length and proximity rate.

use serde::{Deserialize, Serialize};

use crate::env::sim::EpisodeStats;

/// Mean and standard error (sample standard deviation over √n) of `xs`;
/// the error is 0 for fewer than two samples.
pub fn mean_and_se(xs: impl ExactSizeIterator<Item = f64> + Clone) -> (f64, f64) {
    let n = xs.len();
    if n == 0 {
        return (0.0, 0.0);
    }
    let mean = xs.clone().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, 0.0);
    }
    let var = xs.map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, (var / n as f64).sqrt())
}

/// Several runs of one method as one report: each metric's mean over the
/// runs, with the standard error across runs (runs are the independent
/// samples, not episodes).
pub fn across_seeds(policy: &str, runs: &[&EvalReport]) -> EvalReport {
    let stat = |f: fn(&EvalReport) -> f64| {
        mean_and_se(runs.iter().map(|r| f(r)).collect::<Vec<_>>().into_iter())
    };
    let (success_rate, success_se) = stat(|r| r.success_rate);
    let (episode_length, length_se) = stat(|r| r.episode_length);
    let (proximity_rate, proximity_se) = stat(|r| r.proximity_rate);
    EvalReport {
        policy: format!("{policy}-mean"),
        episodes: runs.iter().map(|r| r.episodes).sum(),
        success_rate,
        success_se,
        episode_length,
        length_se,
        proximity_rate,
        proximity_se,
    }
}

/// One evaluation's summary; the JSON keys are the CLI contract.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalReport {
    /// The policy's name as given on the command line.
    pub policy: String,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean success.
    pub success_rate: f64,
    /// Standard error of the success rate.
    pub success_se: f64,
    /// Mean episode length in environment steps.
    pub episode_length: f64,
    /// Standard error of the episode length.
    pub length_se: f64,
    /// Mean proximity rate.
    pub proximity_rate: f64,
    /// Standard error of the proximity rate.
    pub proximity_se: f64,
}

impl EvalReport {
    /// Summarizes per-episode stats.
    pub fn from_episodes(policy: &str, episodes: &[EpisodeStats]) -> EvalReport {
        let (success_rate, success_se) =
            mean_and_se(episodes.iter().map(|e| f64::from(u8::from(e.success))));
        let (episode_length, length_se) = mean_and_se(episodes.iter().map(|e| f64::from(e.length)));
        let (proximity_rate, proximity_se) = mean_and_se(episodes.iter().map(|e| e.proximity_rate));
        EvalReport {
            policy: policy.to_owned(),
            episodes: episodes.len(),
            success_rate,
            success_se,
            episode_length,
            length_se,
            proximity_rate,
            proximity_se,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn four_episodes() -> EvalReport {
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
    fn across_seeds_by_hand() {
        let a = EvalReport {
            success_rate: 0.8,
            episode_length: 10.0,
            ..four_episodes()
        };
        let b = EvalReport {
            success_rate: 0.6,
            episode_length: 14.0,
            ..four_episodes()
        };
        let r = across_seeds("joint", &[&a, &b]);
        assert!((r.success_rate - 0.7).abs() < 1e-12);
        // sample std of (0.8, 0.6) is 0.1414, over √2: 0.1.
        assert!((r.success_se - 0.1).abs() < 1e-12);
        assert_eq!(r.episode_length, 12.0);
        assert_eq!(r.episodes, 8);
        assert_eq!(r.policy, "joint-mean");
    }

    #[test]
    fn mean_and_se_by_hand() {
        // 1, 2, 3, 4: mean 2.5, sample variance 5/3, se = sqrt(5/3 / 4).
        let (m, se) = mean_and_se([1.0, 2.0, 3.0, 4.0].into_iter());
        assert_eq!(m, 2.5);
        assert!((se - (5.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_and_se([7.0].into_iter()), (7.0, 0.0));
    }

    #[test]
    fn report_from_episodes() {
        let eps = [
            EpisodeStats {
                success: true,
                length: 10,
                proximity_rate: 1.0,
            },
            EpisodeStats {
                success: false,
                length: 50,
                proximity_rate: 0.5,
            },
        ];
        let r = EvalReport::from_episodes("x", &eps);
        assert_eq!(
            (r.success_rate, r.episode_length, r.proximity_rate),
            (0.5, 30.0, 0.75)
        );
        assert!((r.success_se - 0.5).abs() < 1e-12);
        assert!((r.length_se - 20.0).abs() < 1e-12);
    }
}
