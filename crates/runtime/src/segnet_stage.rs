//! The segnet stage: BatNet (chiro-segnet) on each color frame. Per frame it publishes, with
//! the input's header (same stamp):
//! - the class probabilities on [`topics::PROBABILITIES`] (`chiro_msgs/ClassProbabilities`, one
//!   byte per class and pixel at the image's size), which the TSDF stage fuses (the paper's
//!   Eqs. 12–13);
//! - the class ids as a `sensor_msgs/Image` `mono8` on [`topics::LABELS`] (for Foxglove and
//!   `chiro export labels`);
//!
//! and the model's label map once, before the first frame, as a `std_msgs/String` on
//! [`topics::LABEL_MAP`] (its [`wire::label_map_id`] is in every probabilities message).
//!
//! All three go on to the later stages ([`Stage::outputs`]).
//!
//! A frame that cannot be segmented (not rgb8, a buffer too short for its size, an empty
//! image) is a drop: counted in [`SegnetStage::frames_dropped`], warned about, never a panic.

use std::path::PathBuf;

use chiro_segnet::{Provider, Segmenter, SegnetConfig};
use chiro_types::{ImageView, Rgb8};

use crate::import::topics;
use crate::pipeline::{Envelope, Stage};
use crate::wire::{self, ClassProbabilitiesMsg, ImageMsg, StringMsg};

/// The `[segnet]` table of the config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegnetStageConfig {
    /// Run the stage (default false: `chiro run` without `[segnet] enabled = true` writes no
    /// label images, and needs no ONNX Runtime).
    pub enabled: bool,
    /// The BatNet ONNX model, its label map beside it as `MODEL.labels.json` (default
    /// `models/batnet-tiny-camvid.onnx`, relative to the working directory).
    pub model: PathBuf,
    /// ONNX Runtime intra-op threads; 0 lets ONNX Runtime choose (default 0).
    pub intra_threads: usize,
    /// Execution provider: `cpu` (default), `cuda` or `tensorrt`. The GPU ones need a binary
    /// built with the `cuda` / `tensorrt` feature and a GPU build of libonnxruntime (on a
    /// Jetson, the one from JetPack's onnxruntime-gpu wheel, see docs/jetson.md).
    pub provider: ProviderName,
    /// CUDA device index for `cuda` / `tensorrt` (default 0).
    pub device_id: i32,
}

/// The execution providers a config can name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProviderName {
    /// ONNX Runtime's CPU kernels.
    #[default]
    Cpu,
    /// CUDA.
    Cuda,
    /// TensorRT, falling back to CUDA, then CPU.
    Tensorrt,
}

impl Default for SegnetStageConfig {
    fn default() -> Self {
        SegnetStageConfig {
            enabled: false,
            model: PathBuf::from("models/batnet-tiny-camvid.onnx"),
            intra_threads: 0,
            provider: ProviderName::Cpu,
            device_id: 0,
        }
    }
}

impl SegnetStageConfig {
    /// Range checks (the model file itself is checked when the stage is built).
    pub fn validate(&self) -> Result<(), String> {
        if self.model.as_os_str().is_empty() {
            return Err("segnet.model must name an ONNX file".into());
        }
        if self.device_id < 0 {
            return Err(format!("segnet.device_id must be 0 or more, got {}", self.device_id));
        }
        self.segnet_config().validate().map_err(|e| format!("segnet.intra_threads: {e}"))
    }

    /// The chiro-segnet settings this table stands for.
    pub fn segnet_config(&self) -> SegnetConfig {
        let provider = match self.provider {
            ProviderName::Cpu => Provider::Cpu,
            ProviderName::Cuda => Provider::Cuda { device_id: self.device_id },
            ProviderName::Tensorrt => Provider::TensorRt { device_id: self.device_id },
        };
        SegnetConfig { intra_threads: self.intra_threads, provider, ..Default::default() }
    }
}

/// Segments color frames.
pub struct SegnetStage {
    segmenter: Segmenter,
    label_map_sent: bool,
    /// JSON of the model's label map and its [`wire::label_map_id`].
    label_map_json: String,
    label_map_id: String,
    /// Scratch: the quantized probabilities of the frame being published.
    quantized: Vec<u8>,
    /// Frames segmented.
    pub frames_segmented: u64,
    /// Frames that could not be segmented.
    pub frames_dropped: u64,
}

