//! The TSDF stage: depth (+ color) frames with poses from the configured pose source fused
//! into chiro-tsdf's volume; each changed block's mesh published as a Foxglove `SceneUpdate`
//! (JSON) entity named after the block, so a viewer replaces exactly the blocks that changed.
//!
//! Semantics: with [`TsdfStage::with_probabilities`] the stage fuses the segnet stage's class
//! probabilities (`chiro_msgs/ClassProbabilities` on `/chiro/probabilities`, routed to this
//! stage by the pipeline) as the network gave them, in log space (the paper's Eqs. 12–13),
//! after checking that they refer to the label map it received (their `label_map_id`). With
//! [`TsdfStage::with_labels`] it reads `mono8` class-id images from a log channel instead (a
//! simulator's ground-truth labels, an annotated data set): such an image carries no
//! confidence, so each pixel's class is fused at [`LABEL_IMAGE_CONFIDENCE`]. Either way the
//! label map comes as a `std_msgs/String` of label-map JSON. Once the label map is known a
//! frame waits for its semantics too (in `fast`/`realtime` pacing a frame whose semantics were
//! dropped is not fused; frames fused before the label map arrived stay without semantics).
//!
//! The scene graph ([`TsdfStage::with_hsg`], the `[hsg]` table): every `period_s` of log time,
//! and once more at the end, chiro-hsg's [`Builder`] runs over the map (an ESDF updated over
//! the map's bounding sphere) and the whole graph goes out as chiro HSG JSON in a
//! `std_msgs/String` on [`topics::HSG`].
//!
//! Frames: the map lives in the frame of the poses it is fused at (their `frame_id`; `world`
//! when empty): `world` for the simulator's truth, `odom` for the VIO's camera poses (the
//! estimator stage in mode `vio`, REP-105's rigid odometry frame; `world → odom` is on `/tf`).
//! The mesh's `SceneUpdate` entities and the scene-graph deltas ([`HsgDelta::frame_id`]) carry
//! that frame.

use std::collections::BTreeMap;
use std::sync::Arc;

use chiro_hsg::volume::TsdfVolume;
use chiro_hsg::{Builder, BuilderConfig, SceneGraph};
use chiro_tsdf::{
    DEFAULT_ALLOCATION_STRIDE, Depth, DepthFrame, Esdf, EsdfConfig, IntegrationStats, MergedIntegrator, Mesher,
    ProjectiveIntegrator, TsdfConfig, TsdfError, VolumetricMap,
};
use chiro_types::labels::LabelMap;
use chiro_types::{DepthMm, ImageView, PinholeCamera, ProbabilityView, Rgb8, Stamp, Transform};
use nalgebra::{Isometry3, Point3, Quaternion as NQuaternion, Vector3};

use crate::import::topics;
use crate::pipeline::{Envelope, Stage};
use crate::wire::{self, CameraInfoMsg, ClassProbabilitiesMsg, ImageMsg, StringMsg};

/// The probability a log's label image (`runtime.labels_source`: annotations, the simulator's
/// true labels) gives its pixel's class, the rest shared by the others. A label image has no
/// confidence of its own; the segnet stage's probabilities are fused as the network gave them.
pub const LABEL_IMAGE_CONFIDENCE: f32 = 0.9;

/// What the semantics channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SemanticsKind {
    /// `chiro_msgs/ClassProbabilities` (the segnet stage's).
    Probabilities,
    /// `sensor_msgs/Image` `mono8` class ids.
    LabelImages,
}

/// The `[hsg]` table of the config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HsgStageConfig {
    /// Build and publish the scene graph (default false).
    pub enabled: bool,
    /// Log time between scene graphs, s (default 5); one more is built at the end of the log.
    pub period_s: f64,
    /// chiro-hsg's builder parameters (`[hsg.builder]`, chiro-hsg's defaults).
    pub builder: BuilderConfig,
}

impl Default for HsgStageConfig {
    fn default() -> Self {
        HsgStageConfig { enabled: false, period_s: 5.0, builder: BuilderConfig::default() }
    }
}

impl HsgStageConfig {
    /// `period_s` finite and positive; the builder's own checks.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.period_s.is_finite() && self.period_s > 0.0) {
            return Err(format!("hsg.period_s must be finite and > 0, is {}", self.period_s));
        }
        Builder::new(self.builder.clone()).map(|_| ()).map_err(|e| format!("hsg.builder: {e}"))
    }
}

/// Which chiro-tsdf integrator the stage runs (`[tsdf] integrator`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntegratorKind {
    /// [`ProjectiveIntegrator`]: per block, voxels projected into the depth image (the
    /// default, as in `chiro fuse`).
    #[default]
    Projective,
    /// [`MergedIntegrator`]: the paper's packaged raycasting.
    Merged,
}

/// The `[tsdf]` table of the config: chiro-tsdf's [`TsdfConfig`] fields plus the stage's own
/// `integrator` (`projective` by default, or `merged`), `allocation_stride` (projective: every
/// N-th pixel allocates blocks, default [`DEFAULT_ALLOCATION_STRIDE`]) and the memory bound
/// `max_blocks` (after each frame the farthest blocks beyond this many are dropped; 0, the
/// default: no budget) and `keep_radius_m` (blocks farther than this from the camera are
/// dropped; 0, the default: no radius), as `chiro fuse --max-blocks/--keep-radius`.
#[derive(Debug, Clone, PartialEq)]
pub struct TsdfStageConfig {
    /// chiro-tsdf's parameters (the other fields of `[tsdf]`).
    pub map: TsdfConfig,
    /// The integrator.
    pub integrator: IntegratorKind,
    /// Projective integrator: allocate blocks from every N-th pixel in x and y (≥ 1).
    pub allocation_stride: usize,
    /// Block budget (0: none).
    pub max_blocks: usize,
    /// Keep radius around the camera, m (0: none).
    pub keep_radius_m: f64,
    /// Log time between mesh updates, s: the blocks changed since the last update are meshed
    /// and published once each, at the time of the update (and those left at the end). 0: after
    /// every frame (each frame re-meshes every block in view). Default 1 s, voxblox's rate.
    pub mesh_period_s: f64,
}

