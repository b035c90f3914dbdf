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
        /// Stamp of frame 0, seconds since the Unix epoch.
        #[arg(long, default_value_t = 0.0)]
        start_time: f64,
        /// Frame rate: frame-N is stamped N / rate-hz seconds after the start.
        #[arg(long, default_value_t = 30.0)]
        rate_hz: f64,
        /// Import only the first frames.
        #[arg(long)]
        max_frames: Option<usize>,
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

pub fn run(args: ImportArgs) -> anyhow::Result<()> {
    use chiro_runtime::import;
    let (report, output) = match args.source {
        ImportSource::RgbdFolder { dir, output, start_time, rate_hz, max_frames } => {
            let opts = import::RgbdOptions { start_time_s: start_time, rate_hz, max_frames };
            (import::rgbd_folder(&dir, &output, opts)?, output)
        }
        ImportSource::Ublox { ubx, imu, output } => (import::ublox(&ubx, imu.as_deref(), &output)?, output),
        ImportSource::KittiGtsam { imu, gps, output } => (import::kitti_gtsam(&imu, &gps, &output)?, output),
        ImportSource::Rinex { obs, nav, output } => (import::rinex(&obs, &nav, &output)?, output),
    };
    println!("wrote {}", output.display());
    for (topic, n) in &report.messages {
        println!("  {topic}: {n} messages");
    }
    Ok(())
}
