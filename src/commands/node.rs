use std::path::PathBuf;

use clap::{Args, ValueEnum};

/// A pipeline stage that can run as its own process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Stage {
    /// Reads a log or sensors and publishes into the services.
    Source,
    /// LDMF state estimation.
    Estimator,
    /// BatNet segmentation.
    Segnet,
    /// Semantic TSDF and meshing.
    Tsdf,
    /// Hierarchical scene graph.
    Hsg,
    /// Writes the services into an MCAP log.
    Recorder,
}

#[derive(Debug, Args)]
pub struct NodeArgs {
    /// The stage to run.
    #[arg(value_enum)]
    pub stage: Stage,
    /// Configuration file (TOML).
    #[arg(short, long)]
    pub config: Option<PathBuf>,
}

pub fn run(_args: NodeArgs) -> anyhow::Result<()> {
    Err(super::not_built("node", "the iceoryx2 pipeline, issue 8"))
}
