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
