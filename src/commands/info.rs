use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Any MCAP file.
    pub file: PathBuf,
}

pub fn run(_args: InfoArgs) -> anyhow::Result<()> {
    Err(super::not_built("info", "MCAP support, issue 8"))
}
