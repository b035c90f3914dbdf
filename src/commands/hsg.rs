use std::path::PathBuf;

use clap::{Args, Subcommand};

#[derive(Debug, Args)]
pub struct HsgArgs {
    #[command(subcommand)]
    pub tool: HsgTool,
}

#[derive(Debug, Subcommand)]
pub enum HsgTool {
    /// Convert a scene graph: chiro JSON, Spark-DSG JSON, Matterport3D .house (by extension
    /// and content).
    Convert {
        /// Input file.
        input: PathBuf,
        /// Output file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

pub fn run(_args: HsgArgs) -> anyhow::Result<()> {
    Err(super::not_built("hsg", "the scene graph, issue 7"))
}
