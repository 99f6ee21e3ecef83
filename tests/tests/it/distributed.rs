//! Distributed training end to end on loopback, with real processes:
//! `learner serve` and `actor --connect` (built by `scripts/test` before the
//! tests run). Every wait polls a condition (a metric, a file, an exit) up
//! to a deadline; none sleeps for a fixed time and hopes.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::support::certs;
use crate::support::procs;

use procs::*;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

#[test]
fn serve_with_one_actor_in_sync_mode_equals_local_mode() {
    let _one = serialized();
    // 6 updates of 16 envs × 32 steps.
    let steps = "3072";
    let local_dir = temp_dir("parity-local");
    let status = Command::new(bin("learner"))
        .args(["local", "--config"])
        .arg(data("easy.toml"))
        .arg("--domain")
        .arg(data("two_rooms.toml"))
        .args(["--total-steps", steps, "--seed", "5", "--run-dir"])
        .arg(&local_dir)
        .stdout(Stdio::null())
        .status()
        .expect("learner local");
    assert!(status.success());

    let serve_dir = temp_dir("parity-serve");
    let mut learner = serve(
        &serve_dir,
        &["--total-steps", steps, "--seed", "5"],
        &temp_dir("parity-serve.log"),
    );
    let mut a = actor(&learner.grpc, &[], &temp_dir("parity-actor.log"));
    let summary = learner.proc.line("{", Duration::from_secs(120));
    assert!(summary.contains("\"env_steps\":3072"), "{summary}");
    assert!(
        learner
            .proc
            .wait(Duration::from_secs(20))
            .is_some_and(|s| s.success())
    );
    assert!(
        a.wait(Duration::from_secs(20)).is_some_and(|s| s.success()),
        "the actor exits 0 once the run is complete"
    );
    assert_eq!(
        weights(&local_dir.join("last")),
        weights(&serve_dir.join("last")),
        "local mode and serve + one actor (sync, same seeds) give the same weights"
    );
    assert_eq!(
        evals_but_wall_time(&local_dir),
        evals_but_wall_time(&serve_dir)
    );
}

/// 16 env slots among `k` actors of 16 / k environments each, until at
/// least 20 updates: not one chunk dropped or refused, each update one
/// chunk per actor.
fn sync_actors_drop_nothing(k: usize) {
    let dir = temp_dir(&format!("slots-{k}"));
    let min = k.to_string();
    let mut learner = serve(
        &dir,
        &["--total-steps", "100000000", "--min-actors", &min],
        &temp_dir(&format!("slots-{k}-serve.log")),
    );
    let m = learner.metrics.clone();
    let envs = (16 / k).to_string();
    let _actors: Vec<Proc> = (0..k)
        .map(|i| {
            actor(
                &learner.grpc,
                &["--envs", &envs],
                &temp_dir(&format!("slots-{k}-{i}.log")),
            )
        })
        .collect();
    let s = wait_for(Duration::from_secs(180), "20 updates", || {
        let s = scrape(&m)?;
        (s["dialnav_learner_updates_total"] >= 20.0).then_some(s)
    });
    let updates = s["dialnav_learner_updates_total"];
    assert_eq!(s["dialnav_learner_env_slots"], 16.0);
    assert_eq!(s["dialnav_learner_assigned_slots"], 16.0);
    assert_eq!(s["dialnav_learner_idle_actors"], 0.0);
    assert_eq!(s["dialnav_learner_slot_reassignments_total"], 0.0);
    assert_eq!(
        s["dialnav_learner_stale_chunks_dropped_total"], 0.0,
        "{k} actors: a chunk was wasted"
    );
    assert_eq!(
        s["dialnav_learner_rejected_chunks_total{reason=\"slots\"}"],
        0.0
    );
    // Counted at dequeue: the updates' chunks, plus at most one batch
    // being gathered.
    let accepted = s["dialnav_learner_accepted_chunks_total"];
    let k = k as f64;
    assert!(
        accepted >= updates * k && accepted <= (updates + 1.0) * k,
        "{accepted} chunks accepted for {updates} updates of {k} groups"
    );
    stop_cleanly(&mut learner);
}

#[test]
fn sync_mode_with_two_actors_wastes_no_chunk() {
    let _one = serialized();
    sync_actors_drop_nothing(2);
}

#[test]
fn sync_mode_with_four_actors_wastes_no_chunk() {
    let _one = serialized();
    sync_actors_drop_nothing(4);
}

