//! What both binaries were built from: the workspace's version and the git
//! revision (`proto/build.rs`), for `--version` and `dialnav_build_info`.

/// The workspace's version.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The git commit the binaries were built from (`unknown` outside a
/// checkout when the build was not told).
pub const REVISION: &str = env!("DIALNAV_GIT_REVISION");

/// `--version`'s text: the version and the revision.
pub const LONG_VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (revision ",
    env!("DIALNAV_GIT_REVISION"),
    ")"
);
