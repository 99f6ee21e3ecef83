//! Learner and actor processes for the process tests (`distributed.rs`,
//! `faults.rs`, `local_signal.rs`): spawned from the built binaries, their stdout lines on a
//! channel, `/metrics` scraped; every wait polls a condition up to a
//! deadline.
#![allow(dead_code)]

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use dialnav_common::agent::policy::FlatWeights;
use dialnav_learner::run::learned::load_policy;

/// The process tests run one at a time: each starts a learner and actors,
/// and on a 2-core machine two at once would starve each other's deadlines.
pub static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

pub fn serialized() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (`cargo test --workspace` does, and so scripts/test)",
        path.display()
    );
    path
}

pub fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../learner/tests/data")
        .join(name)
}

pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dialnav-dist-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A child process, killed when dropped; its stdout lines arrive on a channel.
pub struct Proc {
    pub child: Child,
    pub lines: Receiver<String>,
}

impl Proc {
    pub fn spawn(program: &Path, args: &[String], log: &Path) -> Proc {
        let mut child = Command::new(program)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(log).expect("log file"))
            .spawn()
            .expect("spawn");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        Proc { child, lines }
    }

    /// The first stdout line starting with `prefix`, within `timeout`.
    pub fn line(&self, prefix: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l.starts_with(prefix) => return l,
                Ok(_) => {}
                Err(e) => panic!("no line starting with {prefix:?}: {e}"),
            }
        }
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([format!("-{sig}"), self.child.id().to_string()])
            .status()
            .expect("kill")
            .success();
        assert!(ok, "kill -{sig} failed");
    }

    /// Waits for the exit, up to `timeout`.
    pub fn wait(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return Some(s);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct Learner {
    pub proc: Proc,
    pub grpc: String,
    pub metrics: String,
}

pub fn serve(run_dir: &Path, extra: &[&str], log: &Path) -> Learner {
    let mut args: Vec<String> = [
        "serve",
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--metrics-listen",
        "127.0.0.1:0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    if !extra.contains(&"--resume") {
        // A resumed run keeps its own config and domain.
        for (flag, file) in [("--config", "easy.toml"), ("--domain", "two_rooms.toml")] {
            args.extend([flag.to_owned(), data(file).display().to_string()]);
        }
    }
    if !extra.contains(&"--listen") {
        args.extend(["--listen".into(), "127.0.0.1:0".into()]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let proc = Proc::spawn(&bin("learner"), &args, log);
    let grpc =
        proc.line("listening on ", Duration::from_secs(60))["listening on ".len()..].to_owned();
    let metrics = proc.line("metrics on http://", Duration::from_secs(10))
        ["metrics on http://".len()..]
        .trim_end_matches("/metrics")
        .to_owned();
    Learner {
        proc,
        grpc: format!("http://{grpc}"),
        metrics,
    }
}

pub fn actor(url: &str, extra: &[&str], log: &Path) -> Proc {
    let mut args = vec!["--connect".to_string(), url.to_string()];
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn(&bin("actor"), &args, log)
}

/// `GET path` on `addr`: the status code and the body; `None` when the
/// endpoint does not answer.
pub fn http_get(addr: &str, path: &str) -> Option<(u16, String)> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let (head, body) = text.split_once("\r\n\r\n")?;
    let code = head.split_whitespace().nth(1)?.parse().ok()?;
    Some((code, body.to_owned()))
}

/// One scrape of `/metrics`, as `name{labels} -> value`; `None` when the
/// endpoint does not answer. Panics on a line that is not the text format.
pub fn scrape(addr: &str) -> Option<HashMap<String, f64>> {
    let (code, body) = http_get(addr, "/metrics")?;
    assert_eq!(code, 200, "/metrics on {addr}: {body}");
    let mut out = HashMap::new();
    for line in body
        .lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
    {
        let (name, value) = line
            .rsplit_once(' ')
            .unwrap_or_else(|| panic!("bad line {line:?}"));
        let value: f64 = value
            .parse()
            .unwrap_or_else(|_| panic!("bad value in {line:?}"));
        out.insert(name.to_owned(), value);
    }
    Some(out)
}

pub fn metric(addr: &str, name: &str) -> Option<f64> {
    scrape(addr)?.get(name).copied()
}

/// Polls `f` until it gives `Some`, up to `timeout`.
pub fn wait_for<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

pub fn weights(checkpoint: &Path) -> FlatWeights {
    load_policy(checkpoint)
        .expect("checkpoint loads")
        .2
        .to_flat()
}

/// `run_dir/evals.jsonl`'s rows without `wall_seconds`: what two runs of
/// one config and seed must agree on.
pub fn evals_but_wall_time(run_dir: &Path) -> Vec<serde_json::Value> {
    dialnav_learner::run::run_dir::evals_without_wall_time(run_dir).expect("evals.jsonl")
}

pub fn checkpoint_steps(run_dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(run_dir.join("last/state.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["env_steps"].as_u64()
}

/// SIGTERM, then a successful exit within 30 s.
pub fn stop_cleanly(learner: &mut Learner) {
    learner.proc.signal("TERM");
    let status = learner.proc.wait(Duration::from_secs(30));
    assert!(
        status.is_some_and(|s| s.success()),
        "exit after SIGTERM: {status:?}"
    );
}

/// A short run of `method` on the paper's domain (the easy test config's
/// learning settings, ENV_SPEC's environment), its `last` checkpoint.
pub fn trained(method: &str, dir: &Path) -> PathBuf {
    trained_with(method, dir, "")
}

/// [`trained`] with `policy` (TOML lines) added to the config's
/// `[policy]` table; the run's directory is named after both.
pub fn trained_with(method: &str, dir: &Path, policy: &str) -> PathBuf {
    let easy = std::fs::read_to_string(data("easy.toml")).unwrap();
    let learning = &easy[easy.find("[ppo]").unwrap()..];
    let tag: String = policy.chars().filter(char::is_ascii_alphanumeric).collect();
    let config = dir.join(format!("config-{method}{tag}.toml"));
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        &config,
        learning
            .replace("eval_episodes = 100", "eval_episodes = 5")
            .replace("[policy]\n", &format!("[policy]\n{policy}\n")),
    )
    .unwrap();
    let run = dir.join(format!("run-{method}{tag}"));
    let o = Command::new(bin("learner"))
        .args([
            "local",
            "--method",
            method,
            "--total-steps",
            "1024",
            "--config",
        ])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    run.join("last")
}

/// The Python stubs of `dialnav.v1.Policy`, generated into `dir/stubs` by
/// `examples/python/generate` with `python` (the test venv's: grpcio-tools).
pub fn policy_stubs(python: &Path, dir: &Path) -> PathBuf {
    let stubs = dir.join("stubs");
    let o = Command::new(dialnav_tests::workspace_root().join("examples/python/generate"))
        .arg(&stubs)
        .env("PYTHON", python)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    stubs
}

/// The test venv's python (`scripts/test-venv`), or `None` (with the reason
/// printed) to skip; missing while `DIALNAV_REQUIRE_TEST_VENV` is set
/// (`scripts/test` sets it), a failure.
pub fn test_python() -> Option<PathBuf> {
    let python = dialnav_tests::workspace_root().join("target/test-venv/bin/python");
    if python.exists() {
        return Some(python);
    }
    let why = format!(
        "{} is missing: run scripts/test-venv (scripts/test does)",
        python.display()
    );
    assert!(
        std::env::var_os("DIALNAV_REQUIRE_TEST_VENV").is_none(),
        "{why}"
    );
    eprintln!("skipped: {why}");
    None
}
