//! ARCHITECTURE.md's invariants that can be checked mechanically, written as
//! absences: what `dialnav-common` does not depend on (with and without its
//! `agent` feature), what it never does (print, read the clock, draw from
//! an unseeded generator), and that every source file opens with a `//!`
//! doc.

use std::path::PathBuf;
use std::process::Command;

use dialnav_tests::{rust_files, workspace_root};

fn root() -> PathBuf {
    workspace_root()
}

/// The crate names in `cargo tree -p dialnav-common` (normal and build
/// dependencies) with `extra` arguments.
fn common_dependencies(extra: &[&str]) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(root())
        .args([
            "tree",
            "--offline",
            "--locked",
            "-p",
            "dialnav-common",
            "-e",
            "normal,build",
            "--prefix",
            "none",
            "--format",
            "{p}",
        ])
        .args(extra)
        .output()
        .expect("cargo runs");
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_owned))
        .collect()
}

fn assert_absent(deps: &[String], banned: &[&str], what: &str) {
    assert!(
        deps.iter().any(|d| d == "dialnav-common"),
        "cargo tree listed nothing: {deps:?}"
    );
    let found: Vec<&String> = deps
        .iter()
        .filter(|d| banned.contains(&d.as_str()))
        .collect();
    assert!(found.is_empty(), "{what} depends on {found:?}");
}

const WIRE_AND_SERVICE: [&str; 7] = [
    "tonic",
    "prost",
    "prometheus",
    "tokio",
    "clap",
    "axum",
    "tracing",
];

#[test]
fn common_has_no_wire_metrics_or_cli_dependency() {
    assert_absent(
        &common_dependencies(&[]),
        &WIRE_AND_SERVICE,
        "dialnav-common (default features)",
    );
}

#[test]
fn the_environment_builds_without_libtorch() {
    let deps = common_dependencies(&["--no-default-features"]);
    let mut banned = vec!["tch", "torch-sys"];
    banned.extend(WIRE_AND_SERVICE);
    assert_absent(&deps, &banned, "dialnav-common --no-default-features");
    // And the default build does link it (the check above can fail).
    assert!(
        common_dependencies(&[]).iter().any(|d| d == "tch"),
        "the agent feature should pull tch"
    );
}

#[test]
fn common_never_prints_reads_the_clock_or_draws_unseeded() {
    let banned = [
        "println!",
        "eprintln!",
        "print!",
        "dbg!",
        "Instant::",
        "SystemTime",
        "rand::rng(",
        "rand::random",
        "thread_rng",
    ];
    let mut hits = Vec::new();
    for file in rust_files(&root().join("common/src")) {
        let text = std::fs::read_to_string(&file).expect("readable");
        for (n, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for b in banned {
                if code.contains(b) {
                    hits.push(format!("{}:{}: {b}", file.display(), n + 1));
                }
            }
        }
    }
    assert!(hits.is_empty(), "{hits:#?}");
}

#[test]
fn every_source_file_opens_with_a_module_doc() {
    let mut missing = Vec::new();
    for krate in ["common", "proto", "actor", "learner", "tests"] {
        for sub in ["src", "tests", "benches"] {
            let dir = root().join(krate).join(sub);
            if !dir.is_dir() {
                continue;
            }
            for file in rust_files(&dir) {
                let text = std::fs::read_to_string(&file).expect("readable");
                if !text.trim_start().starts_with("//!") {
                    missing.push(file.display().to_string());
                }
            }
        }
    }
    assert!(missing.is_empty(), "no //! doc: {missing:#?}");
}

/// Lines of the non-test code (before the first `#[cfg(test)]`) of every
/// library and binary source, with comments cut, that `matches`:
/// `path:line` for each.
fn code_lines_where(matches: impl Fn(&str) -> bool) -> Vec<String> {
    let mut hits = Vec::new();
    for krate in ["common", "proto", "actor", "learner"] {
        for file in rust_files(&root().join(krate).join("src")) {
            let text = std::fs::read_to_string(&file).expect("readable");
            let code = text.split("#[cfg(test)]").next().unwrap_or("");
            for (n, line) in code.lines().enumerate() {
                let line = line.split("//").next().unwrap_or("");
                if matches(line) {
                    let rel = file.strip_prefix(root()).unwrap_or(&file);
                    hits.push(format!("{}:{}", rel.display(), n + 1));
                }
            }
        }
    }
    hits
}

/// `needle` stands only in the `allowed` files (workspace-relative paths).
fn only_in(needle: &str, allowed: &[&str]) {
    let outside: Vec<String> = code_lines_where(|l| l.contains(needle))
        .into_iter()
        .filter(|hit| !allowed.iter().any(|a| hit.starts_with(&format!("{a}:"))))
        .collect();
    assert!(
        outside.is_empty(),
        "`{needle}` outside {allowed:?}: {outside:#?}"
    );
}

#[test]
fn no_function_returns_a_string_as_its_error() {
    let hits = code_lines_where(|l| {
        l.contains("Result<") && (l.contains(", String>") || l.contains(", &'static str>"))
    });
    assert!(hits.is_empty(), "Result<_, String>: {hits:#?}");
}

#[test]
fn only_a_main_chooses_an_exit_code() {
    for needle in ["ExitCode", "process::exit"] {
        only_in(needle, &["learner/src/main.rs", "actor/src/main.rs"]);
    }
}

#[test]
fn one_shutdown_signal_and_one_seeded_global_generator() {
    for needle in ["signal::ctrl_c", "SignalKind::terminate"] {
        only_in(needle, &["proto/src/shutdown.rs"]);
    }
    only_in("manual_seed", &["common/src/agent/policy.rs"]);
}
