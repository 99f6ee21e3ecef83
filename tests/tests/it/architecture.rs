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
    only_in("ExitCode", &["learner/src/main.rs", "actor/src/main.rs"]);
    // And `learner local`'s second stop signal, which cannot wait for the
    // update in progress to return.
    only_in(
        "process::exit",
        &[
            "learner/src/main.rs",
            "actor/src/main.rs",
            "learner/src/cli/local.rs",
        ],
    );
}

#[test]
fn one_shutdown_signal_and_one_seeded_global_generator() {
    for needle in ["signal::ctrl_c", "SignalKind::terminate"] {
        only_in(needle, &["proto/src/shutdown.rs"]);
    }
    only_in("manual_seed", &["common/src/agent/policy.rs"]);
}

/// The layers of `learner/src`, lowest first, as ARCHITECTURE.md's
/// "Layers of the learner" lists them: each numbered line names its
/// top-level modules in backticks.
fn learner_layers() -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let section = text
        .split("## Layers of the learner")
        .nth(1)
        .expect("ARCHITECTURE.md has a \"Layers of the learner\" section");
    let section = section.split("\n## ").next().unwrap_or(section);
    let mut layers = Vec::new();
    for line in section.lines() {
        let line = line.trim();
        let Some((number, rest)) = line.split_once(". ") else {
            continue;
        };
        if number.is_empty() || !number.chars().all(|c| c.is_ascii_digit()) {
            continue;
        }
        let names: Vec<String> = rest
            .split('`')
            .skip(1)
            .step_by(2)
            .map(str::to_owned)
            .collect();
        assert!(!names.is_empty(), "layer line without modules: {line}");
        layers.push(names);
    }
    assert!(layers.len() >= 3, "too few layers read: {layers:?}");
    layers
}

/// A module of `learner/src` by path (`["serve", "hub"]`; `mod.rs` is its
/// directory's module).
type ModPath = Vec<String>;

/// Every module of `learner/src` but the crate root and the binary, with
/// its source file.
fn learner_modules() -> Vec<(ModPath, PathBuf)> {
    let src = root().join("learner/src");
    let mut out = Vec::new();
    for file in rust_files(&src) {
        let rel = file.strip_prefix(&src).expect("under src");
        let mut parts: Vec<String> = rel
            .with_extension("")
            .iter()
            .map(|p| p.to_string_lossy().into_owned())
            .collect();
        if parts.last().is_some_and(|p| p == "mod") {
            parts.pop();
        }
        if parts == ["lib"] || parts == ["main"] {
            continue;
        }
        out.push((parts, file));
    }
    out
}

/// `text` without comments (line, block and doc comments) and string
/// literals' contents, so paths in prose or messages are not read as
/// imports.
fn code_only(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let b = text.as_bytes();
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            i += 2;
            while i < b.len() && !b[i..].starts_with(b"*/") {
                i += 1;
            }
            i += 2;
        } else if b[i] == b'"' {
            out.push('"');
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    i += 1;
                }
                i += 1;
            }
            out.push('"');
            i += 1;
        } else if b[i] == b'\'' && i + 2 < b.len() && (b[i + 2] == b'\'' || b[i + 1] == b'\\') {
            // A char literal ('"', '\n'); lifetimes ('a) pass through.
            out.push_str("' '");
            i += if b[i + 1] == b'\\' { 4 } else { 3 };
        } else {
            out.push(b[i] as char);
            i += 1;
        }
    }
    out
}

/// The paths `text` names after `prefix` (`crate::`, `super::`), each as
/// its segments, with `{a, b::c}` groups expanded one level.
fn paths_after(text: &str, prefix: &str) -> Vec<Vec<String>> {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find(prefix) {
        let before = rest[..at].chars().next_back();
        let tail = &rest[at + prefix.len()..];
        rest = tail;
        if before.is_some_and(|c| ident(c) || c == ':') {
            continue;
        }
        let mut segments = Vec::new();
        let mut t = tail;
        loop {
            let end = t.find(|c: char| !ident(c)).unwrap_or(t.len());
            if end == 0 {
                break;
            }
            segments.push(t[..end].to_owned());
            t = &t[end..];
            if let Some(next) = t.strip_prefix("::") {
                t = next;
            } else {
                break;
            }
        }
        if t.starts_with('{') {
            let group = &t[1..t.find('}').unwrap_or(t.len())];
            for item in group.split(',') {
                let mut path = segments.clone();
                path.extend(
                    item.trim()
                        .split("::")
                        .map(|s| s.trim().to_owned())
                        .filter(|s| !s.is_empty() && s != "{"),
                );
                out.push(path);
            }
        } else {
            out.push(segments);
        }
    }
    out
}