impl Default for TsdfStageConfig {
    fn default() -> Self {
        TsdfStageConfig {
            map: TsdfConfig::default(),
            integrator: IntegratorKind::default(),
            allocation_stride: DEFAULT_ALLOCATION_STRIDE,
            max_blocks: 0,
            keep_radius_m: 0.0,
            mesh_period_s: 1.0,
        }
    }
}

/// The stage's own keys of `[tsdf]`.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
struct StageKeys {
    integrator: IntegratorKind,
    allocation_stride: usize,
    max_blocks: usize,
    keep_radius_m: f64,
    mesh_period_s: f64,
}

impl Default for StageKeys {
    fn default() -> Self {
        let d = TsdfStageConfig::default();
        StageKeys {
            integrator: d.integrator,
            allocation_stride: d.allocation_stride,
            max_blocks: d.max_blocks,
            keep_radius_m: d.keep_radius_m,
            mesh_period_s: d.mesh_period_s,
        }
    }
}

const STAGE_KEYS: [&str; 5] = ["integrator", "allocation_stride", "max_blocks", "keep_radius_m", "mesh_period_s"];

impl serde::Serialize for TsdfStageConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::Error;
        let mut t = match toml::Value::try_from(&self.map).map_err(S::Error::custom)? {
            toml::Value::Table(t) => t,
            _ => return Err(S::Error::custom("tsdf config is not a table")),
        };
        let keys = StageKeys {
            integrator: self.integrator,
            allocation_stride: self.allocation_stride,
            max_blocks: self.max_blocks,
            keep_radius_m: self.keep_radius_m,
            mesh_period_s: self.mesh_period_s,
        };
        if let toml::Value::Table(k) = toml::Value::try_from(&keys).map_err(S::Error::custom)? {
            t.extend(k);
        }
        t.serialize(s)
    }
}

impl<'de> serde::Deserialize<'de> for TsdfStageConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut t = toml::Table::deserialize(d)?;
        let mut own = toml::Table::new();
        for k in STAGE_KEYS {
            if let Some(v) = t.remove(k) {
                own.insert(k.to_owned(), v);
            }
        }
        let keys =
            StageKeys::deserialize(toml::Value::Table(own)).map_err(|e| D::Error::custom(format!("tsdf: {e}")))?;
        let map = TsdfConfig::deserialize(toml::Value::Table(t)).map_err(|e| D::Error::custom(format!("tsdf: {e}")))?;
        Ok(TsdfStageConfig {
            map,
            integrator: keys.integrator,
            allocation_stride: keys.allocation_stride,
            max_blocks: keys.max_blocks,
            keep_radius_m: keys.keep_radius_m,
            mesh_period_s: keys.mesh_period_s,
        })
    }
}

impl TsdfStageConfig {
    /// chiro-tsdf's checks, `allocation_stride` ≥ 1, `keep_radius_m` finite and ≥ 0.
    pub fn validate(&self) -> Result<(), String> {
        self.map.validate().map_err(|e| e.to_string())?;
        if !(1..=64).contains(&self.allocation_stride) {
            return Err(format!("tsdf.allocation_stride must be in 1..=64, is {}", self.allocation_stride));
        }
        if !(self.keep_radius_m.is_finite() && self.keep_radius_m >= 0.0) {
            return Err(format!(
                "tsdf.keep_radius_m must be finite and >= 0 (0: no radius), is {}",
                self.keep_radius_m
            ));
        }
        if !(self.mesh_period_s.is_finite() && self.mesh_period_s >= 0.0) {
            return Err(format!(
                "tsdf.mesh_period_s must be finite and >= 0 (0: every frame), is {}",
                self.mesh_period_s
            ));
        }
        Ok(())
    }

    /// Whether a memory bound (budget or radius) is set.
    pub fn bounded(&self) -> bool {
        self.max_blocks > 0 || self.keep_radius_m > 0.0
    }
}

/// One of the two integrators.
enum Integrator {
    Projective(ProjectiveIntegrator),
    Merged(MergedIntegrator),
}

impl Integrator {
    fn integrate(
        &mut self,
        map: &mut VolumetricMap,
        frame: &DepthFrame<'_>,
        probabilities: Option<&ProbabilityView<'_>>,
    ) -> Result<IntegrationStats, TsdfError> {
        match self {
            Integrator::Projective(i) => i.integrate(map, frame, probabilities),
            Integrator::Merged(i) => i.integrate(map, frame, probabilities),
        }
    }
}

/// What the TSDF stage counts (its `counters` in `/chiro/diagnostics`).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct TsdfCounters {
    /// Frames fused.
    pub frames_integrated: u64,
    /// Blocks in the map now.
    pub blocks: u64,
    /// Most blocks the map had (after a frame, before pruning).
    pub peak_blocks: u64,
    /// Blocks dropped beyond the keep radius so far.
    pub dropped_beyond_radius: u64,
    /// Blocks dropped over the budget so far.
    pub dropped_over_budget: u64,
    /// Scene graphs published.
    pub graphs_published: u64,
    /// Depth images received (a frame is fused when its pose, camera info and, with
    /// semantics, its probabilities came at the same stamp).
    pub depth_frames: u64,
    /// Poses received from the pose source.
    pub poses_received: u64,
}

/// The scene-graph state kept between builds.
struct HsgState {
    period_ns: u64,
    next_ns: Option<u64>,
    builder: Builder,
    graph: SceneGraph,
    esdf: Esdf,
    frames_at_last_build: u64,
    last_t: u64,
}

/// The mesh topic (`foxglove.SceneUpdate`, JSON).
pub const MESH_TOPIC: &str = "/chiro/mesh";
/// The schema name Foxglove's 3D panel recognises.
pub const SCENE_UPDATE_SCHEMA: &str = "foxglove.SceneUpdate";
/// The (minimal) JSON schema text of the mesh channel.
pub const SCENE_UPDATE_SCHEMA_TEXT: &str = r#"{"title":"foxglove.SceneUpdate","type":"object"}"#;

/// Frames older than this many stamps behind the newest are forgotten while they wait for a
/// matching pose or depth image.
const MAX_PENDING: usize = 8;