/// Two runs of serve + two actors with the same seed end with the same
/// weights and evaluations: each env slot plays the learner's seed
/// streams, whichever actor holds it, and batches are in slot order.
#[test]
fn two_sync_runs_with_two_actors_give_identical_weights() {
    let _one = serialized();
    // 20 updates of 16 envs × 32 steps.
    let steps = "10240";
    let run = |name: &str| {
        let dir = temp_dir(name);
        let mut learner = serve(
            &dir,
            &["--total-steps", steps, "--seed", "3", "--min-actors", "2"],
            &temp_dir(&format!("{name}-serve.log")),
        );
        let mut actors: Vec<Proc> = (0..2)
            .map(|i| {
                actor(
                    &learner.grpc,
                    &["--envs", "8"],
                    &temp_dir(&format!("{name}-{i}.log")),
                )
            })
            .collect();
        let summary = learner.proc.line("{", Duration::from_secs(180));
        assert!(summary.contains("\"env_steps\":10240"), "{summary}");
        assert!(
            learner
                .proc
                .wait(Duration::from_secs(20))
                .is_some_and(|s| s.success())
        );
        for a in &mut actors {
            assert!(a.wait(Duration::from_secs(20)).is_some_and(|s| s.success()));
        }
        dir
    };
    let (a, b) = (run("same-a"), run("same-b"));
    assert_eq!(
        weights(&a.join("last")),
        weights(&b.join("last")),
        "serve + two actors in sync mode with one seed gives one set of weights"
    );
    assert_eq!(evals_but_wall_time(&a), evals_but_wall_time(&b));
}

/// `--when-done hold`: once the run is complete its actor exits 0, and the
/// learner keeps `/metrics` up with the final values (the last evaluation,
/// the checkpoint time, the build), `/healthz` 200 and `dialnav.v1.Learner`
/// NOT_SERVING, until SIGTERM ends it with exit 0.
#[test]
fn a_finished_run_holds_its_final_metrics_until_the_stop_signal() {
    let _one = serialized();
    let dir = temp_dir("hold");
    let mut learner = serve(
        &dir,
        &["--total-steps", "2048", "--when-done", "hold"],
        &temp_dir("hold-serve.log"),
    );
    let mut a = actor(&learner.grpc, &[], &temp_dir("hold-actor.log"));
    let summary = learner.proc.line("{", Duration::from_secs(120));
    assert!(summary.contains("\"env_steps\":2048"), "{summary}");
    assert!(
        a.wait(Duration::from_secs(20)).is_some_and(|s| s.success()),
        "the actor exits 0 once the run is complete"
    );
    let status = tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(learner_health(&learner.grpc));
    assert_eq!(status, ServingStatus::NotServing);
    let s = scrape(&learner.metrics).expect("/metrics is still up");
    assert_eq!(s["dialnav_learner_env_steps_total"], 2048.0);
    assert_eq!(s["dialnav_learner_run_complete"], 1.0);
    for name in [
        "dialnav_learner_eval_success_rate",
        "dialnav_learner_last_checkpoint_timestamp_seconds",
    ] {
        assert!(s.contains_key(name), "{name} is not in the final scrape");
    }
    assert!(
        s.iter()
            .any(|(k, v)| k.starts_with("dialnav_build_info{") && *v == 1.0),
        "no dialnav_build_info"
    );
    assert_eq!(
        http_get(&learner.metrics, "/healthz").map(|r| r.0),
        Some(200)
    );
    assert!(
        learner.proc.wait(Duration::ZERO).is_none(),
        "the learner holds"
    );
    stop_cleanly(&mut learner);
}

