//! The TSDF stage: depth (+ color) frames with poses from the configured pose source fused
//! into chiro-tsdf's volume; each changed block's mesh published as a Foxglove `SceneUpdate`
//! (JSON) entity named after the block, so a viewer replaces exactly the blocks that changed.
//!
//! Semantics: with [`TsdfStage::with_labels`] the stage also reads `mono8` class-id images
//! from a log channel (e.g. a simulator's ground-truth labels) and their label map (a
//! `std_msgs/String` of label-map JSON), and fuses each frame's labels as probabilities
//! ([`TRUE_CLASS_PROBABILITY`] on the labelled class), or the segnet stage's `/chiro/labels`
//! (routed to this stage by the pipeline). Once the label map is known a frame waits for its
//! label image too (in `fast`/`realtime` pacing a frame whose labels were dropped is not fused;
//! frames fused before the label map arrived stay without semantics).
//!
//! The scene graph ([`TsdfStage::with_hsg`], the `[hsg]` table): every `period_s` of log time,
//! and once more at the end, chiro-hsg's [`Builder`] runs over the map (an ESDF updated over
//! the map's bounding sphere) and the whole graph goes out as chiro HSG JSON in a
//! `std_msgs/String` on [`topics::HSG`].

use std::collections::BTreeMap;
use std::sync::Arc;

use chiro_hsg::volume::TsdfVolume;
use chiro_hsg::{Builder, BuilderConfig, SceneGraph};
use chiro_tsdf::{Depth, DepthFrame, Esdf, EsdfConfig, MergedIntegrator, Mesher, TsdfConfig, VolumetricMap};
use chiro_types::labels::LabelMap;
use chiro_types::{DepthMm, ImageView, PinholeCamera, ProbabilityView, Rgb8, Stamp, Transform};
use nalgebra::{Isometry3, Point3, Quaternion as NQuaternion, Translation3, UnitQuaternion, Vector3};

use crate::import::topics;
use crate::pipeline::{Envelope, Stage};
use crate::wire::{self, CameraInfoMsg, ImageMsg, PoseStampedMsg, StringMsg};

/// The probability a fused label image gives its pixel's class (the rest shared by the others).
pub const TRUE_CLASS_PROBABILITY: f32 = 0.9;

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

/// Frames older than this many stamps behind the newest are forgotten while they wait for a
/// matching pose or depth image.
const MAX_PENDING: usize = 8;

/// Fuses depth frames and publishes the changed mesh blocks.
pub struct TsdfStage {
    pose_source: String,
    map: VolumetricMap,
    integrator: MergedIntegrator,
    mesher: Mesher,
    camera: Option<PinholeCamera>,
    depth: BTreeMap<u64, Arc<[u8]>>,
    color: BTreeMap<u64, Arc<[u8]>>,
    poses: BTreeMap<u64, Isometry3<f64>>,
    labels_source: Option<(String, String)>,
    labels: BTreeMap<u64, Arc<[u8]>>,
    classes: usize,
    probabilities: Vec<f32>,
    hsg: Option<HsgState>,
    /// Frames fused.
    pub frames_integrated: u64,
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
    pub fn new(cfg: TsdfConfig, pose_source: &str) -> Result<Self, String> {
        let map = VolumetricMap::new(cfg.clone()).map_err(|e| e.to_string())?;
        Ok(TsdfStage {
            pose_source: pose_source.to_owned(),
            map,
            integrator: MergedIntegrator::new(cfg),
            mesher: Mesher::default(),
            camera: None,
            depth: BTreeMap::new(),
            color: BTreeMap::new(),
            poses: BTreeMap::new(),
            labels_source: None,
            labels: BTreeMap::new(),
            classes: 0,
            probabilities: Vec::new(),
            hsg: None,
            frames_integrated: 0,
            graphs_published: 0,
        })
    }

    /// Also fuses `mono8` class-id images from `labels_topic`, with the label map (JSON in a
    /// `std_msgs/String`) from `label_map_topic`.
    pub fn with_labels(mut self, labels_topic: &str, label_map_topic: &str) -> Self {
        self.labels_source = Some((labels_topic.to_owned(), label_map_topic.to_owned()));
        self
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
        self.map = VolumetricMap::with_semantics(self.map.config().clone(), map).map_err(|e| e.to_string())?;
        Ok(())
    }