impl std::fmt::Debug for SegnetStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SegnetStage")
            .field("model", &self.segmenter.model_path())
            .field("frames_segmented", &self.frames_segmented)
            .field("frames_dropped", &self.frames_dropped)
            .finish()
    }
}

impl SegnetStage {
    /// Loads the model of `cfg` (ONNX Runtime from `ORT_DYLIB_PATH` or the project's `.venv/`).
    pub fn new(cfg: &SegnetStageConfig) -> Result<Self, String> {
        cfg.validate()?;
        let segmenter = Segmenter::load(&cfg.model, &cfg.segnet_config()).map_err(|e| e.to_string())?;
        let label_map_json = segmenter.labels().to_json_string();
        let label_map_id = wire::label_map_id(&label_map_json);
        Ok(SegnetStage {
            segmenter,
            label_map_sent: false,
            label_map_json,
            label_map_id,
            quantized: Vec::new(),
            frames_segmented: 0,
            frames_dropped: 0,
        })
    }

    /// The label image and the class probabilities of one color frame.
    fn segment(&mut self, input: &Envelope) -> Result<[Envelope; 2], String> {
        let img: ImageMsg = wire::decode(&input.data).map_err(|e| e.to_string())?;
        let view = ImageView::<Rgb8>::from_ros(img.width, img.height, &img.encoding, false, img.step, img.data)
            .map_err(|e| format!("{}x{} {}: {e}", img.width, img.height, img.encoding))?;
        let seg = self.segmenter.segment_at_image_size(&view).map_err(|e| e.to_string())?;
        let labels = ImageMsg {
            header: img.header.clone(),
            height: seg.height(),
            width: seg.width(),
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: seg.width(),
            data: seg.labels(),
        };
        wire::quantize_probabilities(seg.probability_data(), &mut self.quantized);
        let probabilities = ClassProbabilitiesMsg {
            header: img.header.clone(),
            label_map_id: self.label_map_id.clone(),
            classes: u32::try_from(self.segmenter.labels().len()).map_err(|e| e.to_string())?,
            height: seg.height(),
            width: seg.width(),
            data: &self.quantized,
        };
        Ok([
            Envelope::ros(topics::PROBABILITIES, input.log_time_ns, &probabilities),
            Envelope::ros(topics::LABELS, input.log_time_ns, &labels),
        ])
    }
}

