//! The model session, its checks against the label map, and one frame's run.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use chiro_types::image::{ImageView, Label, ProbabilityView, Rgb8};
use chiro_types::labels::LabelMap;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};

use crate::SegnetError;
use crate::ort_dylib;
use crate::preprocess::{Scratch, argmax_planar, resize_planar, rgb_to_planar};

/// Where a model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Provider {
    /// ONNX Runtime's CPU kernels.
    #[default]
    Cpu,
    /// CUDA on this GPU (needs the `cuda` feature and a GPU build of libonnxruntime).
    Cuda {
        /// CUDA device index.
        device_id: i32,
    },
    /// TensorRT on this GPU (needs the `tensorrt` feature), falling back to CUDA, then CPU.
    TensorRt {
        /// CUDA device index.
        device_id: i32,
    },
}

/// How a [`Segmenter`] runs its model.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SegnetConfig {
    /// ONNX Runtime intra-op threads; 0 lets ONNX Runtime choose (one per physical core).
    pub intra_threads: usize,
    /// Execution provider. Default: CPU.
    pub provider: Provider,
    /// The libonnxruntime file to load; `None` searches `ORT_DYLIB_PATH`, then the
    /// project's `.venv/` (see [`ort_dylib`]).
    pub ort_library: Option<PathBuf>,
    /// The label-map file; `None` means `MODEL.labels.json` beside the model.
    pub labels: Option<PathBuf>,
}

/// Upper bound on threads: beyond this a value is a typo, not a machine.
const MAX_THREADS: usize = 1024;

impl SegnetConfig {
    /// Checks the values (positive range checks).
    pub fn validate(&self) -> Result<(), SegnetError> {
        if self.intra_threads > MAX_THREADS {
            return Err(SegnetError::Config(format!("intra_threads {} is above {MAX_THREADS}", self.intra_threads)));
        }
        Ok(())
    }
}

/// `dir/NAME.labels.json` for `dir/NAME.onnx`.
pub fn labels_path_for(model: &Path) -> PathBuf {
    model.with_extension("labels.json")
}

/// The process-wide ONNX Runtime environment. ONNX Runtime allows one per process; a failed
/// attempt (library missing, say) is not cached, so a later call with a library may succeed.
fn environment(config: &SegnetConfig) -> Result<&'static ort::environment::Environment, SegnetError> {
    static ENV: OnceLock<ort::environment::Environment> = OnceLock::new();
    static INIT: Mutex<()> = Mutex::new(());
    if let Some(env) = ENV.get() {
        return Ok(env);
    }
    let _guard =
        INIT.lock().map_err(|_| SegnetError::Runtime("ONNX Runtime initialisation panicked earlier".into()))?;
    if let Some(env) = ENV.get() {
        return Ok(env);
    }
    let path = match &config.ort_library {
        Some(p) => p.clone(),
        None => ort_dylib::locate_from_search_roots()?,
    };
    let builder = ort::init_from(&path).map_err(|e| {
        SegnetError::Runtime(format!(
            "cannot load ONNX Runtime from {}: {e}; {}",
            path.display(),
            ort_dylib::HOW_TO_GET
        ))
    })?;
    let env = builder.with_name("chiro-segnet").build().map_err(SegnetError::Environment)?;
    tracing::info!(library = %path.display(), "ONNX Runtime loaded");
    Ok(ENV.get_or_init(|| env))
}

/// One image's segmentation: class ids and planar class probabilities of the same size.
#[derive(Debug, Clone, Default)]
pub struct Segmentation {
    width: u32,
    height: u32,
    classes: usize,
    labels: Vec<u8>,
    probs: Vec<f32>,
}

