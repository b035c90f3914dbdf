use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};

#[derive(Debug, Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    pub what: ExportWhat,
}

/// Trajectory file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TrajectoryFormat {
    /// TUM: `time tx ty tz qx qy qz qw` (what evo reads).
    Tum,
    /// CSV `time,lat_deg,lon_deg,height_m` for GNSS-anchored runs: `/chiro/pose` in the ENU frame
    /// of `/chiro/enu_origin`, or else the `/fix` NavSatFix fixes.
    Llh,
}

#[derive(Debug, Subcommand)]
pub enum ExportWhat {
    /// The estimated trajectory.
    Trajectory {
        /// Output log of `chiro run`.
        log: PathBuf,
        /// File format.
        #[arg(long, value_enum, default_value_t = TrajectoryFormat::Tum)]
        format: TrajectoryFormat,
        /// The `geometry_msgs/PoseStamped` topic to export (`tum` only; `llh` reads
        /// `/chiro/pose`), e.g. `/chiro/ldmf/pose` in a `chiro demo` log.
        #[arg(long, default_value = "/chiro/pose")]
        topic: String,
        /// `tum`: put every pose in this frame, moving those logged in another one by the log's
        /// last `/tf` transform from this frame to theirs: `--frame world` for a VIO run with
        /// GNSS, whose poses are in `odom` until the GNSS–VI alignment's first fit (moved by
        /// its last `world → odom`, as `export mesh --frame world` moves the map). Default: as
        /// logged; a log whose poses are in more than one frame is then refused.
        #[arg(long)]
        frame: Option<String>,
        /// Output file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// The semantic mesh as PLY (labels as colors).
    Mesh {
        /// Output log of `chiro run`.
        log: PathBuf,
        /// Output PLY file.
        #[arg(short, long)]
        output: PathBuf,
        /// Move the mesh into this frame by the log's last `/tf` transform from it to the
        /// mesh's frame, e.g. `--frame world` for a map fused in the VIO's `odom` frame (by the
        /// estimator's last `world → odom`). Default: the frame the mesh was fused in.
        #[arg(long)]
        frame: Option<String>,
    },
    /// The last scene graph (`/chiro/hsg`) as chiro HSG JSON.
    Hsg {
        /// Output log of `chiro run`.
        log: PathBuf,
        /// Output JSON file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Label images (`/chiro/labels`, mono8) as 8-bit PNGs `labels-NNNNNN.png`.
    Labels {
        /// Output log of `chiro run`.
        log: PathBuf,
        /// Output folder.
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    use std::io::Write;

    use chiro_runtime::import::topics;
    use chiro_runtime::wire::{self, PoseStampedMsg};
    match args.what {
        ExportWhat::Trajectory { log, format: TrajectoryFormat::Tum, topic, frame, output } => {
            let mut poses: Vec<PoseStampedMsg> = Vec::new();
            // The channel's type decides how it reads (PoseStamped, PoseWithCovarianceStamped,
            // Odometry); any other type is refused, naming it.
            for m in chiro_runtime::log::read_messages(&log)?.iter().filter(|m| m.topic == topic) {
                let pose = wire::pose_from(&topic, m.schema_name.as_deref(), &m.data);
                poses.push(pose.with_context(|| format!("{}: a {topic} message", log.display()))?);
            }
            anyhow::ensure!(!poses.is_empty(), "{}: no {topic} messages", log.display());
            let frames: std::collections::BTreeSet<String> = poses.iter().map(|p| p.header.frame_id.clone()).collect();
            // Per logged frame: the transform into the output frame (identity for the output frame).
            let mut moves: std::collections::BTreeMap<String, nalgebra::Isometry3<f64>> = Default::default();
            match &frame {
                None => anyhow::ensure!(
                    frames.len() == 1,
                    "{}: {topic} is in frames {frames:?}; choose one with --frame (e.g. --frame world)",
                    log.display()
                ),
                Some(to) => {
                    for f in frames.iter().filter(|f| *f != to) {
                        let t = chiro_runtime::tsdf_stage::last_tf_from_log(&log, to, f)?.with_context(|| {
                            format!("{}: no /tf {to} -> {f} to move the {f} poses with", log.display())
                        })?;
                        moves.insert(f.clone(), t);
                    }
                }
            }
            let mut out = std::io::BufWriter::new(std::fs::File::create(&output)?);
            for p in &poses {
                let (t, mut x) = (p.header.stamp().as_secs_f64(), p.isometry());
                if let Some(m) = moves.get(&p.header.frame_id) {
                    x = m * x;
                }
                let (v, r) = (x.translation.vector, x.rotation);
                writeln!(out, "{t:.9} {} {} {} {} {} {} {}", v.x, v.y, v.z, r.i, r.j, r.k, r.w)?;
            }
            out.flush()?;
            let moved: usize = poses.iter().filter(|p| moves.contains_key(&p.header.frame_id)).count();
            println!(
                "wrote {} poses to {} (frame {}; {moved} moved into it)",
                poses.len(),
                output.display(),
                frame.as_deref().unwrap_or_else(|| frames.first().map_or("?", String::as_str))
            );
            Ok(())
        }
        ExportWhat::Trajectory { log, format: TrajectoryFormat::Llh, output, .. } => {
            let (source, rows) = chiro_runtime::export::trajectory_llh(&log)?;
            let mut out = std::io::BufWriter::new(std::fs::File::create(&output)?);
            chiro_runtime::export::write_llh_csv(&rows, &mut out)?;
            out.flush()?;
            let from = match source {
                chiro_runtime::export::LlhSource::PosesAtEnuOrigin => {
                    format!("{} at {}", topics::POSE, topics::ENU_ORIGIN)
                }
                chiro_runtime::export::LlhSource::Fixes => format!("the {} fixes", topics::FIX),
            };
            println!("wrote {} rows from {from} to {}", rows.len(), output.display());
            Ok(())
        }
        ExportWhat::Mesh { log, output, frame } => {
            let mut mesh = chiro_runtime::tsdf_stage::mesh_from_log(&log)?;
            anyhow::ensure!(
                mesh.blocks > 0,
                "{}: no mesh blocks on {}",
                log.display(),
                chiro_runtime::tsdf_stage::MESH_TOPIC
            );
            if let Some(to) = frame.filter(|f| *f != mesh.frame_id) {
                let Some(t) = chiro_runtime::tsdf_stage::last_tf_from_log(&log, &to, &mesh.frame_id)? else {
                    anyhow::bail!(
                        "{}: the mesh is in `{}` and the log has no {} transform `{to} → {}`",
                        log.display(),
                        mesh.frame_id,
                        topics::TF,
                        mesh.frame_id
                    );
                };
                mesh = mesh.transformed(&t, &to);
            }
            let mut out = std::io::BufWriter::new(std::fs::File::create(&output)?);
            mesh.write_ply(&mut out)?;
            out.flush()?;
            println!(
                "wrote {} ({} blocks, {} vertices, {} triangles, frame {})",
                output.display(),
                mesh.blocks,
                mesh.positions.len(),
                mesh.triangles.len(),
                mesh.frame_id
            );
            Ok(())
        }
        ExportWhat::Hsg { log, output } => {
            let (graph, n) = chiro_runtime::export::last_scene_graph(&log)?;
            std::fs::write(&output, &graph)?;
            println!("wrote the last of {n} scene graphs ({} B) to {}", graph.len(), output.display());
            Ok(())
        }
        ExportWhat::Labels { log, output } => {
            let n = chiro_runtime::export::label_images(&log, &output)?;
            println!("wrote {n} label images to {}", output.display());
            Ok(())
        }
    }
}