/// Fuses depth frames and publishes the changed mesh blocks.
pub struct TsdfStage {
    pose_source: String,
    map: VolumetricMap,
    integrator: Integrator,
    bound: Option<(f64, usize)>,
    publish_mesh: bool,
    /// How far apart in log time a depth image and its pose, colour and semantics may be, ns.
    sync_tolerance_ns: u64,
    /// [`TsdfStageConfig::mesh_period_s`] in ns, and the log time of the next mesh update.
    mesh_period_ns: u64,
    next_mesh_ns: Option<u64>,
    name: &'static str,
    counters: TsdfCounters,
    mesher: Mesher,
    camera: Option<PinholeCamera>,
    depth: BTreeMap<u64, crate::pipeline::Payload>,
    color: BTreeMap<u64, crate::pipeline::Payload>,
    /// The poses waiting for their depth image, with their frame.
    poses: BTreeMap<u64, (Isometry3<f64>, String)>,
    /// The frame of the poses fused (`world` until the first).
    map_frame: String,
    labels_source: Option<(String, String)>,
    semantics_kind: SemanticsKind,
    /// [`wire::label_map_id`] of the label map in use.
    label_map_id: String,
    labels: BTreeMap<u64, crate::pipeline::Payload>,
    classes: usize,
    probabilities: Vec<f32>,
    hsg: Option<HsgState>,
    /// Frames fused.
    pub frames_integrated: u64,
    /// The log time of the last frame fused, ns.
    last_fused_ns: u64,
    /// Scene graphs published.
    pub graphs_published: u64,
}

impl std::fmt::Debug for TsdfStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TsdfStage").field("frames_integrated", &self.frames_integrated).finish()
    }
}

impl TsdfStage {
    /// A stage with `cfg` (validated) taking poses from `pose_source`.
    pub fn new(cfg: &TsdfStageConfig, pose_source: &str) -> Result<Self, String> {
        cfg.validate()?;
        let map = VolumetricMap::new(cfg.map.clone()).map_err(|e| e.to_string())?;
        let integrator = match cfg.integrator {
            IntegratorKind::Projective => Integrator::Projective(
                ProjectiveIntegrator::new(cfg.map.clone()).with_allocation_stride(cfg.allocation_stride),
            ),
            IntegratorKind::Merged => Integrator::Merged(MergedIntegrator::new(cfg.map.clone())),
        };
        let bound = cfg.bounded().then_some((
            if cfg.keep_radius_m > 0.0 { cfg.keep_radius_m } else { f64::INFINITY },
            if cfg.max_blocks > 0 { cfg.max_blocks } else { usize::MAX },
        ));
        Ok(TsdfStage {
            pose_source: pose_source.to_owned(),
            map,
            integrator,
            bound,
            publish_mesh: true,
            sync_tolerance_ns: 0,
            mesh_period_ns: (cfg.mesh_period_s * 1e9).round() as u64,
            next_mesh_ns: None,
            name: "tsdf",
            counters: TsdfCounters::default(),
            mesher: Mesher::default(),
            camera: None,
            depth: BTreeMap::new(),
            color: BTreeMap::new(),
            poses: BTreeMap::new(),
            map_frame: "world".to_owned(),
            labels_source: None,
            semantics_kind: SemanticsKind::LabelImages,
            label_map_id: String::new(),
            labels: BTreeMap::new(),
            classes: 0,
            probabilities: Vec::new(),
            hsg: None,
            frames_integrated: 0,
            last_fused_ns: 0,
            graphs_published: 0,
        })
    }

    /// Also fuses `mono8` class-id images from `labels_topic`, with the label map (JSON in a
    /// `std_msgs/String`) from `label_map_topic`.
    /// Matches a depth image with the pose, colour and semantics nearest in log time within
    /// `tolerance_s` of it (as `message_filters`' ApproximateTime pairs a RealSense's depth
    /// with its colour a few ms apart); 0 (the default of `new`): the same log time only.
    pub fn with_sync_tolerance(mut self, tolerance_s: f64) -> Self {
        self.sync_tolerance_ns =
            if tolerance_s.is_finite() && tolerance_s > 0.0 { (tolerance_s * 1e9) as u64 } else { 0 };
        self
    }

    /// Each labelled pixel is fused at [`LABEL_IMAGE_CONFIDENCE`].
    pub fn with_labels(mut self, labels_topic: &str, label_map_topic: &str) -> Self {
        self.labels_source = Some((labels_topic.to_owned(), label_map_topic.to_owned()));
        self.semantics_kind = SemanticsKind::LabelImages;
        self
    }

    /// Also fuses class probabilities (`chiro_msgs/ClassProbabilities`, the segnet stage's)
    /// from `probabilities_topic`, with the label map (JSON in a `std_msgs/String`) from
    /// `label_map_topic`; probabilities of another label map are refused.
    pub fn with_probabilities(mut self, probabilities_topic: &str, label_map_topic: &str) -> Self {
        self.labels_source = Some((probabilities_topic.to_owned(), label_map_topic.to_owned()));
        self.semantics_kind = SemanticsKind::Probabilities;
        self
    }

    /// The scene-graph stage of its own (`chiro node hsg`): the same map, fused from the same
    /// inputs, but only the scene graph and its deltas published (no mesh), and the stage named
    /// `hsg`. chiro-tsdf has no way to ship its volume between processes, so an HSG process
    /// keeps a map of its own.
    pub fn hsg_only(mut self, cfg: &HsgStageConfig) -> Result<Self, String> {
        let cfg = HsgStageConfig { enabled: true, ..cfg.clone() };
        self.publish_mesh = false;
        self.name = "hsg";
        self.with_hsg(&cfg)
    }

    /// The stage's counters (also in its diagnostics).
    pub fn counters(&self) -> TsdfCounters {
        TsdfCounters {
            frames_integrated: self.frames_integrated,
            graphs_published: self.graphs_published,
            blocks: self.map.tsdf().block_count() as u64,
            ..self.counters.clone()
        }
    }

    /// Also builds and publishes the scene graph (when `cfg.enabled`).
    pub fn with_hsg(mut self, cfg: &HsgStageConfig) -> Result<Self, String> {
        cfg.validate()?;
        if cfg.enabled {
            self.hsg = Some(HsgState {
                period_ns: (cfg.period_s * 1e9).round().max(1.0) as u64,
                next_ns: None,
                builder: Builder::new(cfg.builder.clone()).map_err(|e| e.to_string())?,
                graph: SceneGraph::new(),
                esdf: Esdf::new(EsdfConfig::default(), self.map.config().voxel_size_m),
                frames_at_last_build: 0,
                last_t: 0,
            });
        }
        Ok(self)
    }

