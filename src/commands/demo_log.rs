//! `chiro demo`'s output MCAP (`demo.mcap`): the simulated inputs passed through exactly as
//! `chiro sim -o` writes them, plus what the pipeline made, on the topics `chiro run` uses, so
//! that `chiro info`, `chiro export` and Foxglove read it like any output log:
//!
//! - `/chiro/pose` (`geometry_msgs/PoseStamped`, world ← body) and `/tf` per VIO keyframe (the
//!   map's estimator; frame `odom` if the GNSS–VI alignment never fitted), `/chiro/ldmf/pose`
//!   per LDMF window keyframe;
//! - `/chiro/labels` (`sensor_msgs/Image` mono8) per frame, with `/chiro/label_map` once;
//! - `/chiro/mesh` (`foxglove.SceneUpdate` JSON, one entity per TSDF block) at the end;
//! - `/chiro/hsg` (chiro HSG JSON) at the end;
//! - `report.md` as an attachment.

use std::path::{Path, PathBuf};

use anyhow::Context;
use chiro_hsg::SceneGraph;
use chiro_runtime::import::topics;
use chiro_runtime::tsdf_stage::{MESH_TOPIC, SCENE_UPDATE_SCHEMA, SCENE_UPDATE_SCHEMA_TEXT};
use chiro_runtime::wire::{Header, ImageMsg, PoseStampedMsg, StringMsg, TfMessage, TransformStampedMsg};
use chiro_sim::{SimSample, Simulation};
use chiro_tsdf::Mesher;
use chiro_types::Stamp;
use nalgebra::{UnitQuaternion, Vector3};

use crate::commands::sim::{Documents, McapExport, log_time_ns, quat, v3};

/// Message counts written, for the report.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct LogCounts {
    pub poses: usize,
    pub label_images: usize,
    pub mesh_blocks: usize,
}

/// Where the map's mesh blocks are.
#[derive(Debug, Clone, Copy)]
pub(crate) enum MeshFrame {
    /// Already in the world frame.
    World,
    /// In the map frame; this `world_from_map` moves them into the world.
    Moved(nalgebra::Isometry3<f64>),
    /// In the VIO's odometry frame, with no way into the world (frame `odom`).
    Odom,
}

pub(crate) struct DemoLog {
    export: McapExport,
    path: PathBuf,
    mesh_channel: Option<u16>,
    counts: LogCounts,
}

impl DemoLog {
    /// Opens `path` and writes the simulation's documents and static transforms (as `chiro sim -o`).
    pub(crate) fn create(path: &Path, sim: &Simulation) -> anyhow::Result<DemoLog> {
        let docs = Documents::new(sim)?;
        let mut export = McapExport::create(path, sim, &docs)?;
        let t0 = log_time_ns(sim.start_stamp())?;
        export
            .writer
            .write_ros(topics::LABEL_MAP, t0, &StringMsg { data: sim.label_map().to_json_string() })
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(DemoLog { export, path: path.to_owned(), mesh_channel: None, counts: LogCounts::default() })
    }

    /// The input sample, passed through.
    pub(crate) fn input(&mut self, sample: &SimSample) -> anyhow::Result<()> {
        self.export.sample(sample)
    }

    /// An estimated body pose (`frame` ← body) at `stamp` on `topic`; on `/chiro/pose` also
    /// `/tf` (`frame` → body), counted.
    pub(crate) fn pose(
        &mut self,
        topic: &str,
        frame: &str,
        stamp: Stamp,
        p: &Vector3<f64>,
        q: &UnitQuaternion<f64>,
    ) -> anyhow::Result<()> {
        let t = log_time_ns(stamp)?;
        let w = &mut self.export.writer;
        let ctx = || format!("writing {}", self.path.display());
        w.write_ros(
            topic,
            t,
            &PoseStampedMsg { header: Header::new(stamp, frame), position: v3(p), orientation: quat(q) },
        )
        .with_context(ctx)?;
        if topic == topics::POSE {
            let tf = TransformStampedMsg {
                header: Header::new(stamp, frame),
                child_frame_id: "body".into(),
                translation: v3(p),
                rotation: quat(q),
            };
            w.write_ros(topics::TF, t, &TfMessage { transforms: vec![tf] }).with_context(ctx)?;
            self.counts.poses += 1;
        }
        Ok(())
    }

    /// A label image (class ids, row-major `width × height`).
    pub(crate) fn labels(&mut self, stamp: Stamp, width: u32, height: u32, labels: &[u8]) -> anyhow::Result<()> {
        let msg = ImageMsg {
            header: Header::new(stamp, "camera"),
            height,
            width,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: width,
            data: labels,
        };
        self.export
            .writer
            .write_ros(topics::LABELS, log_time_ns(stamp)?, &msg)
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.counts.label_images += 1;
        Ok(())
    }

    /// The mesh (one `SceneUpdate` per block, its vertices in the world as `frame` says), the
    /// scene graph and the report, then the summary and index; returns the counts.
    pub(crate) fn finish(
        mut self,
        stamp: Stamp,
        mesher: &Mesher,
        frame: MeshFrame,
        graph: &SceneGraph,
        report: &str,
    ) -> anyhow::Result<LogCounts> {
        let t = log_time_ns(stamp)?;
        let path = self.path.clone();
        let ctx = || format!("writing {}", path.display());
        let channel = match self.mesh_channel {
            Some(c) => c,
            None => {
                let c = self
                    .export
                    .writer
                    .channel(
                        MESH_TOPIC,
                        "json",
                        Some((SCENE_UPDATE_SCHEMA, "jsonschema", SCENE_UPDATE_SCHEMA_TEXT.as_bytes())),
                    )
                    .with_context(ctx)?;
                self.mesh_channel = Some(c);
                c
            }
        };
        for (b, m) in mesher.meshes() {
            if m.is_empty() {
                continue;
            }
            let id = format!("block_{}_{}_{}", b.x, b.y, b.z);
            let json = match frame {
                MeshFrame::World => chiro_runtime::tsdf_stage::scene_update_json(&id, t, Some(m)),
                MeshFrame::Moved(w) => {
                    chiro_runtime::tsdf_stage::scene_update_json(&id, t, Some(&super::moved_mesh(m, &w)))
                }
                MeshFrame::Odom => chiro_runtime::tsdf_stage::scene_update_json_in(&id, "odom", t, Some(m)),
            };
            self.export.writer.write(channel, t, json.to_string().as_bytes()).with_context(ctx)?;
            self.counts.mesh_blocks += 1;
        }
        self.export
            .writer
            .write_ros(topics::HSG, t, &StringMsg { data: chiro_hsg::io::chiro::to_string(graph) })
            .with_context(ctx)?;
        self.export.writer.flush().with_context(ctx)?;
        self.export.writer.attach("report.md", "text/markdown", t, report.as_bytes()).with_context(ctx)?;
        self.export.finish()?;
        Ok(self.counts)
    }
}
