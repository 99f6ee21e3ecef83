//! Compiles `dialnav/v1/dialnav.proto` with protox (pure Rust: no system
//! `protoc`) and generates the prost messages and tonic stubs; like
//! `build/rpath.rs`, records libtorch's directory as the rpath of this
//! crate's tests (they link dialnav-common, which links libtorch).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "dialnav/v1/dialnav.proto";
    println!("cargo:rerun-if-changed={proto}");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.to_string_lossy());
    }
    let fds = protox::compile([proto], ["."])?;
    tonic_prost_build::configure()
        .bytes(".dialnav.v1.WeightsChunk.data")
        .compile_fds(fds)?;
    Ok(())
}