    fn set_label_map(&mut self, data: &[u8]) -> Result<(), String> {
        let msg: StringMsg = wire::decode(data).map_err(|e| e.to_string())?;
        let map = LabelMap::from_json_str(&msg.data, "label map message").map_err(|e| e.to_string())?;
        if self.map.label_map().is_some() {
            return Ok(());
        }
        if self.frames_integrated > 0 {
            tracing::warn!("tsdf: a label map arrived after {} frames were fused; ignored", self.frames_integrated);
            return Ok(());
        }
        self.classes = map.len();
        self.label_map_id = wire::label_map_id(&msg.data);
        self.map = VolumetricMap::with_semantics(self.map.config().clone(), map).map_err(|e| e.to_string())?;
        Ok(())
    }

    /// The planar probabilities of the frame at `t` (the depth's size) into
    /// `self.probabilities`; false (with a warning) when they do not fit the frame.
    fn fill_probabilities(&mut self, t: u64, width: u32, height: u32) -> Result<bool, String> {
        match self.semantics_kind {
            SemanticsKind::Probabilities => self.fill_from_probabilities(t, width, height),
            SemanticsKind::LabelImages => self.fill_from_label_image(t, width, height),
        }
    }

    /// The segnet stage's probabilities, dequantized.
    fn fill_from_probabilities(&mut self, t: u64, width: u32, height: u32) -> Result<bool, String> {
        let Some(bytes) = self.labels.get(&t) else { return Ok(false) };
        let p: ClassProbabilitiesMsg = wire::decode(bytes).map_err(|e| e.to_string())?;
        if p.label_map_id != self.label_map_id || p.classes as usize != self.classes {
            return Err(format!(
                "class probabilities at {t} ns are of label map {} ({} classes), the map's is {} ({} classes)",
                p.label_map_id, p.classes, self.label_map_id, self.classes
            ));
        }
        if (p.width, p.height) != (width, height) {
            tracing::warn!(
                "tsdf: class probabilities at {t} ns are {}x{}, not the depth's {width}x{height}",
                p.width,
                p.height
            );
            return Ok(false);
        }
        p.dequantize_into(&mut self.probabilities).map_err(|e| e.to_string())?;
        Ok(true)
    }

    /// One-hot-ish planar probabilities from a label image ([`LABEL_IMAGE_CONFIDENCE`]).
    fn fill_from_label_image(&mut self, t: u64, width: u32, height: u32) -> Result<bool, String> {
        let Some(bytes) = self.labels.get(&t) else { return Ok(false) };
        let l: ImageMsg = wire::decode(bytes).map_err(|e| e.to_string())?;
        let (w, h, step) = (l.width as usize, l.height as usize, l.step as usize);
        if l.width != width || l.height != height || step < w || l.data.len() < step.saturating_mul(h) {
            tracing::warn!("tsdf: label image at {t} ns is {w}x{h} (step {step}), not the depth's {width}x{height}");
            return Ok(false);
        }
        let plane = w * h;
        let classes = self.classes;
        let rest = if classes > 1 { (1.0 - LABEL_IMAGE_CONFIDENCE) / (classes - 1) as f32 } else { 0.0 };
        self.probabilities.clear();
        self.probabilities.resize(classes * plane, rest);
        for (y, row) in l.data.chunks(step).take(h).enumerate() {
            for (x, &label) in row.iter().take(w).enumerate() {
                if let Some(p) = self.probabilities.get_mut(usize::from(label) * plane + y * w + x) {
                    *p = LABEL_IMAGE_CONFIDENCE;
                }
            }
        }
        Ok(true)
    }

    fn build_graph(&mut self, t: u64, out: &mut Vec<Envelope>) -> Result<(), String> {
        let Some(h) = self.hsg.as_mut() else { return Ok(()) };
        h.frames_at_last_build = self.frames_integrated;
        let blocks = self.map.tsdf().sorted_indices();
        if blocks.is_empty() {
            return Ok(());
        }
        let bs = self.map.config().block_size_m();
        let (mut lo, mut hi) =
            (Point3::from(Vector3::repeat(f64::INFINITY)), Point3::from(Vector3::repeat(f64::NEG_INFINITY)));
        for b in &blocks {
            let o = b.origin(bs);
            lo = lo.inf(&o);
            hi = hi.sup(&(o + Vector3::repeat(bs)));
        }
        let center = nalgebra::center(&lo, &hi);
        // Only the blocks a TSDF change since the last build can affect are recomputed.
        h.esdf.update_incremental(self.map.tsdf(), &center, (hi - lo).norm() / 2.0);
        let volume = TsdfVolume::new(&self.map, &h.esdf);
        let stamp = Stamp::from_nanos(i64::try_from(t).unwrap_or(i64::MAX));
        h.builder.update(&mut h.graph, &volume, stamp).map_err(|e| format!("scene graph: {e}"))?;
        let changes = h.graph.drain_changes();
        let delta = HsgDelta::of(&h.graph, &changes, self.graphs_published, t, &self.map_frame);
        let json = chiro_hsg::io::to_string(&h.graph, chiro_hsg::io::Format::Chiro).map_err(|e| e.to_string())?;
        out.push(Envelope::ros(topics::HSG, t, &StringMsg { data: json }));
        let delta = serde_json::to_value(&delta).map_err(|e| format!("scene graph delta: {e}"))?;
        out.push(Envelope::json(topics::HSG_DELTA, t, &delta));
        self.graphs_published += 1;
        Ok(())
    }

    fn maybe_build_graph(&mut self, t: u64, out: &mut Vec<Envelope>) -> Result<(), String> {
        let Some(h) = self.hsg.as_mut() else { return Ok(()) };
        h.last_t = h.last_t.max(t);
        let next = *h.next_ns.get_or_insert(t.saturating_add(h.period_ns));
        if t >= next && self.frames_integrated > h.frames_at_last_build {
            h.next_ns = Some(t.saturating_add(h.period_ns));
            return self.build_graph(t, out);
        }
        Ok(())
    }

