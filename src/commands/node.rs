use std::path::PathBuf;

use clap::{Args, ValueEnum};

/// A pipeline stage that can run as its own process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Stage {
    /// Reads a log (`--log`) and publishes into the services (same as `chiro replay`).
    Source,
    /// Trajectory and /tf from the configured pose_source channel.
    Pose,
    /// LDMF state estimation (the `[estimator]` table; its mode must not be off).
    Estimator,
    /// BatNet segmentation (the `[segnet]` table).
    Segnet,
    /// Semantic TSDF and meshing (`[tsdf]`; the scene graph is the hsg stage's).
    Tsdf,
    /// Hierarchical scene graph (`[hsg]`): a TSDF map of its own from the same depth and poses,
    /// publishing only the graph and its deltas.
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
    use chiro_runtime::stages::StageName;
    let cfg = match &args.config {
        Some(path) => chiro_runtime::config::Config::load(path)?,
        None => chiro_runtime::config::Config::default(),
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let e = |e: Box<dyn std::error::Error + Send + Sync>| anyhow::anyhow!(e);
    let name = match args.stage {
        Stage::Source => {
            let log = args.log.context("the source stage needs --log LOG.mcap")?;
            let opts = chiro_runtime::ipc::ReplayOptions {
                realtime: true,
                seek_s: 0.0,
                looping: false,
                runtime: &cfg.runtime,
            };
            let n = chiro_runtime::ipc::replay(&log, &args.prefix, &opts, &stop).map_err(e)?;
            println!("published {n} messages");
            return Ok(());
        }
        Stage::Recorder => {
            let out = args.output.context("the recorder stage needs -o OUT.mcap")?;
            let services = chiro_runtime::ipc::service_topics(&cfg.runtime);
            let report =
                chiro_runtime::ipc::record(&out, &args.prefix, cfg.runtime.chunk_bytes, &services, &stop).map_err(e)?;
            super::record::print_summary(&report, &out);
            return Ok(());
        }
        Stage::Pose => StageName::Pose,
        Stage::Estimator => StageName::Estimator,
        Stage::Segnet => StageName::Segnet,
        Stage::Tsdf => StageName::Tsdf,
        Stage::Hsg => StageName::Hsg,
    };
    let stage = chiro_runtime::stages::node_stage(&cfg, name).map_err(|e| anyhow::anyhow!(e))?;
    let st = chiro_runtime::ipc::run_node(stage, &args.prefix, &cfg.runtime, &stop).map_err(e)?;
    let failed = if st.failed > 0 { format!(", {} failed", st.failed) } else { String::new() };
    println!("stage {}: {} processed, {} dropped, {} emitted{failed}", st.stage, st.processed, st.dropped, st.emitted);
    Ok(())
}
