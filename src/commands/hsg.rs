use std::path::PathBuf;

use anyhow::Context;
use chiro_hsg::io::{self, Format};
use clap::{Args, Subcommand, ValueEnum};

#[derive(Debug, Args)]
pub struct HsgArgs {
    #[command(subcommand)]
    pub tool: HsgTool,
}

/// A scene-graph file format on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FormatArg {
    /// chiro's own JSON.
    Chiro,
    /// Spark-DSG JSON (Hydra).
    SparkDsg,
    /// Matterport3D `.house` (import only: chiro does not write `.house`).
    Mp3dHouse,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Chiro => Format::Chiro,
            FormatArg::SparkDsg => Format::SparkDsg,
            FormatArg::Mp3dHouse => Format::Mp3dHouse,
        }
    }
}

#[derive(Debug, Subcommand)]
pub enum HsgTool {
    /// Convert a scene graph: reads chiro JSON, Spark-DSG JSON or Matterport3D .house (by
    /// content, then extension); writes chiro JSON or Spark-DSG JSON (.house is import only).
    Convert {
        /// Input file.
        input: PathBuf,
        /// Output file (`.json`: chiro; `*dsg*.json` or `*spark*.json`: Spark-DSG).
        #[arg(short, long)]
        output: PathBuf,
        /// Input format (default: from the content, then the extension).
        #[arg(long, value_enum)]
        from: Option<FormatArg>,
        /// Output format (default: from the extension): chiro or spark-dsg; mp3d-house is refused
        /// (import only).
        #[arg(long, value_enum)]
        to: Option<FormatArg>,
    },
}

pub fn run(args: HsgArgs) -> anyhow::Result<()> {
    match args.tool {
        HsgTool::Convert { input, output, from, to } => {
            let (graph, read_as) = io::read_file(&input, from.map(Format::from))
                .with_context(|| format!("reading scene graph {}", input.display()))?;
            let write_as = match to.map(Format::from).or_else(|| Format::from_extension(&output)) {
                Some(f) => f,
                None => {
                    anyhow::bail!("cannot tell the output format of {} (give --to chiro|spark-dsg)", output.display())
                }
            };
            io::write_file(&graph, &output, write_as)
                .with_context(|| format!("writing scene graph {}", output.display()))?;
            let layers: Vec<String> =
                graph.layers().map(|l| format!("{} {}", l.name, graph.layer_vertices(l.id).count())).collect();
            println!(
                "{} ({read_as:?}) -> {} ({write_as:?}): {} vertices, {} edges [{}]",
                input.display(),
                output.display(),
                graph.num_vertices(),
                graph.num_edges(),
                layers.join(", ")
            );
            Ok(())
        }
    }
}
