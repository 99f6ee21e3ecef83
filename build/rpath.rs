//! Build script shared by every crate that links libtorch: it records the
//! libtorch directory that torch-sys found (the project venv's torch) as an
//! rpath of the crate's binaries and tests, so they find libtorch without
//! `LD_LIBRARY_PATH`. Needs a direct `torch-sys` dependency for
//! `DEP_TCH_LIBTORCH_LIB`.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.to_string_lossy());
    }
}
