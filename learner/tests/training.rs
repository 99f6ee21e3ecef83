//! Local-mode training end to end: an easy variant is learned, the same seed
//! gives the same run, and a stopped-and-resumed run equals a straight one.

use std::path::{Path, PathBuf};

use dialnav_learner::LearnerError;
use dialnav_learner::config::RunConfig;
use dialnav_learner::engine::RunOptions;
use dialnav_learner::learned::load_policy;
use dialnav_learner::local::run_local;
use dialnav_learner::run_dir::Summary;
use tch::Device;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

fn easy() -> (RunConfig, String) {
    let config = RunConfig::load(&data("easy.toml")).unwrap();
    let domain = std::fs::read_to_string(data("two_rooms.toml")).unwrap();
    (config, domain)
}

/// The easy variant, cut to `total_steps` with an evaluation of
/// `eval_episodes` every `eval_interval`.
fn easy_short(total_steps: u64, eval_interval: u64, eval_episodes: usize) -> (RunConfig, String) {
    let (mut config, domain) = easy();
    config.train.total_steps = total_steps;
    config.train.eval_interval = eval_interval;
    config.train.eval_episodes = eval_episodes;
    (config, domain)
}

/// One key of every line of a run directory's JSONL log.
fn column(dir: &Path, file: &str, key: &str) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join(file))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()[key].clone())
        .collect()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dialnav-training-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn train(config: &RunConfig, domain: &str, dir: &Path, resume: bool) -> Summary {
    try_train(config, domain, dir, resume, false).unwrap()
}

fn try_train(
    config: &RunConfig,
    domain: &str,
    dir: &Path,
    resume: bool,
    overwrite: bool,
) -> Result<Summary, LearnerError> {
    let opts = RunOptions {
        run_dir: dir.to_path_buf(),
        resume,
        overwrite,
        domain_toml: domain.to_owned(),
        device: Device::Cpu,
    };
    run_local(config, &opts, &mut std::io::sink())
}

fn weights(checkpoint: &Path) -> dialnav_common::agent::policy::FlatWeights {
    load_policy(checkpoint).unwrap().2.to_flat()
}

#[test]
fn easy_variant_is_learned_and_the_same_seed_gives_the_same_run() {
    let (config, domain) = easy();
    let (a, b) = (temp_dir("a"), temp_dir("b"));
    let first = train(&config, &domain, &a, false);
    let best = first.best.expect("evaluated");
    assert!(
        best.success_rate >= 0.9,
        "best evaluation success {} < 0.9",
        best.success_rate
    );
    for file in [
        "summary.json",
        "evals.jsonl",
        "updates.csv",
        "last/model.safetensors",
        "best/config.toml",
    ] {
        assert!(a.join(file).exists(), "{file} missing");
    }
    let second = train(&config, &domain, &b, false);
    assert_eq!(first.best, second.best);
    assert_eq!(weights(&a.join("last")), weights(&b.join("last")));
    let evals = |d: &Path| std::fs::read_to_string(d.join("evals.csv")).unwrap();
    assert_eq!(evals(&a), evals(&b));
}

