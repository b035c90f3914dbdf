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
    /// Input MCAP log (ROS 2 CDR messages and/or raw UBX), or a rosbag2 directory
    /// (`metadata.yaml` and its `.mcap`).
    pub log: Option<PathBuf>,
    /// Output MCAP log: inputs passed through plus poses, labels, mesh, scene graph, diagnostics.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Configuration file (TOML, one table per crate). What it leaves out is chosen from the
    /// log: with a camera and an IMU the estimator (vio) makes the poses, segnet runs on colour
    /// images (the model whose label map is the log's), and the TSDF and the scene graph map at
    /// the estimated poses; `--print-config LOG` shows the result.
    #[arg(short, long)]
    pub config: Option<PathBuf>,
    /// Pacing of the log: lock-step (the default for a file: every message through every
    /// stage, byte-identical output), or real time / as fast as possible with drops.
    #[arg(long, value_enum, default_value_t = Pace::Lockstep)]
    pub pace: Pace,
    /// Start this many seconds after the log's first message.
    #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
    pub seek: f64,
    /// Play the log N times (each pass shifted in log time after the previous one).
    #[arg(long = "loop", default_value_t = 1, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub loops: u32,
    /// Print the effective configuration as TOML and exit: the file's values over the defaults,
    /// and with a LOG what is chosen from it.
    #[arg(long)]
    pub print_config: bool,
}

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    use chiro_runtime::config::Config;
    use chiro_runtime::fit::{self, Explicit, LogContents};
    use chiro_runtime::pipeline;
    let (mut cfg, explicit) = match &args.config {
        Some(path) => {
            let cfg = Config::load(path)?;
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            (cfg, Explicit::of_toml(&text))
        }
        None => (Config::default(), Explicit::default()),
    };
    // A rosbag2 directory stands for its MCAP file.
    let log_path = args.log.as_deref().map(chiro_runtime::log::resolve_input).transpose()?;
    let said = match &log_path {
        Some(log) => {
            let contents = LogContents::read(log, &cfg).with_context(|| format!("reading {}", log.display()))?;
            anyhow::ensure!(!contents.topics.is_empty(), "{}: the log has no messages; nothing to run", log.display());
            fit::fit(&mut cfg, &explicit, &contents)
        }
        None => Vec::new(),
    };
    if args.print_config {
        print!("{}", cfg.to_toml_string());
        return Ok(());
    }
    let log = log_path.context("an input log is required (chiro run LOG.mcap -o OUT.mcap)")?;
    let output = args.output.context("an output log is required (-o OUT.mcap)")?;
    for line in &said {
        eprintln!("chiro run: {line}");
    }
    let pace = match args.pace {
        Pace::Realtime => pipeline::Pace::Realtime,
        Pace::Fast => pipeline::Pace::Fast,
        Pace::Lockstep => pipeline::Pace::Lockstep,
    };
    let stages = chiro_runtime::stages::run_stages(&cfg).map_err(|e| anyhow::anyhow!(e))?;
    anyhow::ensure!(args.seek.is_finite() && args.seek >= 0.0, "--seek must be a finite number of seconds >= 0");
    // Ctrl-C / SIGTERM stop the input; what is in flight is processed and the log finished.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let _signals = chiro_runtime::ipc::stop_on_termination(stop.clone()).map_err(|e| anyhow::anyhow!(e))?;
    let opts = pipeline::RunOptions { pace, seek_s: args.seek, loops: args.loops, stop: Some(&stop) };
    let t_start = std::time::Instant::now();
    let report = pipeline::run_with(&log, &output, stages, &opts, &cfg.runtime)?;
    if stop.load(std::sync::atomic::Ordering::Relaxed) {
        println!("stopped by a signal; the output is finished");
    }
    println!(
        "{} input messages -> {} in {:.2} s",
        report.input_messages,
        output.display(),
        t_start.elapsed().as_secs_f64()
    );
    for (i, s) in report.stages.iter().enumerate() {
        let busy = report.busy_s.get(i).map_or_else(String::new, |b| format!(", busy {b:.2} s"));
        let failed = if s.failed > 0 { format!(", {} failed", s.failed) } else { String::new() };
        let latency = match (s.mean_latency_us, s.max_latency_us) {
            (Some(mean), Some(max)) => format!(", latency mean {mean:.0} us, max {max:.0} us"),
            _ => String::new(),
        };
        println!(
            "  stage {}: {} processed, {} dropped, {} emitted{failed}{latency}{busy}",
            s.stage, s.processed, s.dropped, s.emitted
        );
    }
    // A stage that took input and gave nothing, or took nothing at all, did not do its job:
    // the output is finished (nothing lost), but the run says so and fails.
    for s in &report.stages {
        if let Some(why) = &s.idle_reason {
            eprintln!("chiro run: warning: stage {} did no work: {why}", s.stage);
        }
    }
    let problems = pipeline::idle_stages(&report);
    for p in &problems {
        eprintln!("chiro run: {p}");
    }
    anyhow::ensure!(
        problems.is_empty(),
        "{} of {} stages did no work on {} (the output {} is finished; see above)",
        problems.len(),
        report.stages.len(),
        log.display(),
        output.display()
    );
    Ok(())
}
