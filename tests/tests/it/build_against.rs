//! `scripts/build-against`'s own logic (`scripts/build_against.py`): the tch
//! release for a PyTorch version, and the workspace manifest re-pinned to it
//! with nothing else changed; versions and manifests it cannot serve are
//! refused with exit 2. (The build itself downloads another torch and is
//! not run in CI: docs/performance.md.)

use std::io::Write;
use std::process::{Command, Output, Stdio};

use dialnav_tests::workspace_root;

fn run(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new("python3")
        .arg(workspace_root().join("scripts/build_against.py"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

#[test]
fn each_torch_gets_the_tch_made_for_it_and_others_are_refused() {
    for (torch, tch) in [
        ("2.11.0", "0.24.0"),
        ("2.11.0+cu130", "0.24.0"),
        ("2.15.0", "0.27.0"),
    ] {
        let o = run(&["tch", torch], "");
        assert!(o.status.success(), "{torch}");
        assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), tch, "{torch}");
    }
    let o = run(&["tch", "2.12.0"], "");
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("2.12.0") && err.contains("2.11.0 (tch 0.24.0)"),
        "{err}"
    );
}

#[test]
fn the_manifest_changes_in_the_two_pins_only() {
    let manifest = std::fs::read_to_string(workspace_root().join("Cargo.toml")).unwrap();
    let o = run(&["manifest", "2.11.0"], &manifest);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8(o.stdout).unwrap();
    let changed: Vec<(&str, &str)> = manifest
        .lines()
        .zip(out.lines())
        .filter(|(a, b)| a != b)
        .collect();
    assert_eq!(manifest.lines().count(), out.lines().count());
    assert_eq!(
        changed.iter().map(|(_, b)| *b).collect::<Vec<_>>(),
        ["tch = \"=0.24.0\"", "torch-sys = \"=0.24.0\""],
        "{changed:?}"
    );
    let o = run(&["manifest", "2.11.0"], "[workspace]\n");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected 2"));
}
