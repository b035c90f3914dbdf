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
}

pub fn run(args: RecordArgs) -> anyhow::Result<()> {
    let stop = std::sync::atomic::AtomicBool::new(false);
    let n = chiro_runtime::ipc::record(&args.output, &args.prefix, args.chunk_bytes, &stop)
        .map_err(|e| anyhow::anyhow!(e))?;
    println!("recorded {n} messages to {}", args.output.display());
    Ok(())
}
