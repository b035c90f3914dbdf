use std::path::PathBuf;

use clap::{Args, Subcommand};

#[derive(Debug, Args)]
pub struct GnssArgs {
    #[command(subcommand)]
    pub tool: GnssTool,
}

#[derive(Debug, Subcommand)]
pub enum GnssTool {
    /// Single-point positioning (pseudorange least squares) per epoch, written as CSV
    /// `time,x_m,y_m,z_m,lat_deg,lon_deg,height_m,clock_bias_m,num_sats,pdop`.
    Spp {
        /// RINEX observation file.
        #[arg(long, requires = "nav", conflicts_with = "ubx")]
        obs: Option<PathBuf>,
        /// RINEX navigation file.
        #[arg(long)]
        nav: Option<PathBuf>,
        /// u-blox UBX log (RXM-RAWX + RXM-SFRBX) instead of RINEX.
        #[arg(long)]
        ubx: Option<PathBuf>,
        /// Elevation mask in degrees.
        #[arg(long, default_value_t = 10.0)]
        elevation_mask_deg: f64,
        /// Output CSV.
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn run(_args: GnssArgs) -> anyhow::Result<()> {
    Err(super::not_built("gnss", "raw GNSS, issue 4"))
}
