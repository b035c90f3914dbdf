use std::path::PathBuf;

use clap::Args;

use super::run::Pace;

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// MCAP log to publish into the iceoryx2 services.
    pub log: PathBuf,
    /// Pacing of the log (lockstep is `chiro run`'s; here it means fast).
    #[arg(long, value_enum, default_value_t = Pace::Realtime)]
    pub pace: Pace,
    /// Start this many seconds into the log.
    #[arg(long = "seek", alias = "seek-s", default_value_t = 0.0, value_name = "SECONDS")]
    pub seek_s: f64,
    /// Start again at the end.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Service name prefix.
    #[arg(long, default_value = "chiro")]
    pub prefix: String,
    /// Configuration file (TOML): `[runtime.topics]` names the log's input topics.
    #[arg(short, long)]
    pub config: Option<PathBuf>,
}

pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    let cfg = match &args.config {
        Some(path) => chiro_runtime::config::Config::load(path)?,
        None => chiro_runtime::config::Config::default(),
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let realtime = args.pace == Pace::Realtime;
    let opts = chiro_runtime::ipc::ReplayOptions {
        realtime,
        seek_s: args.seek_s,
        looping: args.looping,
        runtime: &cfg.runtime,
    };
    let n = chiro_runtime::ipc::replay(&args.log, &args.prefix, &opts, &stop).map_err(|e| anyhow::anyhow!(e))?;
    println!("published {n} messages");
    Ok(())
}