impl Segmentation {
    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// Class ids, row-major, one byte per pixel.
    pub fn labels(&self) -> &[u8] {
        &self.labels
    }
    /// The class ids as an image view.
    pub fn label_view(&self) -> Result<ImageView<'_, Label>, SegnetError> {
        Ok(ImageView::tight(self.width, self.height, &self.labels)?)
    }
    /// Softmax probabilities, planar `classes×height×width`.
    pub fn probabilities(&self) -> Result<ProbabilityView<'_>, SegnetError> {
        Ok(ProbabilityView::new(self.classes, self.width, self.height, &self.probs)?)
    }
    /// The planar probability buffer.
    pub fn probability_data(&self) -> &[f32] {
        &self.probs
    }
}

/// A loaded BatNet model and its label map.
#[derive(Debug)]
pub struct Segmenter {
    session: Session,
    model_path: PathBuf,
    labels: LabelMap,
    input_name: String,
    output_name: String,
    /// Fixed input size, or `None` where the model takes any size.
    input_size: Option<(usize, usize)>,
    input: Vec<f32>,
    scratch: Scratch,
}

/// ONNX Runtime session option (`kOrtSessionOptionsDisableQuantQDQ`): no QDQ fusions, so
/// DequantizeLinear nodes of constant weights are constant-folded at load.
const DISABLE_QDQ_KEY: &str = "session.disable_quant_qdq";

/// Reads a static dimension: `Some(n)` for `n > 0`, `None` for a dynamic one.
fn fixed(dim: i64) -> Option<usize> {
    usize::try_from(dim).ok().filter(|&d| d > 0)
}

impl Segmenter {
    /// Loads `model` and its label map, and checks that they fit: one float input
    /// `[batch, 3, H, W]`, one float output `[batch, classes, H, W]` with `classes` the label
    /// map's class count and the same spatial size as the input.
    pub fn load(model: &Path, config: &SegnetConfig) -> Result<Self, SegnetError> {
        config.validate()?;
        let labels_path = config.labels.clone().unwrap_or_else(|| labels_path_for(model));
        let labels =
            LabelMap::load(&labels_path).map_err(|source| SegnetError::Labels { model: model.to_owned(), source })?;
        if !model.is_file() {
            return Err(SegnetError::Interface { path: model.to_owned(), what: "no such model file".into() });
        }
        let env = environment(config)?;
        let model_err = |source: ort::Error| SegnetError::Model { path: model.to_owned(), source };
        let mut builder = Session::builder(env).map_err(model_err)?;
        // Models with int8 weights (`batnet.export --weights int8`) dequantize them with
        // DequantizeLinear nodes on constants; ONNX Runtime keeps such nodes by default (for
        // its QDQ fusions, which need quantized activations, which chiro's models do not have),
        // so each run would dequantize again and convolutions could not pre-pack their weights
        // (about 30 % slower on CPU). This folds them at load; other models are unaffected.
        builder = builder.with_config_entry(DISABLE_QDQ_KEY, "1").map_err(|e| model_err(e.into()))?;
        if config.intra_threads > 0 {
            builder = builder.with_intra_threads(config.intra_threads).map_err(|e| model_err(e.into()))?;
        }
        builder = with_provider(builder, config.provider).map_err(|e| match e {
            ProviderError::NotBuilt(name, feature) => SegnetError::ProviderNotBuilt(name, feature),
            ProviderError::Ort(source) => model_err(source),
        })?;
        let session = builder.commit_from_file(model).map_err(model_err)?;

        let interface = |what: String| SegnetError::Interface { path: model.to_owned(), what };
        let [input] = session.inputs() else {
            return Err(interface(format!(
                "has {} inputs; a segmentation model has one image input",
                session.inputs().len()
            )));
        };
        let [output] = session.outputs() else {
            return Err(interface(format!(
                "has {} outputs; a segmentation model has one probability output",
                session.outputs().len()
            )));
        };
        let (in_ty, in_shape) =
            tensor_info(input.dtype()).ok_or_else(|| interface(format!("input `{}` is not a tensor", input.name())))?;
        let (out_ty, out_shape) = tensor_info(output.dtype())
            .ok_or_else(|| interface(format!("output `{}` is not a tensor", output.name())))?;
        if in_ty != TensorElementType::Float32 || out_ty != TensorElementType::Float32 {
            return Err(interface(format!("input and output must be float32, found {in_ty:?} and {out_ty:?}")));
        }
        let [_, in_c, in_h, in_w] = in_shape[..] else {
            return Err(interface(format!(
                "input `{}` has rank {} (shape {in_shape:?}); expected [batch, 3, height, width]",
                input.name(),
                in_shape.len()
            )));
        };
        if in_c != 3 {
            return Err(interface(format!(
                "input `{}` has {in_c} channels (shape {in_shape:?}); expected 3 (RGB)",
                input.name()
            )));
        }
        let [_, out_c, out_h, out_w] = out_shape[..] else {
            return Err(interface(format!(
                "output `{}` has rank {} (shape {out_shape:?}); expected [batch, classes, height, width]",
                output.name(),
                out_shape.len()
            )));
        };
        if let Some(model_classes) = fixed(out_c)
            && model_classes != labels.len()
        {
            return Err(SegnetError::ClassCount {
                path: model.to_owned(),
                model_classes,
                labels: labels_path,
                label_classes: labels.len(),
            });
        }
        let input_size = match (fixed(in_h), fixed(in_w)) {
            (Some(h), Some(w)) => {
                let out_ok = [(out_h, h), (out_w, w)].iter().all(|&(o, i)| fixed(o).is_none_or(|o| o == i));
                if !out_ok {
                    return Err(interface(format!(
                        "output {out_shape:?} is not at the input's size {in_shape:?}: the model must upsample its output"
                    )));
                }
                Some((w, h))
            }
            (None, None) => None,
            _ => return Err(interface(format!("input {in_shape:?} fixes one spatial dimension and not the other"))),
        };
        Ok(Segmenter {
            input_name: input.name().to_owned(),
            output_name: output.name().to_owned(),
            session,
            model_path: model.to_owned(),
            labels,
            input_size,
            input: Vec::new(),
            scratch: Scratch::default(),
        })
    }