/// The Grafana dashboard (deploy/monitoring/dashboard.json) asks only for
/// metrics the binaries export: every `dialnav_*` and `process_*` name in
/// its queries is in a scrape of a short serve + actor run (after the first
/// evaluation and checkpoint, so the gauges that wait for a value are
/// there). Both scrapes pass `promtool check metrics` where promtool is
/// installed (deploy/install-tools; CI).
#[test]
fn every_dashboard_query_names_only_exported_metrics() {
    let _one = serialized();
    let dir = temp_dir("dashboard");
    let mut learner = serve(
        &dir,
        &["--total-steps", "100000000"],
        &temp_dir("dashboard-serve.log"),
    );
    let log = temp_dir("dashboard-actor.log");
    let _a = actor(&learner.grpc, &["--metrics-listen", "127.0.0.1:0"], &log);
    let actor_metrics = wait_for(
        Duration::from_secs(60),
        "the actor's metrics address",
        || {
            let text = std::fs::read_to_string(&log).ok()?;
            let at = text.find("metrics on http://")? + "metrics on http://".len();
            let addr = text[at..].split_whitespace().next()?;
            Some(addr.trim_end_matches("/metrics").to_owned())
        },
    );
    wait_for(
        Duration::from_secs(180),
        "an evaluation and a checkpoint",
        || {
            let s = scrape(&learner.metrics)?;
            (s.contains_key("dialnav_learner_eval_success_rate")
                && s.contains_key("dialnav_learner_last_checkpoint_timestamp_seconds"))
            .then_some(())
        },
    );
    let mut exported = std::collections::HashSet::new();
    let mut texts = Vec::new();
    for (who, addr) in [("learner", &learner.metrics), ("actor", &actor_metrics)] {
        let (code, body) = http_get(addr, "/metrics").expect("a scrape");
        assert_eq!(code, 200, "{who}");
        for line in body
            .lines()
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
        {
            let name = line.split(['{', ' ']).next().unwrap();
            exported.insert(name.to_owned());
        }
        texts.push((who, body));
    }
    let path = dialnav_tests::workspace_root().join("deploy/monitoring/dashboard.json");
    let dashboard: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut queries = Vec::new();
    collect_queries(&dashboard, &mut queries);
    let mut asked = std::collections::BTreeSet::new();
    for q in &queries {
        for word in q.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':')) {
            if word.starts_with("dialnav_") || word.starts_with("process_") {
                asked.insert(word.to_owned());
            }
        }
    }
    assert!(
        asked.len() >= 20,
        "only {} metric names in the dashboard",
        asked.len()
    );
    let missing: Vec<_> = asked.iter().filter(|n| !exported.contains(*n)).collect();
    assert!(
        missing.is_empty(),
        "the dashboard asks for metrics no binary exports: {missing:?}"
    );
    match Command::new("promtool").arg("--version").output() {
        Ok(o) if o.status.success() => {
            for (who, body) in &texts {
                let mut child = Command::new("promtool")
                    .args(["check", "metrics"])
                    .stdin(Stdio::piped())
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap();
                use std::io::Write as _;
                child
                    .stdin
                    .take()
                    .unwrap()
                    .write_all(body.as_bytes())
                    .unwrap();
                let out = child.wait_with_output().unwrap();
                assert!(
                    out.status.success(),
                    "promtool check metrics on the {who}'s scrape: {}{}",
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
        }
        _ => eprintln!(
            "skipping `promtool check metrics`: promtool is not installed (deploy/install-tools installs it)"
        ),
    }
    stop_cleanly(&mut learner);
}

/// Every `expr` and `query` string in a Grafana dashboard, depth first.
fn collect_queries(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                match (k.as_str(), v) {
                    ("expr" | "query" | "definition", serde_json::Value::String(s)) => {
                        out.push(s.clone())
                    }
                    _ => collect_queries(v, out),
                }
            }
        }
        serde_json::Value::Array(a) => a.iter().for_each(|v| collect_queries(v, out)),
        _ => {}
    }
}

/// `dialnav.v1.Learner`'s health status, as a probe asks for it.
async fn learner_health(url: &str) -> ServingStatus {
    let channel = tonic::transport::Endpoint::from_shared(url.to_owned())
        .unwrap()
        .connect()
        .await
        .unwrap();
    HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: "dialnav.v1.Learner".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status()
}