#[test]
fn stop_and_resume_equals_a_straight_run() {
    let (config, domain) = easy_short(4096, 2048, 10); // 8 updates of 512 steps
    let straight = temp_dir("straight");
    train(&config, &domain, &straight, false);

    let resumed = temp_dir("resumed");
    let mut half = config.clone();
    half.train.total_steps = 2048;
    train(&half, &domain, &resumed, false);
    assert_ne!(
        weights(&straight.join("last")),
        weights(&resumed.join("last"))
    );
    // A row written after the checkpoint (as by a session killed before its
    // next checkpoint) is dropped on resume.
    let mut log = std::fs::OpenOptions::new()
        .append(true)
        .open(resumed.join("updates.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut log, b"{\"env_steps\":2560}\n").unwrap();
    let summary = train(&config, &domain, &resumed, true);
    assert_eq!(summary.env_steps, 4096);
    assert_eq!(summary.updates, 8);
    assert_eq!(
        weights(&straight.join("last")),
        weights(&resumed.join("last"))
    );
    let steps = |d: &Path, file: &str| -> Vec<u64> {
        column(d, file, "env_steps")
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect()
    };
    assert_eq!(
        steps(&straight, "updates.jsonl"),
        steps(&resumed, "updates.jsonl")
    );
    assert_eq!(
        steps(&straight, "evals.jsonl"),
        steps(&resumed, "evals.jsonl")
    );
    let csv_rows = |d: &Path| {
        std::fs::read_to_string(d.join("updates.csv"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(csv_rows(&straight), csv_rows(&resumed));
    // The previous checkpoint is kept beside the last one.
    assert!(resumed.join("last.prev/model.safetensors").exists());
}

#[test]
fn a_checkpoint_interrupted_mid_rotation_falls_back_to_the_previous_one() {
    let (mut config, domain) = easy_short(1024, 512, 5);
    let dir = temp_dir("rotation");
    train(&config, &domain, &dir, false);
    // A crash between moving `last` aside and moving the new one in.
    let prev = weights(&dir.join("last.prev"));
    std::fs::remove_dir_all(dir.join("last")).unwrap();
    assert_eq!(weights(&dir.join("last")), prev);
    config.train.total_steps = 1536;
    assert_eq!(train(&config, &domain, &dir, true).env_steps, 1536);
}

#[test]
fn a_run_directory_is_not_overwritten_without_resume() {
    let (mut config, domain) = easy();
    config.train.total_steps = 512;
    config.train.eval_episodes = 5;
    let dir = temp_dir("again");
    train(&config, &domain, &dir, false);
    let err = try_train(&config, &domain, &dir, false, false).unwrap_err();
    assert_eq!(err.exit_code(), 2);
    assert!(err.to_string().contains("--resume"), "{err}");
}

#[test]
fn a_fresh_run_refuses_a_non_empty_run_directory_unless_told_to_overwrite() {
    // A run killed before its first checkpoint: logs, no `last`.
    let (config, domain) = easy_short(1024, 512, 5);
    let dir = temp_dir("leftover");
    std::fs::create_dir_all(&dir).unwrap();
    let old = "{\"env_steps\":999999}\n";
    std::fs::write(dir.join("updates.jsonl"), old).unwrap();

    let err = try_train(&config, &domain, &dir, false, false).unwrap_err();
    assert_eq!(err.exit_code(), 2);
    let text = err.to_string();
    for part in [
        "--run-dir",
        &dir.display().to_string(),
        "--resume",
        "--overwrite",
    ] {
        assert!(text.contains(part), "no `{part}` in: {text}");
    }
    assert_eq!(
        std::fs::read_to_string(dir.join("updates.jsonl")).unwrap(),
        old
    );
    assert!(
        !dir.join("config.toml").exists(),
        "a refused run writes nothing"
    );

    // An old checkpoint copy must not survive into the new run either.
    std::fs::create_dir_all(dir.join("last.prev")).unwrap();
    std::fs::write(dir.join("last.prev/old-run"), "").unwrap();
    let summary = try_train(&config, &domain, &dir, false, true).unwrap();
    assert_eq!(summary.env_steps, 1024);
    let steps: Vec<u64> = column(&dir, "updates.jsonl", "env_steps")
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![512, 1024], "only the new run's rows");
    let csv = std::fs::read_to_string(dir.join("updates.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + steps.len(), "{csv}");
    assert!(!dir.join("last.prev/old-run").exists());
}

#[test]
fn linear_schedules_move_the_learning_rate_and_the_entropy_weight_per_update() {
    let (mut config, domain) = easy_short(2048, 2048, 10); // 4 updates of 512 steps
    config.ppo.learning_rate = 0.002;
    config.ppo.lr_schedule = dialnav_learner::ppo::Schedule::Linear;
    config.ppo.ent_coef = 0.01;
    config.ppo.ent_schedule = dialnav_learner::ppo::Schedule::Linear;
    let dir = temp_dir("schedules");
    train(&config, &domain, &dir, false);
    let update_column = |key: &str| -> Vec<f64> {
        column(&dir, "updates.jsonl", key)
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let close = |got: Vec<f64>, want: [f64; 4]| {
        assert_eq!(got.len(), 4, "{got:?}");
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-9, "{got:?} != {want:?}");
        }
    };
    // Each update starts at 0, 512, 1024, 1536 of 2048 steps.
    close(update_column("ent_coef"), [0.01, 0.0075, 0.005, 0.0025]);
    close(
        update_column("learning_rate"),
        [0.002, 0.0015, 0.001, 0.0005],
    );
}