    /// The label map.
    pub fn labels(&self) -> &LabelMap {
        &self.labels
    }

    /// The model's fixed input size `(width, height)`, or `None` where it takes any size.
    pub fn input_size(&self) -> Option<(usize, usize)> {
        self.input_size
    }

    /// The model file.
    pub fn model_path(&self) -> &Path {
        &self.model_path
    }

    /// Segments `image` at the model's input size (the image is resized to it; a model with
    /// dynamic size runs at the image's size).
    pub fn segment(&mut self, image: &ImageView<'_, Rgb8>) -> Result<Segmentation, SegnetError> {
        let (w, h) = self.input_size.unwrap_or((image.width() as usize, image.height() as usize));
        rgb_to_planar(image, w, h, &mut self.scratch, &mut self.input);
        let probs = self.run(w, h)?;
        self.finish(probs, w, h)
    }

    /// Segments `image` and returns labels and probabilities at the image's own size (the
    /// probabilities are resized bilinearly, then the labels taken from them).
    pub fn segment_at_image_size(&mut self, image: &ImageView<'_, Rgb8>) -> Result<Segmentation, SegnetError> {
        let (iw, ih) = (image.width() as usize, image.height() as usize);
        let (w, h) = self.input_size.unwrap_or((iw, ih));
        rgb_to_planar(image, w, h, &mut self.scratch, &mut self.input);
        let probs = self.run(w, h)?;
        if (w, h) == (iw, ih) {
            return self.finish(probs, w, h);
        }
        let classes = self.labels.len();
        let mut resized = Vec::new();
        resize_planar(&probs, classes, w, h, iw, ih, &mut self.scratch, &mut resized);
        self.finish(resized, iw, ih)
    }

