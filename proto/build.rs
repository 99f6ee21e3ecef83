//! Compiles `dialnav/v1/dialnav.proto` (the learner's service) and
//! `dialnav/v1/policy.proto` (the policy server's) with protox (pure Rust: no system
//! `protoc`) and generates the prost messages and tonic stubs, and
//! `onnx/model.proto` (the part of ONNX's model format `learner export`
//! writes) into prost messages; like
//! `build/rpath.rs`, records libtorch's directory as the rpath of this
//! crate's tests (they link dialnav-common, which links libtorch); and
//! records the git revision the binaries were built from
//! (`DIALNAV_GIT_REVISION`: the variable when set — the Dockerfile passes
//! it, having no `.git` — else `git rev-parse HEAD`, else `unknown`).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "dialnav/v1/dialnav.proto",
        "dialnav/v1/policy.proto",
        "onnx/model.proto",
    ];
    for proto in protos {
        println!("cargo:rerun-if-changed={proto}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.to_string_lossy());
    }
    println!("cargo:rustc-env=DIALNAV_GIT_REVISION={}", git_revision());
    let fds = protox::compile(protos, ["."])?;
    tonic_prost_build::configure()
        .bytes(".dialnav.v1.WeightsChunk.data")
        .compile_fds(fds)?;
    Ok(())
}

/// The revision to report, and cargo told to rerun when it may change.
fn git_revision() -> String {
    println!("cargo:rerun-if-env-changed=DIALNAV_GIT_REVISION");
    if let Ok(rev) = std::env::var("DIALNAV_GIT_REVISION")
        && !rev.trim().is_empty()
    {
        return rev.trim().to_owned();
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        // A commit moves HEAD or the branch it names.
        for path in ["HEAD", "refs/heads", "packed-refs"] {
            let path = std::path::Path::new(&dir).join(path);
            if path.exists() {
                println!("cargo:rerun-if-changed={}", path.display());
            }
        }
    }
    git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into())
}