    /// The oldest waiting depth frame whose pose and (with semantics) probabilities came within
    /// the sync tolerance of it: its time, the pose's and the semantics'.
    fn matched_frame(&self) -> Option<(u64, u64, Option<u64>)> {
        let tol = self.sync_tolerance_ns;
        let semantics = self.map.label_map().is_some();
        self.depth.keys().copied().find_map(|td| {
            let tp = nearest(&self.poses, td, tol)?;
            let tl = if semantics { Some(nearest(&self.labels, td, tol)?) } else { None };
            Some((td, tp, tl))
        })
    }

    fn try_integrate(&mut self, out: &mut Vec<Envelope>) -> Result<(), String> {
        let Some(camera) = self.camera else { return Ok(()) };
        let Some((t, tp, tl)) = self.matched_frame() else { return Ok(()) };
        let tc = nearest(&self.color, t, self.sync_tolerance_ns);
        let (Some(depth_bytes), Some(pose)) = (self.depth.get(&t), self.poses.get(&tp)) else { return Ok(()) };
        let (depth_bytes, (pose, frame)) = (depth_bytes.clone(), pose.clone());
        let d: ImageMsg = wire::decode(&depth_bytes).map_err(|e| e.to_string())?;
        let depth = ImageView::<DepthMm>::from_ros(d.width, d.height, &d.encoding, d.is_bigendian != 0, d.step, d.data)
            .map_err(|e| format!("depth: {e}"))?;
        let have_probabilities = match tl {
            Some(tl) => self.fill_probabilities(tl, d.width, d.height)?,
            None => false,
        };
        let color_msg = match tc.and_then(|tc| self.color.get(&tc)) {
            Some(c) => Some(wire::decode::<ImageMsg>(c).map_err(|e| e.to_string())?),
            None => None,
        };
        let color = color_msg
            .as_ref()
            .filter(|c| c.width == d.width && c.height == d.height)
            .and_then(|c| ImageView::<Rgb8>::from_ros(c.width, c.height, &c.encoding, false, c.step, c.data).ok());
        let stamp = Stamp::from_nanos(i64::try_from(t).unwrap_or(i64::MAX));
        let depth_frame =
            DepthFrame { depth: Depth::Mm(depth), color, camera, world_from_camera: Transform::new(pose), stamp };
        let probabilities = if have_probabilities {
            Some(
                ProbabilityView::new(self.classes, d.width, d.height, &self.probabilities)
                    .map_err(|e| e.to_string())?,
            )
        } else {
            None
        };
        self.integrator.integrate(&mut self.map, &depth_frame, probabilities.as_ref()).map_err(|e| e.to_string())?;
        if frame != self.map_frame {
            if self.frames_integrated > 0 {
                tracing::warn!(
                    "tsdf: a pose in frame `{frame}` after {} frames fused in `{}`: the map is now labelled `{frame}`",
                    self.frames_integrated,
                    self.map_frame
                );
            }
            self.map_frame = frame;
        }
        self.frames_integrated += 1;
        self.last_fused_ns = t;
        self.counters.peak_blocks = self.counters.peak_blocks.max(self.map.tsdf().block_count() as u64);
        if let Some((radius_m, budget)) = self.bound {
            let st = self.map.prune(&Point3::from(pose.translation.vector), radius_m, budget);
            self.counters.dropped_beyond_radius += st.beyond_radius as u64;
            self.counters.dropped_over_budget += st.over_budget as u64;
        }
        if self.publish_mesh {
            let next = *self.next_mesh_ns.get_or_insert(t);
            if t >= next {
                self.next_mesh_ns = Some(t.saturating_add(self.mesh_period_ns));
                self.publish_mesh_update(t, out);
            }
        }
        // What this frame used, and everything older, will not be matched again.
        self.forget_until(t.max(tp).max(tl.unwrap_or(0)).max(tc.unwrap_or(0)));
        Ok(())
    }

    /// Meshes the blocks changed since the last update and publishes each as a `SceneUpdate`.
    fn publish_mesh_update(&mut self, t: u64, out: &mut Vec<Envelope>) {
        let changed = self.mesher.update(self.map.tsdf(), self.map.semantic());
        for b in changed {
            let id = format!("block_{}_{}_{}", b.x, b.y, b.z);
            let entity = scene_update_json_in(&id, &self.map_frame, t, self.mesher.mesh(b));
            let mut e = Envelope::json(MESH_TOPIC, t, &entity);
            e.schema = Some(Arc::new((
                SCENE_UPDATE_SCHEMA.to_owned(),
                "jsonschema".to_owned(),
                SCENE_UPDATE_SCHEMA_TEXT.as_bytes().to_vec(),
            )));
            out.push(e);
        }
    }

    /// Everything at or before a fused frame has been used or will never match now.
    fn forget_until(&mut self, t: u64) {
        self.depth = self.depth.split_off(&(t + 1));
        self.color = self.color.split_off(&(t + 1));
        self.poses = self.poses.split_off(&(t + 1));
        self.labels = self.labels.split_off(&(t + 1));
    }
}

/// The key of `m` nearest to `t` within `tolerance_ns` (the earlier of two as near).
fn nearest<V>(m: &BTreeMap<u64, V>, t: u64, tolerance_ns: u64) -> Option<u64> {
    m.range(t.saturating_sub(tolerance_ns)..=t.saturating_add(tolerance_ns))
        .map(|(k, _)| *k)
        .min_by_key(|k| k.abs_diff(t))
}

fn keep_recent<V>(m: &mut BTreeMap<u64, V>) {
    while m.len() > MAX_PENDING {
        m.pop_first();
    }
}