/// Each module's imports of other modules of the crate (`crate::…`,
/// `super::…` and a `mod.rs`'s own children by name), resolved to the
/// longest module path they name.
fn learner_imports() -> Vec<(ModPath, Vec<ModPath>)> {
    let modules = learner_modules();
    let known: std::collections::BTreeSet<ModPath> =
        modules.iter().map(|(m, _)| m.clone()).collect();
    let resolve = |path: &[String]| -> Option<ModPath> {
        (1..=path.len())
            .rev()
            .map(|n| path[..n].to_vec())
            .find(|p| known.contains(p))
    };
    let mut out = Vec::new();
    for (module, file) in &modules {
        let text = std::fs::read_to_string(file).expect("readable");
        // A file's unit tests (`#[cfg(test)] mod tests`, last) may import
        // what they test with; the layers hold for the code itself.
        let code = code_only(text.split("#[cfg(test)]\nmod tests").next().unwrap_or(""));
        let is_dir_module = file.ends_with("mod.rs");
        let mut deps = std::collections::BTreeSet::new();
        for path in paths_after(&code, "crate::") {
            deps.extend(resolve(&path));
        }
        for path in paths_after(&code, "super::") {
            // `super::super::x` climbs twice; a file's `super` is its
            // directory's module, a `mod.rs`'s the one above it.
            let ups = 1 + path.iter().take_while(|s| *s == "super").count();
            let own = if is_dir_module {
                module.len()
            } else {
                module.len() - 1
            };
            let mut base: Vec<String> = module[..own.saturating_sub(ups - 1)].to_vec();
            base.extend(path.into_iter().skip(ups - 1));
            deps.extend(resolve(&base));
        }
        if is_dir_module {
            for line in code.lines() {
                let line = line.trim();
                let Some(name) = line
                    .trim_start_matches("pub ")
                    .trim_start_matches("pub(crate) ")
                    .strip_prefix("mod ")
                    .and_then(|r| r.strip_suffix(';'))
                else {
                    continue;
                };
                let used = code.contains(&format!(" {name}::"))
                    || code.contains(&format!("({name}::"))
                    || code.contains(&format!("use {name}"));
                if used {
                    let mut child = module.clone();
                    child.push(name.to_owned());
                    deps.extend(resolve(&child));
                }
            }
        }
        deps.remove(module);
        out.push((module.clone(), deps.into_iter().collect()));
    }
    out
}

#[test]
fn the_learner_imports_only_from_layers_below_and_has_no_circle() {
    let layers = learner_layers();
    let layer_of = |top: &str| layers.iter().position(|l| l.iter().any(|m| m == top));
    let imports = learner_imports();
    let mut problems = Vec::new();
    for (module, _) in &imports {
        if layer_of(&module[0]).is_none() {
            problems.push(format!(
                "{} is in no layer of ARCHITECTURE.md",
                module.join("::")
            ));
        }
    }
    for layer in &layers {
        for name in layer {
            if !imports.iter().any(|(m, _)| &m[0] == name) {
                problems.push(format!(
                    "ARCHITECTURE.md names {name}, which learner/src lacks"
                ));
            }
        }
    }
    for (module, deps) in &imports {
        let Some(own) = layer_of(&module[0]) else {
            continue;
        };
        for dep in deps {
            if layer_of(&dep[0]).is_some_and(|l| l > own) {
                problems.push(format!(
                    "{} (layer {}) imports {} (layer {})",
                    module.join("::"),
                    own + 1,
                    dep.join("::"),
                    layer_of(&dep[0]).unwrap() + 1
                ));
            }
        }
    }
    // Circles between modules, whatever their layers: Tarjan's strongly
    // connected components of more than one module.
    let index: std::collections::BTreeMap<&ModPath, usize> = imports
        .iter()
        .enumerate()
        .map(|(i, (m, _))| (m, i))
        .collect();
    let edges: Vec<Vec<usize>> = imports
        .iter()
        .map(|(_, deps)| deps.iter().filter_map(|d| index.get(d).copied()).collect())
        .collect();
    for component in strongly_connected(&edges) {
        if component.len() > 1 {
            let names: Vec<String> = component.iter().map(|&i| imports[i].0.join("::")).collect();
            problems.push(format!("import circle: {}", names.join(" ↔ ")));
        }
    }
    assert!(problems.is_empty(), "{problems:#?}");
}

