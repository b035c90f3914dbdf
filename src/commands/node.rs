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
    /// Supervise the stage: run it as a child process and start it again, without touching the
    /// other stages, when it dies (killed, crashed, or ended with an error), at most
    /// `--max-restarts` times. Before each restart it waits (at most 2 s) until the recorder has
    /// reported the death. Ctrl-C / SIGTERM end the child cleanly, then the supervisor.
    #[arg(long)]
    pub restart: bool,
    /// With `--restart`: how many times the stage is started again.
    #[arg(long, default_value_t = 10, value_name = "N")]
    pub max_restarts: u32,
}

/// How long the supervisor waits for the recorder to report a dead stage before restarting it.
const REPORT_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// `--restart`: the stage as a child process (the same command line without `--restart`),
/// started again when it dies.
fn supervise(args: &NodeArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::time::{Duration, Instant};
    let exe = std::env::current_exe().context("the chiro executable")?;
    let child_args: Vec<std::ffi::OsString> = std::env::args_os().skip(1).filter(|a| a != "--restart").collect();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let _signals = chiro_runtime::ipc::stop_on_termination(stop.clone()).map_err(|e| anyhow::anyhow!(e))?;
    let stage = format!("{:?}", args.stage).to_lowercase();
    let mut restarts = 0;
    loop {
        let mut child = std::process::Command::new(&exe)
            .args(&child_args)
            .spawn()
            .with_context(|| format!("starting stage {stage}: {}", exe.display()))?;
        let pid = child.id();
        tracing::info!("supervisor: stage {stage} started as process {pid} ({restarts} restart(s) so far)");
        let status = loop {
            if let Some(st) = child.try_wait().context("waiting for the stage process")? {
                break st;
            }
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                // Forward the termination; the stage finishes its outputs and exits.
                let _ = std::process::Command::new("kill").args(["-TERM", &pid.to_string()]).status();
                let st = child.wait().context("waiting for the stage process")?;
                tracing::info!("supervisor: stage {stage} (process {pid}) ended ({st}) on termination");
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        if status.success() {
            tracing::info!("supervisor: stage {stage} (process {pid}) ended normally");
            return Ok(());
        }
        if restarts >= args.max_restarts {
            anyhow::bail!("stage {stage} (process {pid}) died ({status}) after {restarts} restart(s): giving up");
        }
        restarts += 1;
        tracing::warn!(
            "supervisor: stage {stage} (process {pid}) died ({status}); restarting it (restart {restarts} of at most {})",
            args.max_restarts
        );
        // Let the recorder find and report the dead node first (it checks every 100 ms).
        let t0 = Instant::now();
        while t0.elapsed() < REPORT_WAIT
            && chiro_runtime::ipc::dead_node_pids(&args.prefix).contains(&i64::from(pid))
            && !stop.load(std::sync::atomic::Ordering::Relaxed)
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            return Ok(());
        }
    }
}

pub fn run(args: NodeArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    use chiro_runtime::stages::StageName;
    if args.restart {
        return supervise(&args);
    }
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
