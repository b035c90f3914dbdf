use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct SimArgs {
    /// Scenario: two-story-office, apartment, outdoor-to-indoor.
    #[arg(long, default_value = "outdoor-to-indoor")]
    pub scenario: String,
    /// Random seed; the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Flight duration in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Camera resolution, WxH.
    #[arg(long, default_value = "320x240")]
    pub resolution: String,
    /// Output MCAP log.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Also write training images (RGB + labels) to this folder.
    #[arg(long)]
    pub images: Option<PathBuf>,
}

pub fn run(_args: SimArgs) -> anyhow::Result<()> {
    Err(super::not_built("sim", "the simulator, issue 9"))
}
