//! The baselines' figures on the paper's domain against their exact expected
//! values, computed by `tests/reference/exact.py` — an independent Python
//! reading of ENV_SPEC that propagates the whole probability distribution of
//! episodes instead of sampling. Each sampled mean must lie within 4.5 of
//! its standard errors of the exact value.

use dialnav_common::env::eval::{RulePolicy, evaluate_rule};
use dialnav_common::env::sim::Sim;
use dialnav_common::env::stats::EvalReport;

/// `python3 tests/reference/exact.py --policy all`: success rate, episode
/// length, proximity rate.
const EXACT: [(RulePolicy, f64, f64, f64); 3] = [
    (
        RulePolicy::RdEl,
        0.281_140_375_821_202_7,
        17.148_529_227_937_786,
        0.619_827_569_108_322_7,
    ),
    (
        RulePolicy::RdSr,
        0.305_398_233_178_789_2,
        26.709_690_999_784_293,
        0.552_228_653_320_690_8,
    ),
    (
        RulePolicy::Random,
        0.007_681_358_935_033_044,
        18.461_100_494_465_526,
        0.416_477_140_593_564_9,
    ),
];

const EPISODES: usize = 100_000;

#[track_caller]
fn close(what: &str, r: &EvalReport, sampled: f64, se: f64, exact: f64) {
    assert!(
        (sampled - exact).abs() <= 4.5 * se,
        "{} {what}: sampled {sampled:.5} ± {se:.5}, exact {exact:.5} ({:.1} standard errors off)",
        r.policy,
        (sampled - exact) / se
    );
}

#[test]
fn baselines_match_the_exact_expectations() {
    let sim = Sim::paper();
    for (policy, success, length, proximity) in EXACT {
        let r = evaluate_rule(&sim, policy, EPISODES, 11);
        close("success rate", &r, r.success_rate, r.success_se, success);
        close("episode length", &r, r.episode_length, r.length_se, length);
        close(
            "proximity rate",
            &r,
            r.proximity_rate,
            r.proximity_se,
            proximity,
        );
    }
}