/// A third actor finds every slot held and waits idle; when a holder is
/// killed mid-run, the idle actor takes its slots over at once and
/// training goes on, nothing wasted.
#[test]
fn an_idle_actor_takes_over_the_slots_of_one_that_leaves() {
    let _one = serialized();
    let dir = temp_dir("takeover");
    let mut learner = serve(
        &dir,
        &["--total-steps", "100000000", "--min-actors", "2"],
        &temp_dir("takeover-serve.log"),
    );
    let m = learner.metrics.clone();
    let a = actor(&learner.grpc, &["--envs", "8"], &temp_dir("takeover-a.log"));
    let _b = actor(&learner.grpc, &["--envs", "8"], &temp_dir("takeover-b.log"));
    wait_for(Duration::from_secs(60), "two actors training", || {
        (metric(&m, "dialnav_learner_updates_total")? >= 2.0).then_some(())
    });
    let _c = actor(&learner.grpc, &["--envs", "8"], &temp_dir("takeover-c.log"));
    wait_for(Duration::from_secs(60), "the third actor idle", || {
        let s = scrape(&m)?;
        (s["dialnav_learner_idle_actors"] == 1.0 && s["dialnav_learner_connected_actors"] == 3.0)
            .then_some(())
    });
    a.signal("KILL");
    let s = wait_for(
        Duration::from_secs(30),
        "the idle actor to take over",
        || {
            let s = scrape(&m)?;
            (s["dialnav_learner_slot_reassignments_total"] >= 1.0).then_some(s)
        },
    );
    assert_eq!(s["dialnav_learner_idle_actors"], 0.0);
    assert_eq!(s["dialnav_learner_assigned_slots"], 16.0);
    let at = s["dialnav_learner_updates_total"];
    let s = wait_for(
        Duration::from_secs(60),
        "updates after the takeover",
        || {
            let s = scrape(&m)?;
            (s["dialnav_learner_updates_total"] >= at + 3.0).then_some(s)
        },
    );
    assert_eq!(s["dialnav_learner_stale_chunks_dropped_total"], 0.0);
    assert_eq!(
        s["dialnav_learner_rejected_chunks_total{reason=\"slots\"}"],
        0.0
    );
    stop_cleanly(&mut learner);
}

#[test]
fn two_actors_train_one_killed_does_not_stop_training_and_sigterm_ends_cooperatively() {
    let _one = serialized();
    let dir = temp_dir("two");
    let mut learner = serve(
        &dir,
        &["--total-steps", "100000000", "--min-actors", "2"],
        &temp_dir("two-serve.log"),
    );
    let m = learner.metrics.clone();
    let a = actor(&learner.grpc, &["--envs", "8"], &temp_dir("two-a.log"));
    let _b = actor(&learner.grpc, &["--envs", "8"], &temp_dir("two-b.log"));
    wait_for(Duration::from_secs(60), "two connected actors", || {
        (metric(&m, "dialnav_learner_connected_actors")? == 2.0).then_some(())
    });
    let before = wait_for(Duration::from_secs(60), "a few updates", || {
        let s = scrape(&m)?;
        (s["dialnav_learner_updates_total"] >= 3.0).then_some(s)
    });
    for name in [
        "dialnav_learner_env_steps_total",
        "dialnav_learner_policy_version",
        "dialnav_learner_episodes_total",
        "dialnav_learner_accepted_chunks_total",
        "dialnav_learner_received_bytes_total",
        "dialnav_learner_update_duration_seconds_count",
        "dialnav_learner_rejected_chunks_total{reason=\"shape\"}",
    ] {
        assert!(before.contains_key(name), "/metrics lacks {name}");
    }
    assert!(before["dialnav_learner_env_steps_total"] > 0.0);
    assert!(before["dialnav_learner_received_bytes_total"] > 0.0);

    a.signal("KILL");
    wait_for(
        Duration::from_secs(30),
        "the killed actor to drop off",
        || (metric(&m, "dialnav_learner_connected_actors")? == 1.0).then_some(()),
    );
    let at_kill = metric(&m, "dialnav_learner_updates_total").unwrap();
    wait_for(
        Duration::from_secs(60),
        "updates with one actor left",
        || (metric(&m, "dialnav_learner_updates_total")? >= at_kill + 3.0).then_some(()),
    );

    // SIGTERM with an actor's streams open: final checkpoint, exit in bounded time.
    let steps = metric(&m, "dialnav_learner_env_steps_total").unwrap() as u64;
    learner.proc.signal("TERM");
    let status = learner.proc.wait(Duration::from_secs(30));
    assert!(
        status.is_some_and(|s| s.success()),
        "exit after SIGTERM: {status:?}"
    );
    let saved = checkpoint_steps(&dir).expect("a final checkpoint");
    assert!(
        saved >= steps,
        "final checkpoint at {saved} < {steps} seen before SIGTERM"
    );
}

