use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Any MCAP file, or a rosbag2 directory (`metadata.yaml` and its `.mcap`).
    pub file: PathBuf,
}

/// Prints the summary; a damaged file prints what was read before the damage, then fails.
pub fn run(args: InfoArgs) -> anyhow::Result<()> {
    let file = chiro_runtime::log::resolve_input(&args.file)?;
    let mut summary = chiro_runtime::log::summarize(&file)?;
    print!("{summary}");
    match summary.damage.take() {
        Some(d) => Err(d.into()),
        None => Ok(()),
    }
}
