//! The `actor` command line: bad input exits 2 with a message; `bench`
//! prints one JSON object.

use std::process::Command;

fn actor(args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(args)
        .output()
        .expect("actor runs");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn without_connect_or_a_subcommand_it_exits_2() {
    let (code, _, err) = actor(&[]);
    assert_eq!(code, Some(2));
    assert!(err.contains("--connect"), "{err}");
}

#[test]
fn a_bad_url_or_envs_exits_2() {
    let (code, _, err) = actor(&["--connect", "not a url"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--connect"), "{err}");
    let (code, _, err) = actor(&["--connect", "http://127.0.0.1:1", "--envs", "0"]);
    assert_eq!(code, Some(2), "{err}");
    let (code, _, err) = actor(&["--connect", "http://x", "--token-file", "/no/such/file"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("/no/such/file"), "{err}");
}

#[test]
fn bench_prints_one_json_object() {
    let (code, out, _) = actor(&["bench", "--envs", "4", "--steps", "100"]);
    assert_eq!(code, Some(0));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["env_steps"], 400);
}

#[test]
fn bench_push_refuses_a_duration_that_is_not_a_positive_finite_number() {
    for seconds in ["inf", "NaN", "0", "-1", "1e9"] {
        let flag = format!("--seconds={seconds}");
        let (code, _, err) = actor(&["bench-push", "--connect", "http://127.0.0.1:1", &flag]);
        assert_eq!(code, Some(2), "--seconds {seconds}: {err}");
        assert!(err.contains("--seconds"), "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// `actor env-pipe` with `input` on stdin: (exit code, stdout bytes, stderr).
fn env_pipe(args: &[&str], input: &[u8]) -> (Option<i32>, Vec<u8>, String) {
    use std::io::Write;
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_actor"))
        .arg("env-pipe")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("actor runs");
    child.stdin.take().unwrap().write_all(input).unwrap();
    let out = child.wait_with_output().unwrap();
    (
        out.status.code(),
        out.stdout,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn env_pipe_steps_frames_until_its_input_ends_and_refuses_a_bad_action_with_2() {
    let actions: Vec<u8> = [3u32, 19, 0, 7]
        .iter()
        .flat_map(|a| a.to_le_bytes())
        .collect();
    let (code, out, err) = env_pipe(&["--envs", "2", "--seed", "5"], &actions);
    assert_eq!(code, Some(0), "{err}");
    let newline = out.iter().position(|&c| c == b'\n').unwrap();
    let header: serde_json::Value = serde_json::from_slice(&out[..newline]).unwrap();
    let d = header["obs_dim"].as_u64().unwrap() as usize;
    assert_eq!(header["num_envs"], 2);
    // The first observations, then two frames of obs, rewards, flags, final obs.
    assert_eq!(
        out.len() - newline - 1,
        4 * 2 * d + 2 * (4 * 2 * d + 4 * 2 + 2 + 4 * 2 * d)
    );

    let bad: Vec<u8> = [3u32, 20].iter().flat_map(|a| a.to_le_bytes()).collect();
    let (code, _, err) = env_pipe(&["--envs", "2"], &bad);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("frame 0") && err.contains("action 20"),
        "{err}"
    );
    let (code, _, err) = env_pipe(&["--envs", "0"], &[]);
    assert_eq!(code, Some(2), "{err}");
}
