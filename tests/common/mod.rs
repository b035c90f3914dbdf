//! Helpers shared by the integration tests that drive the `chiro` binary on the shared data.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The repository root (the root package's manifest directory).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The 7-Scenes RGB-D folder under `CHIRO_DATA_DIR` (default `<repo>/../shared/data`), if it is there.
pub fn scenes() -> Option<PathBuf> {
    let d = std::env::var_os("CHIRO_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| repo().join("../shared/data"));
    let d = d.join("rgbd-7scenes");
    d.join("camera-intrinsics.txt").is_file().then_some(d)
}

/// A path as `&str` (test paths are UTF-8).
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs `chiro ARGS` from the repository root; panics with its output unless it succeeds.
pub fn ok(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .current_dir(repo())
        .args(args)
        .output()
        .expect("the chiro binary runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "chiro {args:?} failed:\n{text}");
    text
}