#[test]
fn a_killed_learner_resumes_and_its_actors_reconnect_by_themselves() {
    let _one = serialized();
    let dir = temp_dir("restart");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let listen = format!("127.0.0.1:{port}");
    let common = [
        "--total-steps",
        "100000000",
        "--checkpoint-seconds",
        "1",
        "--listen",
        listen.as_str(),
    ];
    let first = serve(&dir, &common, &temp_dir("restart-1.log"));
    let actor_log = temp_dir("restart-actor.log");
    let mut a = actor(&first.grpc, &[], &actor_log);
    let saved = wait_for(
        Duration::from_secs(90),
        "a checkpoint with progress",
        || checkpoint_steps(&dir).filter(|s| *s >= 2048),
    );
    first.proc.signal("KILL");
    drop(first);
    let saved = checkpoint_steps(&dir).unwrap_or(saved);

    let mut resume = common.to_vec();
    resume.push("--resume");
    let second = serve(&dir, &resume, &temp_dir("restart-2.log"));
    let m = second.metrics.clone();
    let resumed_at = wait_for(Duration::from_secs(30), "the resumed counter", || {
        metric(&m, "dialnav_learner_env_steps_total")
    });
    assert!(
        resumed_at >= saved as f64,
        "env steps went back: {resumed_at} < checkpoint {saved}"
    );
    wait_for(
        Duration::from_secs(90),
        "training with the reconnected actor",
        || (metric(&m, "dialnav_learner_env_steps_total")? > resumed_at).then_some(()),
    );
    assert!(
        a.child.try_wait().unwrap().is_none(),
        "the actor was never restarted"
    );
    let log = std::fs::read_to_string(&actor_log).unwrap();
    assert!(log.contains("reconnecting"), "the actor reconnected: {log}");
    drop(second);
    let _ = a.wait(Duration::ZERO);
}

/// `learner serve --mode async --max-policy-lag 1` for `total_steps` in
/// `dir`, and two actors of 8 environments (logs named after `name`).
fn async_run(dir: &Path, name: &str, total_steps: &str) -> (Learner, [Proc; 2]) {
    let learner = serve(
        dir,
        &[
            "--total-steps",
            total_steps,
            "--mode",
            "async",
            "--max-policy-lag",
            "1",
            "--min-actors",
            "2",
        ],
        &temp_dir(&format!("{name}-serve.log")),
    );
    let actors = ["a", "b"].map(|a| {
        actor(
            &learner.grpc,
            &["--envs", "8"],
            &temp_dir(&format!("{name}-{a}.log")),
        )
    });
    (learner, actors)
}

