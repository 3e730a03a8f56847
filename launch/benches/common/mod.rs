//! What the launcher benchmarks share: where the built `lagnet` is, and
//! the workspace root (for the graph files).

use std::path::PathBuf;

/// The `lagnet` binary next to the bench binary's directory.
pub fn lagnet() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().parent().unwrap().join("lagnet")
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Exit with a hint unless `cargo build --release --workspace` ran.
pub fn require_build() {
    if !lagnet().exists() {
        eprintln!(
            "{} missing: cargo build --release --workspace first",
            lagnet().display()
        );
        std::process::exit(1);
    }
}
