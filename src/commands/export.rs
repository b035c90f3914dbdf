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
    /// CSV `time,lat_deg,lon_deg,height_m` for GNSS-anchored runs.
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
    },
    /// The last scene graph as chiro HSG JSON.
    Hsg {
        /// Output log of `chiro run`.
        log: PathBuf,
        /// Output JSON file.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Label images as 8-bit PNGs.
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
        ExportWhat::Trajectory { log, format: TrajectoryFormat::Tum, output } => {
            let mut out = std::io::BufWriter::new(std::fs::File::create(&output)?);
            let mut n = 0;
            for m in chiro_runtime::log::read_messages(&log)?.iter().filter(|m| m.topic == topics::POSE) {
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
            anyhow::ensure!(n > 0, "{}: no {} messages", log.display(), topics::POSE);
            println!("wrote {n} poses to {}", output.display());
            Ok(())
        }
        ExportWhat::Trajectory { format: TrajectoryFormat::Llh, .. } => {
            Err(super::not_built("export trajectory --format llh", "GNSS-anchored poses, issue 8"))
        }
        ExportWhat::Mesh { log, output } => {
            let mesh = chiro_runtime::tsdf_stage::mesh_from_log(&log)?;
            anyhow::ensure!(
                mesh.blocks > 0,
                "{}: no mesh blocks on {}",
                log.display(),
                chiro_runtime::tsdf_stage::MESH_TOPIC
            );
            let mut out = std::io::BufWriter::new(std::fs::File::create(&output)?);
            mesh.write_ply(&mut out)?;
            out.flush()?;
            println!(
                "wrote {} ({} blocks, {} vertices, {} triangles)",
                output.display(),
                mesh.blocks,
                mesh.positions.len(),
                mesh.triangles.len()
            );
            Ok(())
        }
        ExportWhat::Hsg { .. } => Err(super::not_built("export hsg", "the HSG stage in chiro run, issue 8")),
        ExportWhat::Labels { .. } => Err(super::not_built("export labels", "the segnet stage in chiro run, issue 8")),
    }
}