impl Stage for TsdfStage {
    fn name(&self) -> &str {
        self.name
    }
    fn counters(&self) -> Option<serde_json::Value> {
        serde_json::to_value(TsdfStage::counters(self)).ok()
    }
    fn accepts(&self, topic: &str) -> bool {
        topic == topics::DEPTH
            || topic == topics::COLOR
            || topic == topics::COLOR_INFO
            || topic == self.pose_source
            || self.labels_source.as_ref().is_some_and(|(l, m)| topic == l || topic == m)
    }
    fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String> {
        let t = input.log_time_ns;
        match &*input.topic {
            topics::DEPTH => {
                self.counters.depth_frames += 1;
                self.depth.insert(t, input.data.clone());
                keep_recent(&mut self.depth);
            }
            topics::COLOR => {
                self.color.insert(t, input.data.clone());
                keep_recent(&mut self.color);
            }
            topics::COLOR_INFO => {
                let info: CameraInfoMsg = wire::decode(&input.data).map_err(|e| e.to_string())?;
                let cam = PinholeCamera::from_ros(info.width, info.height, &info.k, &info.distortion_model, &info.d)
                    .map_err(|e| format!("camera_info: {e}"))?;
                self.camera = Some(cam);
            }
            topic if self.labels_source.as_ref().is_some_and(|(l, _)| l == topic) => {
                self.labels.insert(t, input.data.clone());
                keep_recent(&mut self.labels);
            }
            topic if self.labels_source.as_ref().is_some_and(|(_, m)| m == topic) => {
                self.set_label_map(&input.data)?;
                return self.maybe_build_graph(t, out);
            }
            topic if topic == self.pose_source => {
                let schema = input.schema.as_ref().map(|s| s.0.as_str());
                let p = wire::pose_from(&input.topic, schema, &input.data).map_err(|e| e.to_string())?;
                let iso = p.isometry();
                self.counters.poses_received += 1;
                let frame = if p.header.frame_id.is_empty() { "world".to_owned() } else { p.header.frame_id };
                self.poses.insert(t, (iso, frame));
                keep_recent(&mut self.poses);
            }
            _ => return Ok(()),
        }
        self.try_integrate(out)?;
        self.maybe_build_graph(t, out)
    }
    fn idle_reason(&self) -> Option<String> {
        (self.counters.depth_frames == 0).then(|| {
            format!("no depth images came on {}: there is nothing to map (a log without a depth camera)", topics::DEPTH)
        })
    }
    fn stop(&mut self, out: &mut Vec<Envelope>) -> Result<(), String> {
        // The blocks changed since the last mesh update.
        if self.publish_mesh && self.frames_integrated > 0 {
            let t = self.last_fused_ns;
            self.publish_mesh_update(t, out);
        }
        match &self.hsg {
            Some(h) if self.frames_integrated > h.frames_at_last_build || self.graphs_published == 0 => {
                let t = h.last_t;
                self.build_graph(t, out)
            }
            _ => Ok(()),
        }
    }
}

/// The tag of a scene-graph delta message.
pub const HSG_DELTA_FORMAT: &str = "chiro-hsg-delta";

/// A vertex in a delta: its id and (new) attributes.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeltaVertex {
    /// The id.
    pub id: chiro_hsg::NodeId,
    /// Its attributes after the change.
    pub attributes: chiro_hsg::Attributes,
}

/// One message of [`topics::HSG_DELTA`]: chiro-hsg's [`ChangeSet`](chiro_hsg::ChangeSet) since
/// the previous scene graph, with the new values of what was added or updated. Applied in
/// order ([`HsgDelta::apply`]) to an empty graph ([`SceneGraph::without_layers`]), the deltas
/// give each published graph.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HsgDelta {
    /// [`HSG_DELTA_FORMAT`].
    pub format: String,
    /// 0 for the first graph's delta, then 1, 2, ... (a gap means a lost delta).
    pub sequence: u64,
    /// The graph's log time, ns.
    pub stamp_ns: u64,
    /// Layers inserted.
    pub layers_added: Vec<chiro_hsg::LayerInfo>,
    /// Layers removed.
    pub layers_removed: Vec<chiro_hsg::LayerId>,
    /// Vertices inserted.
    pub vertices_added: Vec<DeltaVertex>,
    /// Vertices whose attributes changed.
    pub vertices_updated: Vec<DeltaVertex>,
    /// Vertices removed.
    pub vertices_removed: Vec<chiro_hsg::NodeId>,
    /// Edges inserted.
    pub edges_added: Vec<chiro_hsg::Edge>,
    /// Edges whose kind, weight or time changed.
    pub edges_updated: Vec<chiro_hsg::Edge>,
    /// Edges removed (the two vertex ids).
    pub edges_removed: Vec<[chiro_hsg::NodeId; 2]>,
    /// The frame of the graph's positions: that of the poses the map was fused at (`world`,
    /// `odom` for the VIO's; `world` in logs from before the field).
    #[serde(default = "world_frame")]
    pub frame_id: String,
}

fn world_frame() -> String {
    "world".to_owned()
}

impl HsgDelta {
    /// The delta of `changes` (drained from `graph` after an update) with `graph`'s values.
    /// The first delta (`sequence` 0) also lists the layers the graph started with. `frame_id`:
    /// the frame of the graph's positions (the map's).
    pub fn of(
        graph: &SceneGraph,
        changes: &chiro_hsg::ChangeSet,
        sequence: u64,
        stamp_ns: u64,
        frame_id: &str,
    ) -> Self {
        let vertex =
            |id: &chiro_hsg::NodeId| graph.attributes(*id).map(|a| DeltaVertex { id: *id, attributes: a.clone() });
        let edge = |k: &chiro_hsg::EdgeKey| graph.edge(k.first(), k.second()).cloned();
        let layers_added = if sequence == 0 {
            graph.layers().cloned().collect()
        } else {
            changes.layers_added.iter().filter_map(|id| graph.layer(*id).cloned()).collect()
        };
        HsgDelta {
            format: HSG_DELTA_FORMAT.to_owned(),
            sequence,
            stamp_ns,
            layers_added,
            layers_removed: changes.layers_removed.iter().copied().collect(),
            vertices_added: changes.vertices_added.iter().filter_map(vertex).collect(),
            vertices_updated: changes.vertices_updated.iter().filter_map(vertex).collect(),
            vertices_removed: changes.vertices_removed.iter().copied().collect(),
            edges_added: changes.edges_added.iter().filter_map(edge).collect(),
            edges_updated: changes.edges_updated.iter().filter_map(edge).collect(),
            edges_removed: changes.edges_removed.iter().map(|k| [k.first(), k.second()]).collect(),
            frame_id: frame_id.to_owned(),
        }
    }