impl Stage for SegnetStage {
    fn name(&self) -> &str {
        "segnet"
    }
    fn accepts(&self, topic: &str) -> bool {
        topic == topics::COLOR
    }
    fn outputs(&self) -> &[&'static str] {
        &[topics::PROBABILITIES, topics::LABELS, topics::LABEL_MAP]
    }
    fn failed(&self) -> u64 {
        self.frames_dropped
    }
    fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String> {
        match self.segment(input) {
            Ok(frame) => {
                if !self.label_map_sent {
                    let map = StringMsg { data: self.label_map_json.clone() };
                    out.push(Envelope::ros(topics::LABEL_MAP, input.log_time_ns, &map));
                    self.label_map_sent = true;
                }
                out.extend(frame);
                self.frames_segmented += 1;
            }
            Err(cause) => {
                self.frames_dropped += 1;
                tracing::warn!(
                    "segnet: dropped the color frame at {} ns ({} dropped so far): {cause}",
                    input.log_time_ns,
                    self.frames_dropped
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_and_validation() {
        let c = SegnetStageConfig::default();
        assert!(!c.enabled);
        assert!(c.validate().is_ok());
        let bad = SegnetStageConfig { intra_threads: 100_000, ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("segnet.intra_threads"));
        let bad = SegnetStageConfig { model: PathBuf::new(), ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("segnet.model"));
        let bad = SegnetStageConfig { device_id: -1, ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("segnet.device_id"));
    }

    #[test]
    fn provider_names_parse_and_map() {
        let c: SegnetStageConfig = toml::from_str("provider = \"tensorrt\"\ndevice_id = 1").unwrap();
        assert_eq!(c.segnet_config().provider, Provider::TensorRt { device_id: 1 });
        let c: SegnetStageConfig = toml::from_str("provider = \"cuda\"").unwrap();
        assert_eq!(c.segnet_config().provider, Provider::Cuda { device_id: 0 });
        assert_eq!(SegnetStageConfig::default().segnet_config().provider, Provider::Cpu);
        assert!(toml::from_str::<SegnetStageConfig>("provider = \"gpu\"").is_err());
    }

    /// Bad frames are counted drops; a good one gives labels of its size and stamp, after the
    /// label map. Needs ONNX Runtime (`ORT_DYLIB_PATH`).
    #[test]
    fn bad_frames_are_drops_good_ones_labels() {
        if std::env::var_os("ORT_DYLIB_PATH").is_none() {
            // `make test` sets it; in CI a missing ONNX Runtime is a failure, not a skip.
            assert!(std::env::var_os("CI").is_none(), "ORT_DYLIB_PATH is not set in CI (make test sets it)");
            eprintln!("skipping bad_frames_are_drops_good_ones_labels: ORT_DYLIB_PATH is not set (make test sets it)");
            return;
        }
        let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/batnet-tiny-camvid.onnx");
        let cfg = SegnetStageConfig { enabled: true, model, intra_threads: 1, ..Default::default() };
        let mut stage = SegnetStage::new(&cfg).unwrap();
        let header = crate::wire::Header { sec: 3, nanosec: 5, frame_id: "camera".into() };
        let px = vec![100u8; 40 * 30 * 3];
        let image = |w: u32, h: u32, enc: &str, data: &[u8]| {
            let msg = ImageMsg {
                header: header.clone(),
                height: h,
                width: w,
                encoding: enc.into(),
                is_bigendian: 0,
                step: w * 3,
                data,
            };
            Envelope::ros(topics::COLOR, 7, &msg)
        };
        let mut out = Vec::new();
        for bad in [image(40, 31, "rgb8", &px), image(0, 0, "rgb8", &[]), image(40, 30, "16UC1", &px)] {
            stage.process(&bad, &mut out).unwrap();
        }
        let garbage = Envelope { data: vec![1u8, 2, 3].into(), ..image(40, 30, "rgb8", &px) };
        stage.process(&garbage, &mut out).unwrap();
        assert_eq!((stage.failed(), out.len()), (4, 0));
        stage.process(&image(40, 30, "rgb8", &px), &mut out).unwrap();
        assert_eq!((stage.failed(), stage.frames_segmented), (4, 1));
        assert_eq!(
            out.iter().map(|e| &*e.topic).collect::<Vec<_>>(),
            [topics::LABEL_MAP, topics::PROBABILITIES, topics::LABELS]
        );
        let labels: ImageMsg = wire::decode(&out[2].data).unwrap();
        assert_eq!((labels.width, labels.height, labels.step, labels.encoding.as_str()), (40, 30, 40, "mono8"));
        assert_eq!((labels.header.clone(), out[2].log_time_ns), (header.clone(), 7));
        let classes = stage.segmenter.labels().len();
        assert!(labels.data.len() == 1200 && labels.data.iter().all(|&l| usize::from(l) < classes));
        // The probabilities: the label map's id, one plane per class, each pixel's label the
        // most probable class (ties aside), and the quantized planes summing to 1 within the
        // rounding of each class (±0.5/255).
        let map: StringMsg = wire::decode(&out[0].data).unwrap();
        let p: ClassProbabilitiesMsg = wire::decode(&out[1].data).unwrap();
        assert_eq!((&p.header, p.label_map_id.as_str()), (&header, wire::label_map_id(&map.data).as_str()));
        assert_eq!((p.classes as usize, p.width, p.height, p.data.len()), (classes, 40, 30, classes * 1200));
        let mut f = Vec::new();
        p.dequantize_into(&mut f).unwrap();
        for px in 0..1200 {
            let column: Vec<f32> = (0..classes).map(|c| f[c * 1200 + px]).collect();
            let sum: f32 = column.iter().sum();
            assert!((sum - 1.0).abs() <= 0.5 * classes as f32 / 255.0 + 1e-4, "pixel {px}: sum {sum}");
            let best = column.iter().copied().fold(0.0f32, f32::max);
            assert!(column[usize::from(labels.data[px])] >= best - 1.0 / 255.0, "pixel {px}");
        }
    }

    #[test]
    fn a_missing_model_is_an_error_not_a_panic() {
        let c = SegnetStageConfig { model: "/nonexistent/model.onnx".into(), enabled: true, ..Default::default() };
        assert!(SegnetStage::new(&c).is_err());
    }
}
