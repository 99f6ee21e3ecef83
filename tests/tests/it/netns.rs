//! `scripts/netns-cluster` end to end: the learner and two actors in their
//! own network namespaces, joined through a bridge, train two updates; the
//! script exits 0, prints its JSON line (env steps, wire bytes per env step,
//! two connected actors) and leaves no namespace behind. Needs root and a
//! kernel with network namespaces, veth and bridges: elsewhere (not root, an
//! unprivileged container) it prints why and passes. Where the kernel lacks
//! `sch_netem` it runs the script with `--no-netem` and says so. It runs
//! the binaries the test run built (beside the test binary), and the
//! script's `--timeout` bounds the run.
// The release binaries need libtorch: the module is `cfg(feature = "agent")`.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dialnav_tests::workspace_root;

/// Env steps to train: two updates of the paper's 32 × 128.
const STEPS: u64 = 8192;
/// The script's own bound (`--timeout`), and ours a little beyond it.
const SCRIPT_TIMEOUT_S: u64 = 300;
const TEST_TIMEOUT: Duration = Duration::from_secs(SCRIPT_TIMEOUT_S + 60);

/// Runs `ip ARGS`; its trimmed stderr on failure.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).trim().to_string())
    }
}

fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status").is_ok_and(|s| {
        s.lines()
            .find_map(|l| l.strip_prefix("Uid:"))
            .and_then(|ids| ids.split_whitespace().next())
            == Some("0")
    })
}

/// A namespace deleted when dropped.
struct Namespace(String);

impl Drop for Namespace {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.0]);
    }
}

/// What this machine can do, probed in a throwaway namespace: `Err(why)`
/// when the cluster cannot run here at all, else whether netem works (and
/// tc's reason when it does not).
fn probe(prefix: &str) -> Result<Result<(), String>, String> {
    if !is_root() {
        return Err("not root: ip netns needs root".into());
    }
    let ns = format!("{prefix}probe");
    ip(&["netns", "add", &ns]).map_err(|e| format!("ip netns add failed: {e}"))?;
    let _ns = Namespace(ns.clone());
    let (veth, peer, bridge) = (
        format!("{prefix}p0"),
        format!("{prefix}p1"),
        format!("{prefix}pb"),
    );
    ip(&[
        "-n", &ns, "link", "add", &veth, "type", "veth", "peer", "name", &peer,
    ])
    .map_err(|e| format!("cannot create a veth pair: {e}"))?;
    ip(&["-n", &ns, "link", "add", &bridge, "type", "bridge"])
        .map_err(|e| format!("cannot create a bridge: {e}"))?;
    ip(&["netns", "exec", &ns, "ip", "link", "set", "lo", "up"])
        .map_err(|e| format!("ip netns exec failed: {e}"))?;
    let netem = ip(&[
        "netns", "exec", &ns, "tc", "qdisc", "add", "dev", &veth, "root", "netem", "delay", "2ms",
        "rate", "1gbit",
    ]);
    Ok(netem)
}

/// Namespaces whose names start with `prefix`.
fn namespaces_with(prefix: &str) -> Vec<String> {
    let out = Command::new("ip")
        .args(["netns", "list"])
        .output()
        .expect("ip netns list");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|name| name.starts_with(prefix))
        .map(str::to_string)
        .collect()
}

/// The number after `"key":` in a flat JSON line.
fn number(json: &str, key: &str) -> Option<f64> {
    let at = json.find(&format!("\"{key}\":"))? + key.len() + 3;
    let text: String = json[at..]
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | '+' | 'e' | 'E'))
        .collect();
    text.parse().ok()
}

#[test]
fn netns_cluster_trains_across_namespaces() {
    let prefix = format!("dnt{}-", std::process::id());
    let netem = match probe(&prefix) {
        Err(why) => {
            eprintln!("netns test skipped: {why}");
            return;
        }
        Ok(netem) => netem,
    };
    let root = workspace_root();
    // The learner and actor of this build, as the process tests run them.
    let bins = crate::support::procs::bin("learner")
        .parent()
        .expect("a directory")
        .to_path_buf();

    let mut args = vec![
        "--no-build".to_string(),
        "--prefix".into(),
        prefix.clone(),
        "--steps".into(),
        STEPS.to_string(),
        "--timeout".into(),
        SCRIPT_TIMEOUT_S.to_string(),
    ];
    if let Err(why) = &netem {
        eprintln!("netem unavailable here ({why}): running with --no-netem");
        args.push("--no-netem".into());
    }
    let dir = std::env::temp_dir().join(format!("dialnav-netns-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let (out_path, err_path) = (dir.join("stdout"), dir.join("stderr"));
    let started = Instant::now();
    let mut child = Command::new(root.join("scripts/netns-cluster"))
        .current_dir(&root)
        .env("DIALNAV_BIN_DIR", &bins)
        .args(&args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).expect("stdout file"))
        .stderr(std::fs::File::create(&err_path).expect("stderr file"))
        .spawn()
        .expect("spawn scripts/netns-cluster");
    // The script bounds itself; this only guards against the script's own
    // bug: SIGTERM (its trap cleans up), then SIGKILL.
    let mut terminated: Option<Instant> = None;
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait for the script") {
            break status;
        }
        match terminated {
            None if started.elapsed() > TEST_TIMEOUT => {
                let _ = Command::new("kill")
                    .args(["-TERM", &child.id().to_string()])
                    .status();
                terminated = Some(Instant::now());
            }
            Some(t) if t.elapsed() > Duration::from_secs(30) => {
                let _ = child.kill();
                break child.wait().expect("wait for the killed script");
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let stdout = std::fs::read_to_string(&out_path).unwrap_or_default();
    let stderr = std::fs::read_to_string(&err_path).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "scripts/netns-cluster {} ({:.0} s, {status}):\n{stdout}",
        args.join(" "),
        started.elapsed().as_secs_f64()
    );
    eprintln!("{stderr}");

    let left = namespaces_with(&prefix);
    for ns in &left {
        let _ = ip(&["netns", "del", ns]);
    }
    assert!(terminated.is_none(), "the script overran its own --timeout");
    assert!(
        status.success(),
        "scripts/netns-cluster failed ({status}):\n{stdout}\n{stderr}"
    );
    assert!(left.is_empty(), "namespaces left behind: {left:?}");

    let json = stdout
        .lines()
        .find(|l| l.starts_with("{\"env_steps\":"))
        .unwrap_or_else(|| panic!("no JSON line in:\n{stdout}"));
    let env_steps = number(json, "env_steps").expect("env_steps");
    assert!(
        env_steps >= STEPS as f64,
        "env_steps {env_steps} < {STEPS}: {json}"
    );
    let per_step = number(json, "bytes_per_env_step").expect("bytes_per_env_step");
    assert!(per_step > 0.0, "bytes per env step {per_step}: {json}");
    assert!(
        number(json, "env_steps_per_second").is_some_and(|s| s > 0.0),
        "{json}"
    );
    assert_eq!(number(json, "max_connected_actors"), Some(2.0), "{json}");
    let netem_json = if netem.is_ok() {
        "\"netem\":true"
    } else {
        "\"netem\":false"
    };
    assert!(json.contains(netem_json), "expected {netem_json}: {json}");
}
