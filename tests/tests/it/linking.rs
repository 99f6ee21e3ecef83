//! How the binaries link libtorch (`readelf -d`): the learner lists
//! `libtorch_cuda.so` as NEEDED whenever its libtorch has one, so CUDA is
//! visible to it at all (with the linker's default `--as-needed` the library
//! is dropped silently; `build/rpath.rs` keeps it), and the actor, which
//! only runs CPU rollouts, does not load the CUDA libraries.
//!
//! Checks the binaries of this test's own profile (`target/<profile>/`),
//! which `scripts/test` builds before the tests; skips, saying why, only
//! where `readelf` is missing or libtorch has no CUDA library.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The dynamic section of `binary`: its NEEDED libraries and its
/// RUNPATH/RPATH directories.
struct Dynamic {
    needed: Vec<String>,
    search: Vec<PathBuf>,
}

/// `readelf -d binary`, or `None` when readelf cannot be run.
fn dynamic(binary: &Path) -> Option<Dynamic> {
    let out = Command::new("readelf")
        .arg("-d")
        .arg(binary)
        .output()
        .ok()?;
    assert!(
        out.status.success(),
        "readelf -d {}: {}",
        binary.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    // Lines look like ` 0x...01 (NEEDED)  Shared library: [libc10.so]`.
    let bracketed = |line: &str| {
        let start = line.find('[')? + 1;
        let end = line.rfind(']')?;
        Some(line[start..end].to_owned())
    };
    let mut d = Dynamic {
        needed: Vec::new(),
        search: Vec::new(),
    };
    for line in text.lines() {
        if line.contains("(NEEDED)") {
            d.needed.extend(bracketed(line));
        } else if line.contains("(RUNPATH)") || line.contains("(RPATH)") {
            let dirs = bracketed(line).unwrap_or_default();
            d.search.extend(dirs.split(':').map(PathBuf::from));
        }
    }
    Some(d)
}

/// `target/<profile>/<name>`: this test runs as `target/<profile>/deps/linking-<hash>`.
fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable's path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("the test runs from target/<profile>/deps");
    profile_dir.join(name)
}

fn has(d: &Dynamic, lib: &str) -> bool {
    d.needed.iter().any(|n| n == lib)
}

#[test]
fn the_learner_links_libtorch_cuda_and_the_actor_stays_on_the_cpu() {
    let learner = binary("learner");
    assert!(
        learner.exists(),
        "{} is missing: build the binaries first (`cargo build -p dialnav-learner -p dialnav-actor --bins`; scripts/test does)",
        learner.display()
    );
    let Some(d) = dynamic(&learner) else {
        println!("skipped: readelf cannot be run (install binutils)");
        return;
    };
    assert!(
        has(&d, "libtorch_cpu.so") && has(&d, "libc10.so"),
        "{} does not link libtorch: NEEDED {:?}",
        learner.display(),
        d.needed
    );
    let Some(libtorch) = d
        .search
        .iter()
        .find(|dir| dir.join("libtorch_cpu.so").exists())
    else {
        panic!(
            "{}: no RUNPATH/RPATH directory holds libtorch_cpu.so ({:?})",
            learner.display(),
            d.search
        );
    };
    if !libtorch.join("libtorch_cuda.so").exists() {
        println!(
            "skipped: {} has no libtorch_cuda.so (a CPU-only libtorch)",
            libtorch.display()
        );
        return;
    }
    assert!(
        has(&d, "libtorch_cuda.so"),
        "{} does not list libtorch_cuda.so as NEEDED, so CUDA is invisible to it (build/rpath.rs should link it with --no-as-needed): NEEDED {:?}",
        learner.display(),
        d.needed
    );

    let actor = binary("actor");
    if actor.exists() {
        let a = dynamic(&actor).expect("readelf ran above");
        assert!(
            has(&a, "libtorch_cpu.so"),
            "{}: NEEDED {:?}",
            actor.display(),
            a.needed
        );
        assert!(
            !has(&a, "libtorch_cuda.so"),
            "{} links libtorch_cuda.so, but actors run on the CPU (build/rpath.rs CUDA_CRATES): NEEDED {:?}",
            actor.display(),
            a.needed
        );
    } else {
        println!("actor not checked: {} is missing", actor.display());
    }
}
