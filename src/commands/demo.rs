use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(short, long, default_value = "out/demo")]
    pub output: PathBuf,
}

pub fn run(_args: DemoArgs) -> anyhow::Result<()> {
    Err(super::not_built("demo", "the whole system, issue 10"))
}
