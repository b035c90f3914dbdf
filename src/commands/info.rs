use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Any MCAP file.
    pub file: PathBuf,
}

/// Prints the summary; a damaged file prints what was read before the damage, then fails.
pub fn run(args: InfoArgs) -> anyhow::Result<()> {
    let mut summary = chiro_runtime::log::summarize(&args.file)?;
    print!("{summary}");
    match summary.damage.take() {
        Some(d) => Err(d.into()),
        None => Ok(()),
    }
}
