use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Output MCAP log.
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(_args: RecordArgs) -> anyhow::Result<()> {
    Err(super::not_built("record", "the iceoryx2 pipeline, issue 8"))
}
