use std::path::PathBuf;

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
        ExportWhat::Trajectory { log, format: TrajectoryFormat::Tum, topic, output } => {
            let mut out = std::io::BufWriter::new(std::fs::File::create(&output)?);
            let mut n = 0;
            for m in chiro_runtime::log::read_messages(&log)?.iter().filter(|m| m.topic == topic) {
                let p: PoseStampedMsg = wire::decode(&m.data)?;
                let (t, q) = (p.header.stamp().as_secs_f64(), p.orientation);
                writeln!(
                    out,
                    "{t:.9} {} {} {} {} {} {} {}",
                    p.position.x, p.position.y, p.position.z, q.x, q.y, q.z, q.w
                )?;
                n += 1;
            }
            out.flush()?;
            anyhow::ensure!(n > 0, "{}: no {topic} messages", log.display());
            println!("wrote {n} poses to {}", output.display());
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