    /// Applies the delta to `graph`: removals (edges, vertices, layers), then additions and
    /// updates (layers, vertices, edges). Something to remove that is already gone is fine;
    /// an addition the graph refuses is an error naming it.
    pub fn apply(&self, graph: &mut SceneGraph) -> Result<(), String> {
        let at = |what: String, e: chiro_hsg::HsgError| format!("hsg delta {}: {what}: {e}", self.sequence);
        for [a, b] in &self.edges_removed {
            let _ = graph.remove_edge(*a, *b);
        }
        for id in &self.vertices_removed {
            let _ = graph.remove_vertex(*id);
        }
        for id in &self.layers_removed {
            let _ = graph.remove_layer(*id);
        }
        for l in &self.layers_added {
            if graph.layer(l.id).is_none() {
                graph.insert_layer(l.clone()).map_err(|e| at(format!("layer {}", l.name), e))?;
            }
        }
        for v in &self.vertices_added {
            graph.insert_vertex(v.id, v.attributes.clone()).map_err(|e| at(format!("vertex {}", v.id), e))?;
        }
        for v in &self.vertices_updated {
            if graph.vertex(v.id).is_some() {
                graph
                    .update_vertex(v.id, |a| *a = v.attributes.clone())
                    .map_err(|e| at(format!("vertex {}", v.id), e))?;
            } else {
                graph.insert_vertex(v.id, v.attributes.clone()).map_err(|e| at(format!("vertex {}", v.id), e))?;
            }
        }
        for e in self.edges_added.iter().chain(&self.edges_updated) {
            let _ = graph.remove_edge(e.source, e.target);
            graph.insert_edge(e.clone()).map_err(|err| at(format!("edge {} - {}", e.source, e.target), err))?;
        }
        Ok(())
    }
}

/// The graph the deltas of an output log give, applied in order from an empty graph, and how
/// many deltas there were.
pub fn graph_from_deltas(path: &std::path::Path) -> Result<(SceneGraph, usize), String> {
    let mut g = SceneGraph::without_layers();
    let mut n = 0;
    for m in crate::log::read_messages(path).map_err(|e| e.to_string())?.iter().filter(|m| m.topic == topics::HSG_DELTA)
    {
        let d: HsgDelta = serde_json::from_slice(&m.data)
            .map_err(|e| format!("{}: {} at {} ns: {e}", path.display(), topics::HSG_DELTA, m.log_time_ns))?;
        if d.sequence != n as u64 {
            return Err(format!("{}: hsg delta {} follows {} (a delta is missing)", path.display(), d.sequence, n));
        }
        d.apply(&mut g)?;
        n += 1;
    }
    Ok((g, n))
}

/// The final mesh of an output log: the last `SceneUpdate` of each block (deletions applied),
/// welded into one vertex list.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogMesh {
    /// Vertex positions, m.
    pub positions: Vec<[f32; 3]>,
    /// Vertex colors.
    pub colors: Vec<[u8; 3]>,
    /// Triangles.
    pub triangles: Vec<[u32; 3]>,
    /// Blocks in the mesh.
    pub blocks: usize,
    /// The frame of the positions (the blocks' `frame_id`: `world`, or `odom` for a map fused
    /// at the VIO's camera poses; `world` where a block has none).
    pub frame_id: String,
}

/// Collects the mesh of a log written by `chiro run`.
pub fn mesh_from_log(path: &std::path::Path) -> Result<LogMesh, crate::log::LogError> {
    let mut blocks: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    for m in crate::log::read_messages(path)?.iter().filter(|m| m.topic == MESH_TOPIC) {
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(&m.data) else { continue };
        for d in v["deletions"].as_array().into_iter().flatten() {
            if let Some(id) = d["id"].as_str() {
                blocks.remove(id);
            }
        }
        for e in v["entities"].as_array().into_iter().flatten() {
            if let Some(id) = e["id"].as_str() {
                blocks.insert(id.to_owned(), e.clone());
            }
        }
    }
    let mut mesh = LogMesh { blocks: blocks.len(), frame_id: "world".to_owned(), ..Default::default() };
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0) as f32;
    for e in blocks.values() {
        if let Some(frame) = e["frame_id"].as_str().filter(|f| !f.is_empty()) {
            frame.clone_into(&mut mesh.frame_id);
        }
        for tri in e["triangles"].as_array().into_iter().flatten() {
            let base = u32::try_from(mesh.positions.len()).unwrap_or(u32::MAX);
            let points = tri["points"].as_array().cloned().unwrap_or_default();
            let colors = tri["colors"].as_array().cloned().unwrap_or_default();
            for (i, p) in points.iter().enumerate() {
                mesh.positions.push([f(&p["x"]), f(&p["y"]), f(&p["z"])]);
                let c = colors.get(i);
                let ch = |k: &str| c.map_or(128, |c| (f(&c[k]).clamp(0.0, 1.0) * 255.0).round() as u8);
                mesh.colors.push([ch("r"), ch("g"), ch("b")]);
            }
            let idx: Vec<u32> =
                tri["indices"].as_array().into_iter().flatten().filter_map(|i| i.as_u64()).map(|i| i as u32).collect();
            for t in idx.chunks_exact(3) {
                if t.iter().all(|&i| (i as usize) < points.len()) {
                    mesh.triangles.push([base + t[0], base + t[1], base + t[2]]);
                }
            }
        }
    }
    Ok(mesh)
}

/// The last `/tf` transform `parent → child` of a log (`parent_from_child`), e.g. the
/// estimator's `world → odom` in a VIO run with GNSS; `None` if there is none. Undecodable
/// `/tf` messages and non-finite transforms are skipped.
pub fn last_tf_from_log(
    path: &std::path::Path,
    parent: &str,
    child: &str,
) -> Result<Option<Isometry3<f64>>, crate::log::LogError> {
    let mut last = None;
    for m in crate::log::read_messages(path)?.iter().filter(|m| m.topic == topics::TF) {
        let Ok(tf) = wire::decode::<wire::TfMessage>(&m.data) else { continue };
        for t in tf.transforms.iter().filter(|t| t.header.frame_id == parent && t.child_frame_id == child) {
            let (p, r) = (&t.translation, &t.rotation);
            let q = NQuaternion::new(r.w, r.x, r.y, r.z);
            if [p.x, p.y, p.z, r.x, r.y, r.z, r.w].iter().all(|v| v.is_finite()) && q.norm() > 0.5 {
                last = Some(t.isometry());
            }
        }
    }
    Ok(last)
}