    /// Runs the model on `self.input` (planar `3×h×w`), borrowing it as the input tensor.
    fn run(&mut self, w: usize, h: usize) -> Result<Vec<f32>, SegnetError> {
        let path = &self.model_path;
        let run_err = |source: ort::Error| SegnetError::Run { path: path.clone(), source };
        let tensor = TensorRef::from_array_view(([1usize, 3, h, w], self.input.as_slice())).map_err(run_err)?;
        let outputs = self.session.run(ort::inputs![self.input_name.as_str() => tensor]).map_err(run_err)?;
        let value = outputs.get(self.output_name.as_str()).ok_or_else(|| SegnetError::Interface {
            path: path.clone(),
            what: format!("run returned no output `{}`", self.output_name),
        })?;
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(run_err)?;
        let classes = self.labels.len();
        let expected = [1, classes as i64, h as i64, w as i64];
        if shape[..] != expected {
            return Err(SegnetError::OutputShape {
                path: path.clone(),
                found: shape.to_vec(),
                expected: expected.to_vec(),
            });
        }
        Ok(data.to_vec())
    }

    fn finish(&self, probs: Vec<f32>, w: usize, h: usize) -> Result<Segmentation, SegnetError> {
        let classes = self.labels.len();
        let mut labels = Vec::new();
        argmax_planar(&probs, classes, w * h, &mut labels);
        let dim =
            |v: usize| u32::try_from(v).map_err(|_| SegnetError::Config(format!("image dimension {v} too large")));
        Ok(Segmentation { width: dim(w)?, height: dim(h)?, classes, labels, probs })
    }
}

fn tensor_info(dtype: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    match dtype {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, shape.to_vec())),
        _ => None,
    }
}

enum ProviderError {
    #[cfg_attr(all(feature = "cuda", feature = "tensorrt"), allow(dead_code))]
    NotBuilt(&'static str, &'static str),
    #[cfg_attr(not(any(feature = "cuda", feature = "tensorrt")), allow(dead_code))]
    Ort(ort::Error),
}

fn with_provider(
    builder: ort::session::builder::SessionBuilder,
    provider: Provider,
) -> Result<ort::session::builder::SessionBuilder, ProviderError> {
    match provider {
        Provider::Cpu => Ok(builder),
        Provider::Cuda { device_id } => {
            #[cfg(feature = "cuda")]
            {
                let ep = ort::ep::CUDA::default().with_device_id(device_id).build().error_on_failure();
                builder.with_execution_providers([ep]).map_err(|e| ProviderError::Ort(e.into()))
            }
            #[cfg(not(feature = "cuda"))]
            {
                let _ = (builder, device_id);
                Err(ProviderError::NotBuilt("CUDA", "cuda"))
            }
        }
        Provider::TensorRt { device_id } => {
            #[cfg(feature = "tensorrt")]
            {
                let eps = [
                    ort::ep::TensorRT::default().with_device_id(device_id).build(),
                    ort::ep::CUDA::default().with_device_id(device_id).build(),
                ];
                builder.with_execution_providers(eps).map_err(|e| ProviderError::Ort(e.into()))
            }
            #[cfg(not(feature = "tensorrt"))]
            {
                let _ = (builder, device_id);
                Err(ProviderError::NotBuilt("TensorRT", "tensorrt"))
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn data(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
    }

    // Unit tests never load the real library, so this process is still free to fail a load.
    #[test]
    fn unloadable_library_is_an_error_not_a_panic() {
        let bogus = data("softmax5.labels.json");
        let config = SegnetConfig { ort_library: Some(bogus), ..Default::default() };
        match Segmenter::load(&data("softmax5.onnx"), &config) {
            Err(SegnetError::Runtime(msg)) => {
                assert!(msg.contains("softmax5.labels.json") && msg.contains("ORT_DYLIB_PATH"), "{msg}");
            }
            other => panic!("expected a runtime error, got {other:?}"),
        }
    }

    #[test]
    fn labels_sit_beside_the_model() {
        assert_eq!(labels_path_for(Path::new("m/batnet-tiny.onnx")), PathBuf::from("m/batnet-tiny.labels.json"));
    }
}
