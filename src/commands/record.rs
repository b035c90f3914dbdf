use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Output MCAP log (finished and readable after Ctrl-C / SIGTERM).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Service name prefix.
    #[arg(long, default_value = "chiro")]
    pub prefix: String,
}

pub fn run(args: RecordArgs) -> anyhow::Result<()> {
    let stop = std::sync::atomic::AtomicBool::new(false);
    let n = chiro_runtime::ipc::record(&args.output, &args.prefix, &stop).map_err(|e| anyhow::anyhow!(e))?;
    println!("recorded {n} messages to {}", args.output.display());
    Ok(())
}
