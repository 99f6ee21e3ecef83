//! `learner local` as a process: SIGTERM ends the run after the update in
//! progress with a final checkpoint and exit 0, and `--resume` from that
//! checkpoint ends with the same weights as a run never stopped; a second
//! signal ends it at once, by SIGINT.

use std::time::Duration;

use crate::support::procs;

use procs::*;

fn local(run_dir: &std::path::Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "local",
        "--config",
        data("easy.toml").to_str().unwrap(),
        "--domain",
        data("two_rooms.toml").to_str().unwrap(),
        "--seed",
        "3",
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args
}

fn rows(run_dir: &std::path::Path) -> usize {
    std::fs::read_to_string(run_dir.join("updates.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn sigterm_ends_a_local_run_with_a_final_checkpoint_that_resumes_exactly() {
    let _one = serialized();
    let (stopped, straight) = (temp_dir("local-stopped"), temp_dir("local-straight"));
    let log = temp_dir("local-log");
    std::fs::create_dir_all(&log).unwrap();
    // easy.toml: 40,960 env steps in updates of 512 (80 updates).
    let mut run = Proc::spawn(
        &bin("learner"),
        &local(&stopped, &[]),
        &log.join("stopped.log"),
    );
    wait_for(Duration::from_secs(120), "two updates", || {
        (rows(&stopped) >= 2).then_some(())
    });
    run.signal("TERM");
    let status = run.wait(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| s.success()),
        "exit after SIGTERM: {status:?}"
    );
    // Every update logged is in the final checkpoint, and the run stopped
    // short of its total.
    let saved = checkpoint_steps(&stopped).expect("a final checkpoint in last/");
    assert_eq!(
        saved,
        512 * rows(&stopped) as u64,
        "checkpoint vs updates.jsonl"
    );
    assert!(saved < 40_960, "the run was not stopped: {saved} env steps");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stopped.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["env_steps"].as_u64(), Some(saved));
    assert_eq!(summary["complete"], false, "stopped short of its total");

    // A resumed run keeps its own config, domain and seed.
    let resume: Vec<String> = ["local", "--resume", "--run-dir", stopped.to_str().unwrap()]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
    let resumed = Proc::spawn(&bin("learner"), &resume, &log.join("resumed.log"));
    let whole = Proc::spawn(
        &bin("learner"),
        &local(&straight, &[]),
        &log.join("straight.log"),
    );
    for (mut p, name) in [(resumed, "resumed"), (whole, "straight")] {
        let status = p.wait(Duration::from_secs(300));
        assert!(status.is_some_and(|s| s.success()), "{name}: {status:?}");
    }
    assert_eq!(checkpoint_steps(&stopped), Some(40_960));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stopped.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["complete"], true);
    assert_eq!(
        weights(&stopped.join("last")),
        weights(&straight.join("last")),
        "a run stopped by SIGTERM and resumed differs from one never stopped"
    );
    for dir in [stopped, straight, log] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn a_second_ctrl_c_ends_a_local_run_at_once() {
    let _one = serialized();
    let (run_dir, log) = (temp_dir("local-twice"), temp_dir("local-twice-log"));
    std::fs::create_dir_all(&log).unwrap();
    // Updates of 65,536 env steps on the paper's domain: the one in progress
    // at the first signal takes many seconds, far longer than the second
    // signal takes to follow the first's log line.
    let config = log.join("long-updates.toml");
    std::fs::write(
        &config,
        "[ppo]\nnum_envs = 128\nn_steps = 512\n[train]\ntotal_steps = 1000000\n",
    )
    .unwrap();
    let args: Vec<String> = [
        "local",
        "--config",
        config.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    let stderr = log.join("stderr.log");
    let mut run = Proc::spawn(&bin("learner"), &args, &stderr);
    run.line("training", Duration::from_secs(60));
    run.signal("INT");
    wait_for(
        Duration::from_secs(60),
        "the first signal's log line",
        || {
            std::fs::read_to_string(&stderr)
                .ok()
                .filter(|t| t.contains("stop requested"))
        },
    );
    run.signal("INT");
    let status = run.wait(Duration::from_secs(60)).expect("the run ended");
    // Ended by SIGINT itself, as a process without a handler is (a shell
    // reports 130).
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(
        status.signal(),
        Some(2),
        "{status:?}: {}",
        std::fs::read_to_string(&stderr).unwrap_or_default()
    );
    assert!(
        checkpoint_steps(&run_dir).is_none(),
        "the second signal came before the first update ended"
    );
    for dir in [run_dir, log] {
        let _ = std::fs::remove_dir_all(dir);
    }
}