    /// One-hot-ish planar probabilities from a label image of the depth's size, or `None`.
    fn fill_probabilities(&mut self, t: u64, width: u32, height: u32) -> Result<bool, String> {
        let Some(bytes) = self.labels.get(&t) else { return Ok(false) };
        let l: ImageMsg = wire::decode(bytes).map_err(|e| e.to_string())?;
        let (w, h, step) = (l.width as usize, l.height as usize, l.step as usize);
        if l.width != width || l.height != height || step < w || l.data.len() < step.saturating_mul(h) {
            tracing::warn!("tsdf: label image at {t} ns is {w}x{h} (step {step}), not the depth's {width}x{height}");
            return Ok(false);
        }
        let plane = w * h;
        let classes = self.classes;
        let rest = if classes > 1 { (1.0 - TRUE_CLASS_PROBABILITY) / (classes - 1) as f32 } else { 0.0 };
        self.probabilities.clear();
        self.probabilities.resize(classes * plane, rest);
        for (y, row) in l.data.chunks(step).take(h).enumerate() {
            for (x, &label) in row.iter().take(w).enumerate() {
                if let Some(p) = self.probabilities.get_mut(usize::from(label) * plane + y * w + x) {
                    *p = TRUE_CLASS_PROBABILITY;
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
        h.esdf.update(self.map.tsdf(), &center, (hi - lo).norm() / 2.0);
        let volume = TsdfVolume::new(&self.map, &h.esdf);
        let stamp = Stamp::from_nanos(i64::try_from(t).unwrap_or(i64::MAX));
        h.builder.update(&mut h.graph, &volume, stamp).map_err(|e| format!("scene graph: {e}"))?;
        h.graph.drain_changes();
        let json = chiro_hsg::io::to_string(&h.graph, chiro_hsg::io::Format::Chiro).map_err(|e| e.to_string())?;
        out.push(Envelope::ros(topics::HSG, t, &StringMsg { data: json }));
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

    fn try_integrate(&mut self, t: u64, out: &mut Vec<Envelope>) -> Result<(), String> {
        let (Some(depth_bytes), Some(pose), Some(camera)) = (self.depth.get(&t), self.poses.get(&t), self.camera)
        else {
            return Ok(());
        };
        let (depth_bytes, pose) = (depth_bytes.clone(), *pose);
        if self.map.label_map().is_some() && !self.labels.contains_key(&t) {
            return Ok(());
        }
        let d: ImageMsg = wire::decode(&depth_bytes).map_err(|e| e.to_string())?;
        let depth = ImageView::<DepthMm>::from_ros(d.width, d.height, &d.encoding, d.is_bigendian != 0, d.step, d.data)
            .map_err(|e| format!("depth: {e}"))?;
        let have_probabilities = self.map.label_map().is_some() && self.fill_probabilities(t, d.width, d.height)?;
        let color_msg = match self.color.get(&t) {
            Some(c) => Some(wire::decode::<ImageMsg>(c).map_err(|e| e.to_string())?),
            None => None,
        };
        let color = color_msg
            .as_ref()
            .filter(|c| c.width == d.width && c.height == d.height)
            .and_then(|c| ImageView::<Rgb8>::from_ros(c.width, c.height, &c.encoding, false, c.step, c.data).ok());
        let stamp = Stamp::from_nanos(i64::try_from(t).unwrap_or(i64::MAX));
        let frame =
            DepthFrame { depth: Depth::Mm(depth), color, camera, world_from_camera: Transform::new(pose), stamp };
        let probabilities = if have_probabilities {
            Some(
                ProbabilityView::new(self.classes, d.width, d.height, &self.probabilities)
                    .map_err(|e| e.to_string())?,
            )
        } else {
            None
        };
        self.integrator.integrate(&mut self.map, &frame, probabilities.as_ref()).map_err(|e| e.to_string())?;
        self.frames_integrated += 1;
        let changed = self.mesher.update(self.map.tsdf(), self.map.semantic());
        let (sec, nsec) = (t / 1_000_000_000, t % 1_000_000_000);
        for b in changed {
            let id = format!("block_{}_{}_{}", b.x, b.y, b.z);
            let entity = match self.mesher.mesh(b).filter(|m| !m.is_empty()) {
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
                            "timestamp": {"sec": sec, "nsec": nsec}, "frame_id": "world", "id": id,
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
            };
            let mut e = Envelope::json(MESH_TOPIC, t, &entity);
            e.schema = Some(Arc::new((
                SCENE_UPDATE_SCHEMA.to_owned(),
                "jsonschema".to_owned(),
                br#"{"title":"foxglove.SceneUpdate","type":"object"}"#.to_vec(),
            )));
            out.push(e);
        }
        // Everything at or before this frame has been used or will never match now.
        self.depth = self.depth.split_off(&(t + 1));
        self.color = self.color.split_off(&(t + 1));
        self.poses = self.poses.split_off(&(t + 1));
        self.labels = self.labels.split_off(&(t + 1));
        Ok(())
    }
}

fn keep_recent<V>(m: &mut BTreeMap<u64, V>) {
    while m.len() > MAX_PENDING {
        m.pop_first();
    }
}

impl Stage for TsdfStage {
    fn name(&self) -> &str {
        "tsdf"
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
                let p: PoseStampedMsg = wire::decode(&input.data).map_err(|e| e.to_string())?;
                let q = UnitQuaternion::from_quaternion(NQuaternion::new(
                    p.orientation.w,
                    p.orientation.x,
                    p.orientation.y,
                    p.orientation.z,
                ));
                let iso = Isometry3::from_parts(Translation3::new(p.position.x, p.position.y, p.position.z), q);
                self.poses.insert(t, iso);
                keep_recent(&mut self.poses);
            }
            _ => return Ok(()),
        }
        self.try_integrate(t, out)?;
        self.maybe_build_graph(t, out)
    }
    fn stop(&mut self, out: &mut Vec<Envelope>) -> Result<(), String> {
        match &self.hsg {
            Some(h) if self.frames_integrated > h.frames_at_last_build || self.graphs_published == 0 => {
                let t = h.last_t;
                self.build_graph(t, out)
            }
            _ => Ok(()),
        }
    }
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
    let mut mesh = LogMesh { blocks: blocks.len(), ..Default::default() };
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0) as f32;
    for e in blocks.values() {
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

impl LogMesh {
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
