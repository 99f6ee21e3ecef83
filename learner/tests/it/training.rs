//! Local-mode training end to end: an easy variant is learned, the same seed
//! gives the same run, and a stopped-and-resumed run equals a straight one.

use std::path::{Path, PathBuf};

use dialnav_learner::cli::validate::in_flag_terms;
use dialnav_learner::run::checkpoint::Checkpoint;
use dialnav_learner::run::engine::RunOptions;
use dialnav_learner::run::error::LearnerError;
use dialnav_learner::run::learned::load_policy;
use dialnav_learner::run::local::run_local;
use dialnav_learner::run::run_dir::{Summary, evals_without_wall_time};
use dialnav_learner::train::config::RunConfig;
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
    run_local(
        config,
        &options(domain, dir, resume, overwrite),
        &mut std::io::sink(),
    )
}

fn options(domain: &str, dir: &Path, resume: bool, overwrite: bool) -> RunOptions {
    RunOptions {
        run_dir: dir.to_path_buf(),
        resume: resume
            .then(|| Checkpoint::open(&dir.join("last")).expect("a checkpoint to resume")),
        overwrite,
        domain_toml: domain.to_owned(),
        device: Device::Cpu,
        init_from: None,
    }
}

/// A fresh run whose weights start as `init`'s (`--init-from`).
fn train_from(
    config: &RunConfig,
    domain: &str,
    dir: &Path,
    init: &Path,
    overwrite: bool,
) -> Result<Summary, LearnerError> {
    let opts = RunOptions {
        init_from: Some(init.to_path_buf()),
        ..options(domain, dir, false, overwrite)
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
    // summary.json says which dialnav and which CPU the run came from.
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("summary.json")).unwrap()).unwrap();
    assert_eq!(written["dialnav_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(written["revision"], dialnav_proto::build_info::REVISION);
    assert_eq!(
        written["cpu"],
        dialnav_learner::train::device::this_cpu().as_str(),
        "summary.json records the CPU as `learner info` names it"
    );
    assert!(!first.provenance.cpu.is_empty());
    let second = train(&config, &domain, &b, false);
    assert_eq!(first.best, second.best);
    assert_eq!(weights(&a.join("last")), weights(&b.join("last")));
    // The same evaluations, apart from when they ended.
    let evals = |d: &Path| evals_without_wall_time(d).unwrap();
    assert_eq!(evals(&a), evals(&b));
    assert_wall_seconds_rise_to(&a, first.wall_seconds);
}

/// `evals.jsonl`'s `wall_seconds` are positive, rise row by row, and end
/// within the run's `wall_seconds` (summary.json's).
fn assert_wall_seconds_rise_to(dir: &Path, run_wall_seconds: f64) {
    let walls: Vec<f64> = column(dir, "evals.jsonl", "wall_seconds")
        .iter()
        .map(|v| v.as_f64().expect("wall_seconds"))
        .collect();
    assert!(!walls.is_empty());
    assert!(walls[0] > 0.0, "{walls:?}");
    assert!(walls.windows(2).all(|w| w[0] < w[1]), "{walls:?}");
    assert!(
        *walls.last().unwrap() <= run_wall_seconds,
        "{walls:?} vs {run_wall_seconds}"
    );
}

#[test]
fn a_fresh_run_started_from_a_checkpoint_begins_with_its_policy() {
    let (config, domain) = easy();
    let source = temp_dir("init-source");
    let trained = train(&config, &domain, &source, false).best.unwrap();
    assert!(trained.success_rate >= 0.9, "{}", trained.success_rate);
    let best = source.join("best");
    // One update of 512 env steps, then an evaluation of 100 episodes.
    let (short, _) = easy_short(512, 512, 100);
    let (from, fresh) = (temp_dir("init-from"), temp_dir("init-fresh"));
    let started = train_from(&short, &domain, &from, &best, false).unwrap();
    let unstarted = train(&short, &domain, &fresh, false);
    let success = |s: &Summary| s.best.unwrap().success_rate;
    assert!(
        success(&started) >= 0.9 && success(&unstarted) < 0.5,
        "after one update: {} from the checkpoint, {} from the seed's weights",
        success(&started),
        success(&unstarted)
    );
    let init: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(from.join("init_from.json")).unwrap())
            .unwrap();
    assert_eq!(init["checkpoint"], best.display().to_string());
    assert_eq!(init["env_steps"], trained.env_steps);

    // Refused before the run directory is made: another method, another
    // [policy], another domain's input width.
    let mut dpp = short.clone();
    dpp.train.method = dialnav_learner::policies::Method::DpP;
    let mut smaller = short.clone();
    smaller.policy.hidden = 32;
    let paper = dialnav_common::env::domain::PAPER_DOMAIN_TOML;
    for (name, config, domain, says) in [
        ("method", &dpp, domain.as_str(), "dp-p"),
        ("policy", &smaller, domain.as_str(), "[policy]"),
        ("domain", &short, paper, "shape"),
    ] {
        let dir = temp_dir(&format!("init-refused-{name}"));
        let err = train_from(config, domain, &dir, &best, false).unwrap_err();
        assert!(
            matches!(&err, LearnerError::InitFrom { checkpoint, .. } if checkpoint == &best),
            "{name}: {err}"
        );
        let err = in_flag_terms(err).to_string();
        assert!(
            err.contains("--init-from") && err.contains(says),
            "{name}: {err}"
        );
        assert!(
            !dir.exists(),
            "{name}: a refused run made {}",
            dir.display()
        );
    }

    // With --overwrite, the checkpoint is read before the old run is
    // cleared: a refused one leaves that run whole, and one inside the run
    // directory being overwritten still starts the new run.
    let err = train_from(&dpp, &domain, &source, &best, true).unwrap_err();
    assert!(matches!(err, LearnerError::InitFrom { .. }), "{err}");
    assert!(
        best.join("model.safetensors").exists(),
        "a refused --init-from cleared the old run"
    );
    let over = train_from(&short, &domain, &source, &best, true).unwrap();
    assert!(success(&over) >= 0.9, "{}", success(&over));
    assert!(source.join("init_from.json").exists());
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
    // Across the two sessions the evaluations' wall-clock time goes on rising.
    assert_wall_seconds_rise_to(&resumed, summary.wall_seconds);
    assert_eq!(summary.env_steps, 4096);
    assert!(summary.complete);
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
    assert!(matches!(err, LearnerError::RunDirNotEmpty { .. }), "{err}");
    // The command line says which flags fix it.
    let err = in_flag_terms(err);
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
    let text = in_flag_terms(err).to_string();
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
    config.ppo.lr_schedule = dialnav_learner::train::ppo::Schedule::Linear;
    config.ppo.ent_coef = 0.01;
    config.ppo.ent_schedule = dialnav_learner::train::ppo::Schedule::Linear;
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

#[test]
fn bf16_auto_computes_in_bf16_exactly_where_the_cpu_has_bf16_and_the_config_keeps_auto() {
    use dialnav_learner::train::ppo::Bf16;
    let (mut config, domain) = easy_short(512, 512, 10); // one update
    config.ppo.bf16 = Bf16::Auto;
    let dir = temp_dir("bf16-auto");
    let mut out = Vec::new();
    run_local(&config, &options(&domain, &dir, false, false), &mut out).unwrap();
    let out = String::from_utf8(out).unwrap();
    let here = if dialnav_learner::train::device::this_cpu_has_bf16() {
        "bf16"
    } else {
        "f32"
    };
    assert!(
        out.contains(&format!(
            "training joint in local mode on cpu ({here} update)"
        )),
        "{out}"
    );
    // The run keeps the choice, not this machine's answer to it.
    let written = RunConfig::load(&dir.join("config.toml")).unwrap();
    assert_eq!(written.ppo.bf16, Bf16::Auto);
    for forced in [Bf16::On, Bf16::Off] {
        config.ppo.bf16 = forced;
        let mut out = Vec::new();
        run_local(&config, &options(&domain, &dir, false, true), &mut out).unwrap();
        let want = if forced == Bf16::On { "bf16" } else { "f32" };
        assert!(
            String::from_utf8(out)
                .unwrap()
                .contains(&format!("on cpu ({want} update)")),
            "{forced:?}"
        );
    }
}

/// Why this machine cannot run the full-disk test, if it cannot: it needs
/// root and a mount namespace of its own (`unshare --mount`).
fn mount_namespace_unavailable() -> Option<String> {
    let probe = std::process::Command::new("unshare")
        .args(["--mount", "--propagation", "private", "true"])
        .output();
    match probe {
        Err(e) => Some(format!("unshare: {e}")),
        Ok(o) if !o.status.success() => Some(format!(
            "unshare --mount: {} (needs root)",
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Ok(_) => None,
    }
}

/// A run directory on a 3 MiB tmpfs (in a mount namespace the test makes):
/// the disk fills at a later checkpoint; `learner local` exits 1 naming the
/// directory and the error, the `last/` it wrote before still loads, and the
/// temporary directory the failed save left is removed at the next start.
#[test]
fn a_full_disk_ends_the_run_with_exit_1_and_leaves_last_loadable() {
    if let Some(why) = mount_namespace_unavailable() {
        eprintln!("full-disk test skipped: {why}");
        return;
    }
    let dir = temp_dir("enospc");
    let (mnt, out) = (dir.join("mnt"), dir.join("out"));
    std::fs::create_dir_all(&mnt).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    let (mut config, domain) = easy_short(10_000_000, 1024, 5);
    config.train.seed = 1;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, config.to_toml()).unwrap();
    let domain_path = dir.join("domain.toml");
    std::fs::write(&domain_path, &domain).unwrap();
    let run = mnt.join("run");
    let script = format!(
        "set -u
mount -t tmpfs -o size=3m tmpfs '{mnt}'
'{learner}' local --config '{config}' --domain '{domain}' --run-dir '{run}' >'{out}/stdout' 2>'{out}/stderr'
echo $? >'{out}/rc'
cp -a '{run}' '{out}/run'",
        mnt = mnt.display(),
        learner = env!("CARGO_BIN_EXE_learner"),
        config = config_path.display(),
        domain = domain_path.display(),
        run = run.display(),
        out = out.display(),
    );
    let status = std::process::Command::new("timeout")
        .args([
            "300",
            "unshare",
            "--mount",
            "--propagation",
            "private",
            "sh",
            "-c",
        ])
        .arg(&script)
        .status()
        .unwrap();
    assert!(status.success(), "the namespace script: {status}");
    let rc = std::fs::read_to_string(out.join("rc")).unwrap();
    let stderr = std::fs::read_to_string(out.join("stderr")).unwrap();
    assert_eq!(rc.trim(), "1", "exit 1 on a full disk: {stderr}");
    assert!(
        stderr.contains(&run.display().to_string()) && stderr.contains("No space left on device"),
        "the error names the directory and the cause: {stderr}"
    );
    let copy = out.join("run");
    let before = column(&copy, "updates.jsonl", "env_steps").len();
    assert!(before >= 2, "some training before the disk filled");
    load_policy(&copy.join("last")).expect("last/ still loads");
    let leftovers: Vec<_> = [".last.tmp", ".best.tmp"]
        .iter()
        .filter(|n| copy.join(n).exists())
        .collect();
    assert!(
        !leftovers.is_empty(),
        "the failed save left its temporary directory"
    );
    // The next start (here a resume with room to write) removes it.
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(copy.join("last/state.json")).unwrap())
            .unwrap();
    let at = state["env_steps"].as_u64().unwrap();
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(["local", "--resume", "--run-dir"])
        .arg(&copy)
        .args(["--total-steps", &(at + 512).to_string()])
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "the resume: {status}");
    for name in leftovers {
        assert!(
            !copy.join(name).exists(),
            "{name} removed at the next start"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
