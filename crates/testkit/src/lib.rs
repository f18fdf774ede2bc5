//! What the workspace's tests share (a dev-dependency only): locating `../shared` and the parity
//! fixtures, and, with the `model` feature, fixture loading, tensor comparisons and tiny model
//! inputs.
//!
//! Tests that need `shared/` call [`shared_dir`]: `$CFI2P_SHARED`, else `shared/` beside the
//! checkout. Under CI (`CI=true`) a missing folder is a failure; elsewhere the test skips with
//! one line on stderr.

use std::path::PathBuf;

mod fixture;
#[cfg(feature = "model")]
pub mod model;

pub use fixture::Fixture;

/// The shared folder: `$CFI2P_SHARED`, else `shared/` beside the checkout.
///
/// Returns `None` (after printing one line) when it is missing, so a test can skip; under CI
/// (`CI=true`) a missing folder is a failure instead, because a skipped suite proves nothing.
pub fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("CFI2P_SHARED") {
        Some(dir) => PathBuf::from(dir),
        None => workspace_root().join("..").join("shared"),
    };
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        !under_ci(),
        "shared folder {} not found (set CFI2P_SHARED); required under CI",
        dir.display()
    );
    eprintln!("skipping: shared folder {} not found (set CFI2P_SHARED)", dir.display());
    None
}

/// A path inside the shared folder, or `None` as for [`shared_dir`].
pub fn shared_path(relative: &str) -> Option<PathBuf> {
    shared_dir().map(|dir| dir.join(relative))
}

/// The parity fixtures: `$CFI2P_PARITY_DIR`, else `<shared>/fixtures/parity`; `None` (after
/// one line on stderr, or a failure under CI as for [`shared_dir`]) when they are missing.
pub fn parity_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("CFI2P_PARITY_DIR") {
        return Some(PathBuf::from(dir));
    }
    let dir = shared_dir()?.join("fixtures").join("parity");
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(!under_ci(), "parity folder {} not found; required under CI", dir.display());
    eprintln!("skipping: parity folder {} not found", dir.display());
    None
}

/// Whether this is a CI run (`CI=true` or `CI=1`), where a missing shared folder fails.
fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
}

/// The workspace root: the nearest folder above this crate whose `Cargo.toml` is a workspace.
pub fn workspace_root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest
        .ancestors()
        .find(|dir| {
            std::fs::read_to_string(dir.join("Cargo.toml"))
                .map(|text| text.contains("[workspace]"))
                .unwrap_or(false)
        })
        .map(PathBuf::from)
        .unwrap_or(manifest)
}