impl LogMesh {
    /// The mesh moved by `to_from_mesh` into frame `to`.
    pub fn transformed(mut self, to_from_mesh: &Isometry3<f64>, to: &str) -> Self {
        for p in &mut self.positions {
            let v = to_from_mesh * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            *p = [v.x as f32, v.y as f32, v.z as f32];
        }
        to.clone_into(&mut self.frame_id);
        self
    }

    /// Writes binary little-endian PLY with vertex colors.
    pub fn write_ply(&self, out: &mut impl std::io::Write) -> std::io::Result<()> {
        write!(
            out,
            "ply\nformat binary_little_endian 1.0\ncomment chiro mesh\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar uint vertex_indices\nend_header\n",
            self.positions.len(),
            self.triangles.len()
        )?;
        for (p, c) in self.positions.iter().zip(&self.colors) {
            for x in p {
                out.write_all(&x.to_le_bytes())?;
            }
            out.write_all(c)?;
        }
        for t in &self.triangles {
            out.write_all(&[3])?;
            for i in t {
                out.write_all(&i.to_le_bytes())?;
            }
        }
        Ok(())
    }
}

/// [`scene_update_json_in`] frame `world` (kept for `chiro demo`'s log writer).
pub fn scene_update_json(id: &str, stamp_ns: u64, mesh: Option<&chiro_tsdf::BlockMesh>) -> serde_json::Value {
    scene_update_json_in(id, "world", stamp_ns, mesh)
}

/// One TSDF block's mesh as a Foxglove `SceneUpdate` (JSON) in frame `frame_id` (that of the
/// poses the map was fused at) at `stamp_ns`: an entity `id` with a triangle list and
/// per-vertex colors, or the entity's deletion when `mesh` is `None` or empty. What the TSDF
/// stage publishes on [`MESH_TOPIC`] and [`mesh_from_log`] reads.
pub fn scene_update_json_in(
    id: &str,
    frame_id: &str,
    stamp_ns: u64,
    mesh: Option<&chiro_tsdf::BlockMesh>,
) -> serde_json::Value {
    let (sec, nsec) = (stamp_ns / 1_000_000_000, stamp_ns % 1_000_000_000);
    match mesh.filter(|m| !m.is_empty()) {
        Some(m) => {
            let points: Vec<_> =
                m.positions.iter().map(|p| serde_json::json!({"x": p[0], "y": p[1], "z": p[2]})).collect();
            let colors: Vec<_> = m
                .colors
                .iter()
                .map(|c| {
                    serde_json::json!({"r": f32::from(c[0]) / 255.0, "g": f32::from(c[1]) / 255.0,
                        "b": f32::from(c[2]) / 255.0, "a": 1.0})
                })
                .collect();
            let indices: Vec<u32> = m.triangles.iter().flatten().copied().collect();
            serde_json::json!({
                "deletions": [],
                "entities": [{
                    "timestamp": {"sec": sec, "nsec": nsec}, "frame_id": frame_id, "id": id,
                    "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false, "metadata": [],
                    "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
                    "texts": [], "models": [],
                    "triangles": [{
                        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                        "points": points, "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                        "colors": colors, "indices": indices,
                    }],
                }],
            })
        }
        None => serde_json::json!({
            "deletions": [{"timestamp": {"sec": sec, "nsec": nsec}, "type": 0, "id": id}],
            "entities": [],
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Header;

    /// The mesh entities' frames after fusing one frame of a flat wall 2 m ahead at a pose in
    /// `pose_frame`.
    fn mesh_frames(pose_frame: &str) -> std::collections::BTreeSet<String> {
        let mut stage = TsdfStage::new(&TsdfStageConfig::default(), topics::GROUND_TRUTH_POSE).unwrap();
        let (w, h) = (32u32, 24u32);
        let info = CameraInfoMsg {
            header: Header::new(Stamp::ZERO, "camera"),
            width: w,
            height: h,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [20.0, 0.0, 16.0, 0.0, 20.0, 12.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        let depth: Vec<u8> = (0..w * h).flat_map(|_| 2000u16.to_le_bytes()).collect();
        let img = ImageMsg {
            header: Header::new(Stamp::ZERO, "camera"),
            width: w,
            height: h,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: 2 * w,
            data: &depth,
        };
        let pose = wire::PoseStampedMsg { header: Header::new(Stamp::ZERO, pose_frame), ..Default::default() };
        let pose = wire::PoseStampedMsg { orientation: wire::Quaternion { w: 1.0, ..pose.orientation }, ..pose };
        let mut out = Vec::new();
        for e in [
            Envelope::ros(topics::COLOR_INFO, 1, &info),
            Envelope::ros(topics::DEPTH, 1, &img),
            Envelope::ros(topics::GROUND_TRUTH_POSE, 1, &pose),
        ] {
            stage.process(&e, &mut out).unwrap();
        }
        assert_eq!(stage.frames_integrated, 1);
        out.iter()
            .filter(|e| &*e.topic == MESH_TOPIC)
            .flat_map(|e| {
                let v: serde_json::Value = serde_json::from_slice(&e.data).unwrap();
                v["entities"].as_array().cloned().unwrap_or_default()
            })
            .map(|e| e["frame_id"].as_str().unwrap().to_owned())
            .collect()
    }

    #[test]
    fn the_mesh_is_in_the_frame_of_the_poses_fused() {
        assert_eq!(mesh_frames("odom").into_iter().collect::<Vec<_>>(), ["odom"]);
        assert_eq!(mesh_frames("world").into_iter().collect::<Vec<_>>(), ["world"]);
        assert_eq!(mesh_frames("").into_iter().collect::<Vec<_>>(), ["world"]);
    }

    #[test]
    fn a_delta_without_a_frame_reads_as_world() {
        let mut graph = SceneGraph::new();
        let changes = graph.drain_changes();
        let d = HsgDelta::of(&graph, &changes, 0, 5, "odom");
        assert_eq!(d.frame_id, "odom");
        let mut v = serde_json::to_value(&d).unwrap();
        v.as_object_mut().unwrap().remove("frame_id");
        let old: HsgDelta = serde_json::from_value(v).unwrap();
        assert_eq!(old.frame_id, "world");
    }
}
