//! Build script shared by every crate that links libtorch: it records the
//! libtorch directory that torch-sys found (the project venv's torch) as an
//! rpath of the crate's binaries and tests, so they find libtorch without
//! `LD_LIBRARY_PATH`. Needs a direct `torch-sys` dependency for
//! `DEP_TCH_LIBTORCH_LIB`.
//!
//! The crates in [`CUDA_CRATES`] (the learner, whose update may run on a
//! GPU) also link `libtorch_cuda.so` when that directory has it (PyPI's
//! Linux wheel does; a CPU-only libtorch does not, and then nothing
//! changes). torch-sys asks for `-ltorch_cuda`, but rustc links with
//! `--as-needed` and nothing references a symbol of that library, so the
//! linker drops it and CUDA stays invisible (`Cuda::is_available()` false;
//! tch issues #907 and #980). Linking it between `--no-as-needed` and
//! `--as-needed` keeps it NEEDED. Everything else (the actor, the
//! environment's tests) stays CPU-only and does not load the CUDA libraries.

/// The packages whose binaries, tests and benches link libtorch_cuda.
const CUDA_CRATES: &[&str] = &["dialnav-learner"];

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    let lib = std::path::PathBuf::from(lib);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    let package = std::env::var("CARGO_PKG_NAME").unwrap_or_default();
    let linux = std::env::var("CARGO_CFG_TARGET_OS").is_ok_and(|os| os == "linux");
    if linux && CUDA_CRATES.contains(&package.as_str()) {
        // Rerun when the directory's files change (a CPU-only torch
        // installed in place of the CUDA one, or the reverse).
        println!("cargo:rerun-if-changed={}", lib.display());
        if lib.join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
            println!("cargo:rustc-link-arg=-L{}", lib.display());
            println!("cargo:rustc-link-arg=-ltorch_cuda");
            println!("cargo:rustc-link-arg=-Wl,--as-needed");
        }
    }
}
