use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Output MCAP log (finished and readable after Ctrl-C / SIGTERM).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Uncompressed bytes per chunk: each finished chunk is on disk, so a crash loses at most
    /// this much.
    #[arg(long, default_value_t = chiro_runtime::log::DEFAULT_CHUNK_BYTES, value_parser = clap::value_parser!(u64).range(4096..))]
    pub chunk_bytes: u64,
    /// Service name prefix.
    #[arg(long, default_value = "chiro")]
    pub prefix: String,
    /// Configuration file (TOML): `[runtime]` `labels_source`, `label_map_source` and
    /// `pose_source` add their channels to the recorded ones.
    #[arg(short, long)]
    pub config: Option<PathBuf>,
}

pub fn run(args: RecordArgs) -> anyhow::Result<()> {
    let cfg = match &args.config {
        Some(path) => chiro_runtime::config::Config::load(path)?,
        None => chiro_runtime::config::Config::default(),
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let services = chiro_runtime::ipc::service_topics(&cfg.runtime);
    let report = chiro_runtime::ipc::record(&args.output, &args.prefix, args.chunk_bytes, &services, &stop)
        .map_err(|e| anyhow::anyhow!(e))?;
    print_summary(&report, &args.output);
    Ok(())
}

/// The recorder's final summary: messages written and the stage processes that died.
pub fn print_summary(report: &chiro_runtime::ipc::RecordReport, output: &std::path::Path) {
    println!("recorded {} messages to {}", report.messages, output.display());
    let stages: Vec<&str> = report.dead_stages.iter().map(|d| d.stage.as_str()).collect();
    println!(
        "dead stage processes: {}{}",
        stages.len(),
        if stages.is_empty() { String::new() } else { format!(" ({})", stages.join(", ")) }
    );
}
