//! `chiro`: the single binary of the chiro perception runtime.
//!
//! The command layer: argument parsing (clap), the logger subscriber and exit codes. Every
//! subcommand lives in its own module under [`commands`]; the algorithms live in the library
//! crates, which know nothing of clap or the logger.

mod commands;
mod render;

use std::process::ExitCode;

use clap::{ArgAction, Parser, Subcommand};

/// chiro: camera + IMU + raw GNSS in; pose, semantics, a semantic mesh and a hierarchical
/// scene graph out. Live, or from MCAP logs.
#[derive(Debug, Parser)]
#[command(name = "chiro", version, about, long_about = None, propagate_version = true)]
struct Cli {
    /// More log output: -v info, -vv debug, -vvv trace (RUST_LOG overrides).
    #[arg(short, long, action = ArgAction::Count, global = true)]
    verbose: u8,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the whole pipeline on an MCAP log, all stages as threads of one process.
    Run(commands::run::RunArgs),
    /// Run one pipeline stage as its own process on the shared iceoryx2 services.
    Node(commands::node::NodeArgs),
    /// Publish an MCAP log into the iceoryx2 services (the source stage alone).
    Replay(commands::replay::ReplayArgs),
    /// Record the iceoryx2 services into an MCAP log (the recorder stage alone).
    Record(commands::record::RecordArgs),
    /// Summarise any MCAP file: channels, schemas, message counts, rates, time range.
    Info(commands::info::InfoArgs),
    /// Convert a data set (RGB-D folder, u-blox, KITTI, RINEX) into an MCAP log.
    Import(commands::import::ImportArgs),
    /// Extract a trajectory, mesh, scene graph or label images from an output log.
    Export(commands::export::ExportArgs),
    /// Simulate a building and a flight into a sensor log with full ground truth.
    Sim(commands::sim::SimArgs),
    /// The whole system on a simulated outdoor-to-indoor flight, with a report.
    Demo(commands::demo::DemoArgs),
    /// Fuse an RGB-D frame folder with known poses into a TSDF and write its mesh.
    Fuse(commands::fuse::FuseArgs),
    /// Segment images with a BatNet ONNX model.
    Segment(commands::segment::SegmentArgs),
    /// GNSS tools: single-point positioning from RINEX or UBX.
    Gnss(commands::gnss::GnssArgs),
    /// Scene-graph tools: convert between chiro, Spark-DSG and Matterport3D formats.
    Hsg(commands::hsg::HsgArgs),
}

/// Installs the one tracing subscriber of the process. Logs go to stderr so that stdout stays
/// for results.
fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).init();
}

/// A closed stdout (`chiro info LOG | head -1`) ends the process quietly, killed by SIGPIPE as a
/// Unix filter is, instead of a panic on the next `println!` ("failed printing to stdout: Broken
/// pipe", exit 101): Rust's runtime ignores SIGPIPE, which turns every write to a closed pipe
/// into an `EPIPE` error. The commands print their results after their output files are
/// finished. iceoryx2 registers no SIGPIPE handler, and its socket sends (unix datagrams, a
/// stream pair with `MSG_NOSIGNAL`) do not raise it.
#[cfg(unix)]
fn die_on_closed_pipe() {
    // SAFETY: called first in `main`, before any thread exists; SIG_DFL installs no handler
    // code, and the previous disposition (SIG_IGN, set by the runtime) is not needed.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    #[cfg(unix)]
    die_on_closed_pipe();
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let outcome = match cli.command {
        Command::Run(args) => commands::run::run(args),
        Command::Node(args) => commands::node::run(args),
        Command::Replay(args) => commands::replay::run(args),
        Command::Record(args) => commands::record::run(args),
        Command::Info(args) => commands::info::run(args),
        Command::Import(args) => commands::import::run(args),
        Command::Export(args) => commands::export::run(args),
        Command::Sim(args) => commands::sim::run(args),
        Command::Demo(args) => commands::demo::run(args),
        Command::Fuse(args) => commands::fuse::run(args),
        Command::Segment(args) => commands::segment::run(args),
        Command::Gnss(args) => commands::gnss::run(args),
        Command::Hsg(args) => commands::hsg::run(args),
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
