//! The TSDF stage: depth (+ color) frames with poses from the configured pose source fused
//! into chiro-tsdf's volume; each changed block's mesh published as a Foxglove `SceneUpdate`
//! (JSON) entity named after the block, so a viewer replaces exactly the blocks that changed.

use std::collections::BTreeMap;
use std::sync::Arc;

use chiro_tsdf::{Depth, DepthFrame, MergedIntegrator, Mesher, TsdfConfig, VolumetricMap};
use chiro_types::{DepthMm, ImageView, PinholeCamera, Rgb8, Stamp, Transform};
use nalgebra::{Isometry3, Quaternion as NQuaternion, Translation3, UnitQuaternion};

use crate::import::topics;
use crate::pipeline::{Envelope, Stage};
use crate::wire::{self, CameraInfoMsg, ImageMsg, PoseStampedMsg};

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
    /// Frames fused.
    pub frames_integrated: u64,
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
            frames_integrated: 0,
        })
    }

    fn try_integrate(&mut self, t: u64, out: &mut Vec<Envelope>) -> Result<(), String> {
        let (Some(depth_bytes), Some(pose), Some(camera)) = (self.depth.get(&t), self.poses.get(&t), self.camera)
        else {
            return Ok(());
        };
        let d: ImageMsg = wire::decode(depth_bytes).map_err(|e| e.to_string())?;
        let depth = ImageView::<DepthMm>::from_ros(d.width, d.height, &d.encoding, d.is_bigendian != 0, d.step, d.data)
            .map_err(|e| format!("depth: {e}"))?;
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
            DepthFrame { depth: Depth::Mm(depth), color, camera, world_from_camera: Transform::new(*pose), stamp };
        self.integrator.integrate(&mut self.map, &frame, None).map_err(|e| e.to_string())?;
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
        topic == topics::DEPTH || topic == topics::COLOR || topic == topics::COLOR_INFO || topic == self.pose_source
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
        self.try_integrate(t, out)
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
