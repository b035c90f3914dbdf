use std::path::PathBuf;

use clap::{Args, ValueEnum};

/// A pipeline stage that can run as its own process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Stage {
    /// Reads a log (`--log`) and publishes into the services (same as `chiro replay`).
    Source,
    /// Trajectory and /tf from the configured pose_source channel.
    Pose,
    /// LDMF state estimation.
    Estimator,
    /// BatNet segmentation.
    Segnet,
    /// Semantic TSDF and meshing.
    Tsdf,
    /// Hierarchical scene graph.
    Hsg,
    /// Writes the services into an MCAP log (`-o`; same as `chiro record`).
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
    /// Input log (source stage).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Output log (recorder stage).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Service name prefix (run several pipelines side by side).
    #[arg(long, default_value = "chiro")]
    pub prefix: String,
}

pub fn run(args: NodeArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let cfg = match &args.config {
        Some(path) => chiro_runtime::config::Config::load(path)?,
        None => chiro_runtime::config::Config::default(),
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let e = |e: Box<dyn std::error::Error + Send + Sync>| anyhow::anyhow!(e);
    match args.stage {
        Stage::Source => {
            let log = args.log.context("the source stage needs --log LOG.mcap")?;
            let n = chiro_runtime::ipc::replay(&log, &args.prefix, true, 0.0, false, &cfg.runtime.topics, &stop)
                .map_err(e)?;
            println!("published {n} messages");
        }
        Stage::Recorder => {
            let out = args.output.context("the recorder stage needs -o OUT.mcap")?;
            let report = chiro_runtime::ipc::record(&out, &args.prefix, cfg.runtime.chunk_bytes, &stop).map_err(e)?;
            super::record::print_summary(&report, &out);
        }
        Stage::Pose => {
            let stage = Box::new(chiro_runtime::pipeline::PoseStage::new(&cfg.runtime.pose_source));
            let st = chiro_runtime::ipc::run_node(stage, &args.prefix, &stop).map_err(e)?;
            println!("stage {}: {} processed, {} emitted", st.stage, st.processed, st.emitted);
        }
        Stage::Estimator | Stage::Segnet | Stage::Tsdf | Stage::Hsg => {
            return Err(super::not_built("node", "this stage as a pipeline stage, issue 8"));
        }
    }
    Ok(())
}