#[test]
fn async_mode_trains_on_lagging_chunks_within_the_bound() {
    let _one = serialized();
    let dir = temp_dir("async");
    let (mut learner, _actors) = async_run(&dir, "async", "100000000");
    let m = learner.metrics.clone();
    let s = wait_for(Duration::from_secs(90), "async updates", || {
        let s = scrape(&m)?;
        (s["dialnav_learner_updates_total"] >= 6.0).then_some(s)
    });
    let lagged = s["dialnav_learner_policy_lag_versions_count"]
        - s["dialnav_learner_policy_lag_versions_bucket{le=\"0\"}"];
    assert!(s["dialnav_learner_policy_lag_versions_count"] >= 6.0);
    assert_eq!(
        s["dialnav_learner_policy_lag_versions_bucket{le=\"1\"}"],
        s["dialnav_learner_policy_lag_versions_count"],
        "no accepted chunk lags more than --max-policy-lag"
    );
    // Two actors that never wait for new weights: some chunks lag.
    assert!(lagged >= 1.0, "no lagging chunk was used: {s:?}");
    // The config leaves the correction to the mode: async mode's, written
    // into the run so a resume keeps it.
    let written: toml::Value =
        toml::from_str(&std::fs::read_to_string(dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(written["ppo"]["advantages"].as_str(), Some("vtrace"));
    assert_eq!(written["ppo"]["ratio"].as_str(), Some("decoupled"));
    stop_cleanly(&mut learner);
}

/// Async mode's actors never wait for weights, so the run's end finds them
/// pushing: the learner's queue closes a moment before the run-complete
/// marker goes out. They still hear that the run is complete and exit 0
/// (they once took the refused push for a lost learner and reconnected to
/// it forever).
#[test]
fn async_actors_exit_zero_when_the_run_completes() {
    let _one = serialized();
    let dir = temp_dir("async-done");
    let (mut learner, mut actors) = async_run(&dir, "async-done", "4096");
    let summary = learner.proc.line("{", Duration::from_secs(120));
    assert!(summary.contains("\"env_steps\":4096"), "{summary}");
    for (name, proc) in ["a", "b"].into_iter().zip(&mut actors) {
        let status = proc.wait(Duration::from_secs(20));
        assert!(
            status.is_some_and(|s| s.success()),
            "actor {name} did not exit 0 after the run completed: {status:?}"
        );
    }
    assert!(
        learner
            .proc
            .wait(Duration::from_secs(20))
            .is_some_and(|s| s.success())
    );
}

#[test]
fn an_actor_with_the_wrong_token_exits_non_zero_without_retrying() {
    let _one = serialized();
    let dir = temp_dir("token");
    let token = temp_dir("token.txt");
    std::fs::write(&token, "s3cret\n").unwrap();
    let learner = serve(
        &dir,
        &[
            "--total-steps",
            "100000000",
            "--token-file",
            token.to_str().unwrap(),
        ],
        &temp_dir("token-serve.log"),
    );
    let wrong = temp_dir("wrong.txt");
    std::fs::write(&wrong, "guess").unwrap();
    let log = temp_dir("token-actor.log");
    for file in [Some(&wrong), None] {
        let mut args: Vec<&str> = Vec::new();
        if let Some(f) = file {
            args.extend(["--token-file", f.to_str().unwrap()]);
        }
        let mut a = actor(&learner.grpc, &args, &log);
        let status = a.wait(Duration::from_secs(30)).expect("the actor gives up");
        assert_eq!(status.code(), Some(1));
        let text = std::fs::read_to_string(&log).unwrap();
        assert!(text.contains("token"), "{text}");
        assert!(!text.contains("s3cret"), "the token is never logged");
    }
    let mut ok = actor(
        &learner.grpc,
        &["--token-file", token.to_str().unwrap()],
        &log,
    );
    wait_for(
        Duration::from_secs(60),
        "training with the right token",
        || (metric(&learner.metrics, "dialnav_learner_env_steps_total")? > 0.0).then_some(()),
    );
    assert!(ok.child.try_wait().unwrap().is_none());
    let serve_log = std::fs::read_to_string(temp_dir("token-serve.log")).unwrap();
    assert!(!serve_log.contains("s3cret") && !serve_log.contains("guess"));
    let _ = ok.wait(Duration::ZERO);
}

/// Training over mutual TLS with a token: `learner serve --tls-cert
/// --tls-key --tls-client-ca` and an actor `--connect https://…` with the
/// CA and its own certificate; a bad TLS file is exit 2 naming its flag.
#[test]
fn training_runs_over_mutual_tls() {
    let _one = serialized();
    let dir = temp_dir("tls");
    let c = certs::make(&dir.join("certs"), "run");
    let token = temp_dir("tls-token.txt");
    std::fs::write(&token, "s3cret\n").unwrap();
    let p = |x: &Path| x.display().to_string();
    let (cert, key, ca, tok) = (p(&c.server_cert), p(&c.server_key), p(&c.ca), p(&token));
    let mut learner = serve(
        &dir.join("run"),
        &[
            "--total-steps",
            "100000000",
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--tls-client-ca",
            &ca,
            "--token-file",
            &tok,
        ],
        &temp_dir("tls-serve.log"),
    );
    let url = learner.grpc.replace("http://", "https://");
    let (ccert, ckey) = (p(&c.client_cert), p(&c.client_key));
    let _a = actor(
        &url,
        &[
            "--tls-ca",
            &ca,
            "--tls-cert",
            &ccert,
            "--tls-key",
            &ckey,
            "--token-file",
            &tok,
        ],
        &temp_dir("tls-actor.log"),
    );
    let m = learner.metrics.clone();
    wait_for(Duration::from_secs(90), "updates over TLS", || {
        (metric(&m, "dialnav_learner_updates_total")? >= 3.0).then_some(())
    });
    stop_cleanly(&mut learner);

    let missing = dir.join("missing.pem");
    let out = Command::new(bin("learner"))
        .args(["serve", "--listen", "127.0.0.1:0", "--tls-cert"])
        .arg(&missing)
        .arg("--tls-key")
        .arg(&c.server_key)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--tls-cert") && err.contains("missing.pem"),
        "{err}"
    );
    let out = Command::new(bin("learner"))
        .args(["serve", "--listen", "127.0.0.1:0", "--tls-cert"])
        .arg(&c.server_cert)
        .arg("--tls-key")
        .arg(&c.ca)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "a certificate as the key: {err}"
    );
    assert!(err.contains("--tls-key"), "{err}");
    let out = Command::new(bin("actor"))
        .args(["--connect", "http://127.0.0.1:9", "--tls-ca"])
        .arg(&c.ca)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("https://"), "{err}");
}