/// Tarjan's algorithm, iteratively: the strongly connected components.
fn strongly_connected(edges: &[Vec<usize>]) -> Vec<Vec<usize>> {
    let n = edges.len();
    let (mut index, mut low) = (vec![usize::MAX; n], vec![0; n]);
    let (mut on_stack, mut stack, mut out) = (vec![false; n], Vec::new(), Vec::new());
    let mut next = 0;
    for root in 0..n {
        if index[root] != usize::MAX {
            continue;
        }
        let mut work = vec![(root, 0usize)];
        while let Some(&mut (v, ref mut child)) = work.last_mut() {
            if *child == 0 {
                index[v] = next;
                low[v] = next;
                next += 1;
                stack.push(v);
                on_stack[v] = true;
            }
            if let Some(&w) = edges[v].get(*child) {
                *child += 1;
                if index[w] == usize::MAX {
                    work.push((w, 0));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            work.pop();
            if let Some(&(parent, _)) = work.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                let mut component = Vec::new();
                while let Some(w) = stack.pop() {
                    on_stack[w] = false;
                    component.push(w);
                    if w == v {
                        break;
                    }
                }
                out.push(component);
            }
        }
    }
    out
}

#[test]
fn the_layer_check_sees_imports_and_circles() {
    // The checker's own pieces on made-up code: it must see what it claims
    // to, or the test above could pass on anything.
    let code = code_only(
        "use crate::run::{engine::Engine, error::LearnerError};\n// crate::cli::x\nlet s = \"crate::serve\";\nuse super::hub::Hub;",
    );
    let crate_paths = paths_after(&code, "crate::");
    assert_eq!(
        crate_paths,
        [
            vec!["run".to_owned(), "engine".into(), "Engine".into()],
            vec!["run".to_owned(), "error".into(), "LearnerError".into()],
        ]
    );
    assert_eq!(
        paths_after(&code, "super::"),
        [vec!["hub".to_owned(), "Hub".into()]]
    );
    let circle = strongly_connected(&[vec![1], vec![2], vec![0], vec![0]]);
    assert!(circle.iter().any(|c| c.len() == 3), "{circle:?}");
    assert!(
        strongly_connected(&[vec![1], vec![], vec![0]])
            .iter()
            .all(|c| c.len() == 1)
    );
}

#[test]
fn below_the_command_line_nothing_knows_clap_or_names_a_flag() {
    // The command line (learner/src/cli/) maps flags to domain types and
    // errors to flags; the layers below never see either.
    let mut hits = Vec::new();
    for (module, file) in learner_modules() {
        if module[0] == "cli" {
            continue;
        }
        let code = code_only(&std::fs::read_to_string(&file).expect("readable"));
        for (needle, what) in [
            ("clap::", "clap"),
            ("use clap", "clap"),
            ("LearnerError::Option {", "an option error"),
        ] {
            // `LearnerError::Option { .. }` in a match names no flag.
            let found = code
                .match_indices(needle)
                .any(|(at, _)| !code[at + needle.len()..].trim_start().starts_with(".."));
            if found {
                hits.push(format!("{}: {what}", module.join("::")));
            }
        }
    }
    assert!(hits.is_empty(), "{hits:#?}");
}
