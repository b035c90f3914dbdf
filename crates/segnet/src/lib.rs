//! BatNet semantic segmentation (paper section 4) through ONNX Runtime.
//!
//! The runtime library is loaded at run time (`ort`'s `load-dynamic`): from `ORT_DYLIB_PATH`,
//! else from the project's Python venv, where the PyPI `onnxruntime` wheel puts it. A missing
//! library is an error that says how to get one, never a panic.
//!
//! ```
//! use chiro_segnet::ort_dylib;
//! // Where the library would be looked for (nothing is loaded).
//! let candidates = ort_dylib::candidates(std::path::Path::new("."));
//! assert!(!candidates.is_empty() || std::env::var_os("ORT_DYLIB_PATH").is_none());
//! ```
#![warn(missing_docs)]

pub mod ort_dylib;

/// What can go wrong in segmentation.
#[derive(Debug, thiserror::Error)]
pub enum SegnetError {
    /// `libonnxruntime` was not found or could not be loaded.
    #[error("{0}")]
    Runtime(String),
}
