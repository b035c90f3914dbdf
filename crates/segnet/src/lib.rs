//! BatNet semantic segmentation (paper section 4) through ONNX Runtime.
//!
//! A [`Segmenter`] loads a BatNet ONNX model and its label map (`MODEL.labels.json` beside
//! it), checks the model's input and output shapes against the map, and turns an RGB image
//! into per-pixel class ids and class probabilities (planar `C×H×W`, the form the TSDF
//! fuses), at the model's resolution or at the camera's. Models with fp16 or int8 weights
//! (`python -m batnet.export --weights fp16|int8`) run in float32; int8 weights are
//! dequantized once at load.
//!
//! The ONNX Runtime library is loaded at run time (`ort`'s `load-dynamic`): from
//! `ORT_DYLIB_PATH`, else from a project Python venv (`.venv/`), where the PyPI
//! `onnxruntime` wheel puts it. A missing or unloadable library is an error that says how to
//! get one, never a panic.
//!
//! ```no_run
//! use std::path::Path;
//! use chiro_segnet::{Segmenter, SegnetConfig};
//! use chiro_types::image::{ImageView, Rgb8};
//!
//! # fn main() -> Result<(), chiro_segnet::SegnetError> {
//! let mut seg = Segmenter::load(Path::new("models/batnet-tiny-camvid.onnx"), &SegnetConfig::default())?;
//! let (w, h) = (640, 480);
//! let rgb = vec![128u8; w * h * 3];
//! let image = ImageView::<Rgb8>::tight(w as u32, h as u32, &rgb)?;
//! let out = seg.segment_at_image_size(&image)?;
//! assert_eq!(out.labels().len(), w * h);
//! assert_eq!(out.probabilities()?.classes(), seg.labels().len());
//! # Ok(())
//! # }
//! ```
#![warn(missing_docs)]

pub mod ort_dylib;
pub mod preprocess;
mod segmenter;

use std::path::PathBuf;

pub use segmenter::{Provider, Segmentation, Segmenter, SegnetConfig, labels_path_for};

/// What can go wrong in segmentation.
#[derive(Debug, thiserror::Error)]
pub enum SegnetError {
    /// `libonnxruntime` was not found or could not be loaded.
    #[error("{0}")]
    Runtime(String),
    /// The ONNX Runtime environment could not be created.
    #[error("cannot create the ONNX Runtime environment: {0}")]
    Environment(#[source] ort::Error),
    /// The model file could not be loaded into a session.
    #[error("cannot load model {path}: {source}")]
    Model {
        /// The model file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: ort::Error,
    },
    /// The label map beside the model could not be read.
    #[error("label map for model {model}: {source}")]
    Labels {
        /// The model file.
        model: PathBuf,
        /// The cause.
        #[source]
        source: chiro_types::labels::LabelMapError,
    },
    /// The model's inputs or outputs are not what a BatNet segmentation model has.
    #[error("model {path}: {what}")]
    Interface {
        /// The model file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// The model's class count differs from its label map's.
    #[error("model {path} outputs {model_classes} classes but its label map {labels} has {label_classes}")]
    ClassCount {
        /// The model file.
        path: PathBuf,
        /// Classes the model outputs.
        model_classes: usize,
        /// The label-map file.
        labels: PathBuf,
        /// Classes the label map has.
        label_classes: usize,
    },
    /// The configuration is invalid.
    #[error("segnet config: {0}")]
    Config(String),
    /// An execution provider was asked for that this build does not have.
    #[error("execution provider {0} was not compiled in: rebuild with `--features {1}`")]
    ProviderNotBuilt(&'static str, &'static str),
    /// ONNX Runtime failed while running the model.
    #[error("running model {path}: {source}")]
    Run {
        /// The model file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: ort::Error,
    },
    /// The model produced an output of an unexpected shape at run time.
    #[error("model {path} returned output of shape {found:?}, expected {expected:?}")]
    OutputShape {
        /// The model file.
        path: PathBuf,
        /// Shape found.
        found: Vec<i64>,
        /// Shape expected.
        expected: Vec<i64>,
    },
    /// An image buffer is not a valid image.
    #[error(transparent)]
    Image(#[from] chiro_types::image::ImageError),
}
