use std::path::PathBuf;

use clap::{Args, Subcommand};

#[derive(Debug, Args)]
pub struct ImportArgs {
    #[command(subcommand)]
    pub source: ImportSource,
}

#[derive(Debug, Subcommand)]
pub enum ImportSource {
    /// A 7-Scenes/TUM-style folder: frame-N.color.*, frame-N.depth.png, frame-N.pose.txt.
    RgbdFolder {
        /// The folder.
        dir: PathBuf,
        /// Output MCAP log.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// A u-blox UBX log with an IMU CSV (the u-blox walk's files).
    Ublox {
        /// Raw UBX bytes (RXM-RAWX, RXM-SFRBX, NAV-PVT).
        #[arg(long)]
        ubx: PathBuf,
        /// IMU CSV.
        #[arg(long)]
        imu: Option<PathBuf>,
        /// Output MCAP log.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// GTSAM's KITTI example files (IMU + GPS).
    KittiGtsam {
        /// KittiEquivBiasedImu.txt.
        #[arg(long)]
        imu: PathBuf,
        /// KittiGps_converted.txt.
        #[arg(long)]
        gps: PathBuf,
        /// Output MCAP log.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// RINEX observation and navigation files.
    Rinex {
        /// Observation file.
        #[arg(long)]
        obs: PathBuf,
        /// Navigation file.
        #[arg(long)]
        nav: PathBuf,
        /// Output MCAP log.
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn run(_args: ImportArgs) -> anyhow::Result<()> {
    Err(super::not_built("import", "MCAP import, issue 8"))
}
