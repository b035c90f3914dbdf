use std::path::PathBuf;

use clap::Args;

use super::run::Pace;

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// MCAP log to publish into the iceoryx2 services.
    pub log: PathBuf,
    /// Pacing of the log.
    #[arg(long, value_enum, default_value_t = Pace::Realtime)]
    pub pace: Pace,
    /// Start this many seconds into the log.
    #[arg(long, default_value_t = 0.0)]
    pub seek_s: f64,
    /// Start again at the end.
    #[arg(long = "loop")]
    pub looping: bool,
}

pub fn run(_args: ReplayArgs) -> anyhow::Result<()> {
    Err(super::not_built("replay", "the iceoryx2 pipeline, issue 8"))
}
