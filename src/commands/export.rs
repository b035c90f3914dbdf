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

pub fn run(_args: ExportArgs) -> anyhow::Result<()> {
    Err(super::not_built("export", "MCAP export, issue 8"))
}
