use std::path::PathBuf;

use clap::{Args, ValueEnum};

/// How a log is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Pace {
    /// At the log's own rate; a stage that falls behind drops the oldest frame.
    Realtime,
    /// As fast as the stages go; drops allowed.
    Fast,
    /// Every message processed, none dropped; byte-identical output (regression mode).
    Lockstep,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Input MCAP log (ROS 2 CDR messages and/or raw UBX).
    pub log: Option<PathBuf>,
    /// Output MCAP log: inputs passed through plus poses, labels, mesh, scene graph, diagnostics.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Configuration file (TOML, one table per crate); defaults apply to absent fields.
    #[arg(short, long)]
    pub config: Option<PathBuf>,
    /// Pacing of the log.
    #[arg(long, value_enum, default_value_t = Pace::Fast)]
    pub pace: Pace,
    /// Print the effective configuration and exit.
    #[arg(long)]
    pub print_config: bool,
}

pub fn run(_args: RunArgs) -> anyhow::Result<()> {
    Err(super::not_built("run", "the pipeline, issue 8"))
}
