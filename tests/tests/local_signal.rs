//! `learner local` as a process: SIGTERM ends the run after the update in
//! progress with a final checkpoint and exit 0, and `--resume` from that
//! checkpoint ends with the same weights as a run never stopped.

use std::time::Duration;

#[path = "support/procs.rs"]
mod procs;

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
