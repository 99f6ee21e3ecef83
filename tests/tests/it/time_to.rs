//! `scripts/time-to`'s own logic, against a stand-in `learner` that
//! writes made-up runs: the per-seed rows, the median with a seed that
//! never reached the threshold counted as slowest, the refusal of a binary
//! built from another commit, and the checks of its flags.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn head() -> String {
    let out = Command::new("git")
        .args(["-C", root().to_str().unwrap(), "rev-parse", "HEAD"])
        .output()
        .expect("git runs");
    String::from_utf8(out.stdout).unwrap().trim().to_owned()
}

/// A directory of its own under the system's temporary directory.
fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dialnav-time-to-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A stand-in `learner` reporting `revision`: `local` writes a run whose
/// evaluations reach 0.90 at seed × 100,000 env steps and seed × 10 s
/// (never for seed 3), `eval` prints a success of 0.9 + seed / 100.
fn fake_learner(dir: &Path, revision: &str) -> PathBuf {
    let path = dir.join("learner");
    let script = format!(
        r#"#!/usr/bin/env bash
set -eu
case "$1" in
  --version) echo "learner 0.1.0 (revision {revision})" ;;
  info) echo "cpu: Test CPU, 2 logical CPU(s); avx2"; echo "bf16: f32 here"; echo "threads: 2 intra-op" ;;
  local)
    while [ $# -gt 0 ]; do
      case "$1" in --seed) seed=$2; shift ;; --run-dir) dir=$2; shift ;; esac; shift
    done
    mkdir -p "$dir"
    printf '[train]\nmethod = "joint"\nseed = %s\n' "$seed" > "$dir/config.toml"
    : > "$dir/evals.jsonl"
    for i in 1 2 3 4; do
      s=0.5
      if [ "$seed" != 3 ] && [ "$i" -ge "$seed" ]; then s=0.92; fi
      echo "{{\"env_steps\": $((i * 100000)), \"success_rate\": $s, \"wall_seconds\": $((i * 10))}}" >> "$dir/evals.jsonl"
    done ;;
  eval)
    while [ $# -gt 0 ]; do case "$1" in --checkpoint) ck=$2; shift ;; esac; shift; done
    seed=$(sed -n 's/^seed = //p' "$(dirname "$ck")/config.toml")
    echo "{{\"success_rate\": 0.9$seed, \"success_se\": 0.008}}" ;;
esac
"#
    );
    std::fs::write(&path, script).unwrap();
    Command::new("chmod").arg("+x").arg(&path).status().unwrap();
    path
}

fn time_to(args: &[&str]) -> Output {
    Command::new("python3")
        .arg(root().join("scripts/time-to"))
        .args(args)
        .output()
        .expect("python3 runs")
}

#[test]
fn run_mode_reports_every_seed_and_counts_a_miss_as_slowest() {
    let dir = temp("run");
    let learner = fake_learner(&dir, &head());
    let out = dir.join("out");
    let o = time_to(&[
        "run",
        "--seeds",
        "1-3",
        "--out",
        out.to_str().unwrap(),
        "--learner",
        learner.to_str().unwrap(),
        "--allow-busy",
        "--allow-dirty",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("time-to.json")).unwrap()).unwrap();
    assert_eq!(summary["commit"], head());
    assert_eq!(
        summary["machine"]["cpu"],
        "Test CPU, 2 logical CPU(s); avx2"
    );
    let seeds = summary["seeds"].as_array().unwrap();
    assert_eq!(seeds.len(), 3);
    assert_eq!(seeds[0]["first_env_steps"], 100_000);
    assert_eq!(seeds[1]["first_wall_seconds"], 20.0);
    assert!(
        seeds[2]["first_env_steps"].is_null(),
        "seed 3 never reaches 0.90"
    );
    assert_eq!(seeds[2]["final_success"], 0.93);
    assert_eq!(summary["reached"], 2);
    // Seeds 1 and 2 took 10 s and 20 s; seed 3 missed: median 20, slowest a miss.
    assert_eq!(summary["median_seconds_to_threshold"], 20.0);
    assert!(
        summary["max_seconds_to_threshold"].is_null(),
        "JSON has no infinity"
    );
    assert_eq!(summary["final_at_least_threshold"], 3);
    let table = std::fs::read_to_string(out.join("time-to.md")).unwrap();
    assert!(table.contains("| 3 | not reached | — |"), "{table}");
    assert!(
        table.contains("median time 20.0 s, slowest not reached"),
        "{table}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn run_mode_refuses_another_build_and_bad_flags() {
    let dir = temp("refuse");
    let stale = fake_learner(&dir, &"0".repeat(40));
    let o = time_to(&[
        "run",
        "--seeds",
        "1",
        "--out",
        dir.join("out").to_str().unwrap(),
        "--learner",
        stale.to_str().unwrap(),
        "--allow-busy",
        "--allow-dirty",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("was built from 0000"), "{stderr}");
    assert!(!dir.join("out").exists(), "nothing was run");
    for (seeds, message) in [
        ("3-1", "runs backwards"),
        ("1,1", "listed twice"),
        ("x", "seeds are"),
    ] {
        let o = time_to(&["run", "--seeds", seeds, "--out", "unused"]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{seeds}: {stderr}");
        assert!(stderr.contains(message), "{seeds}: {stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn report_mode_reads_run_directories() {
    let dir = temp("report");
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(
        run.join("evals.jsonl"),
        "{\"env_steps\": 100000, \"success_rate\": 0.4, \"wall_seconds\": 12.0}\n\
         {\"env_steps\": 200000, \"success_rate\": 0.95, \"wall_seconds\": 30.0}\n",
    )
    .unwrap();
    let o = time_to(&[run.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("| 200,000 | 0.5 min | 0.95 (200,000) |"),
        "{stdout}"
    );
    let o = time_to(&[dir.join("none").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
}
