//! Finding `libonnxruntime` for `ort`'s `load-dynamic` mode.

use std::path::{Path, PathBuf};

/// The environment variable that names the library file.
pub const ENV_VAR: &str = "ORT_DYLIB_PATH";

/// How to get the library, for error messages.
pub const HOW_TO_GET: &str = "run `make setup` (creates .venv/ with the PyPI onnxruntime wheel), \
     or set ORT_DYLIB_PATH to a libonnxruntime.so.1.x (on Jetson: the one from JetPack's onnxruntime-gpu)";

/// Candidate library paths in search order: `ORT_DYLIB_PATH` when set, then every
/// `libonnxruntime.so.1.*` in `project_root/.venv/lib/python3*/site-packages/onnxruntime/capi/`
/// (newest name first).
pub fn candidates(project_root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os(ENV_VAR).filter(|p| !p.is_empty()) {
        out.push(PathBuf::from(p));
    }
    let lib = project_root.join(".venv").join("lib");
    let Ok(pythons) = std::fs::read_dir(&lib) else { return out };
    let mut found = Vec::new();
    for py in pythons.flatten() {
        let capi = py.path().join("site-packages").join("onnxruntime").join("capi");
        let Ok(files) = std::fs::read_dir(&capi) else { continue };
        for f in files.flatten() {
            let name = f.file_name();
            if name.to_string_lossy().starts_with("libonnxruntime.so.1") {
                found.push(f.path());
            }
        }
    }
    found.sort();
    found.reverse();
    out.extend(found);
    out
}

/// `ORT_DYLIB_PATH` when set (an error if that file is missing), else the first venv
/// candidate that exists, or an error that lists where it looked and how to get it.
pub fn locate(project_root: &Path) -> Result<PathBuf, crate::SegnetError> {
    if let Some(explicit) = explicit_library()? {
        return Ok(explicit);
    }
    let c = candidates(project_root);
    if let Some(p) = c.iter().find(|p| p.is_file()) {
        return Ok(p.clone());
    }
    let looked: Vec<String> = c.iter().map(|p| p.display().to_string()).collect();
    Err(crate::SegnetError::Runtime(format!(
        "libonnxruntime not found (looked in: {}; and {}/.venv/lib/python3*/site-packages/onnxruntime/capi/): {HOW_TO_GET}",
        if looked.is_empty() { "-".to_owned() } else { looked.join(", ") },
        project_root.display()
    )))
}

/// `ORT_DYLIB_PATH` when set: the library the user asked for, or an error when that file does
/// not exist (another library found elsewhere is not silently used instead).
fn explicit_library() -> Result<Option<PathBuf>, crate::SegnetError> {
    let Some(p) = std::env::var_os(ENV_VAR).filter(|p| !p.is_empty()) else { return Ok(None) };
    let p = PathBuf::from(p);
    if p.is_file() {
        Ok(Some(p))
    } else {
        Err(crate::SegnetError::Runtime(format!(
            "{ENV_VAR} is set to {}, which is not a file: point it at a libonnxruntime.so.1.x or unset it \
             to use the project venv ({HOW_TO_GET})",
            p.display()
        )))
    }
}

/// Directories that may hold the project's `.venv/`: the current directory and its
/// ancestors, then the running executable's ancestors (`target/debug/chiro` sits two levels
/// under the project root), without repeats.
pub fn search_roots() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    let mut push_ancestors = |start: &Path| {
        for dir in start.ancestors() {
            if !roots.iter().any(|r| r == dir) {
                roots.push(dir.to_owned());
            }
        }
    };
    if let Ok(cwd) = std::env::current_dir() {
        push_ancestors(&cwd);
    }
    if let Some(dir) = std::env::current_exe().ok().as_deref().and_then(Path::parent) {
        push_ancestors(dir);
    }
    roots
}

/// [`locate`] over every [`search_roots`] directory: the first library found, or an error that
/// lists where it looked and how to get one.
pub fn locate_from_search_roots() -> Result<PathBuf, crate::SegnetError> {
    if let Some(explicit) = explicit_library()? {
        return Ok(explicit);
    }
    let roots = search_roots();
    for root in &roots {
        if let Ok(p) = locate(root) {
            return Ok(p);
        }
    }
    let env = std::env::var_os(ENV_VAR).map(|p| PathBuf::from(p).display().to_string());
    let looked: Vec<String> = roots.iter().map(|r| r.join(".venv").display().to_string()).collect();
    Err(crate::SegnetError::Runtime(format!(
        "libonnxruntime not found ({ENV_VAR}: {}; no onnxruntime wheel in any of: {}): {HOW_TO_GET}",
        env.as_deref().unwrap_or("unset"),
        looked.join(", ")
    )))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_wheel_layout_and_reports_absence() {
        let dir = std::env::temp_dir().join(format!("chiro-ortdylib-{}", std::process::id()));
        let capi = dir.join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        // Absent: the error names the place and the remedy.
        if std::env::var_os(ENV_VAR).is_none() {
            let e = locate(&dir).unwrap_err().to_string();
            assert!(e.contains("make setup") && e.contains(&dir.display().to_string()), "{e}");
        }
        std::fs::write(capi.join("libonnxruntime.so.1.20.1"), b"").unwrap();
        let c = candidates(&dir);
        assert!(c.iter().any(|p| p.ends_with("libonnxruntime.so.1.20.1")));
        if std::env::var_os(ENV_VAR).is_none() {
            assert!(locate(&dir).unwrap().ends_with("libonnxruntime.so.1.20.1"));
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
