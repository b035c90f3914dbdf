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
    /// Matterport3D `.house`: levels, regions, portals, categories and objects (no meshes).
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
    /// Convert a scene graph between chiro JSON, Spark-DSG JSON and Matterport3D .house.
    ///
    /// Formats (read and written):
    ///   chiro       chiro's own JSON: everything (layers, attributes, tracks, mesh blocks,
    ///               relation edges, stamps); exact round trip.
    ///   spark-dsg   Spark-DSG JSON as Hydra writes it and the spark-dsg package reads it
    ///               (v1.0 and v1.1 read, v1.1 written): layers, nodes with position, name,
    ///               bounding box, last-update time and semantic label, edges with weights;
    ///               a Spark-DSG file's own node attributes are kept verbatim. Not written:
    ///               tracks, mesh blocks, confidences, the kind of a relation (on, next to,
    ///               in front of: every edge within a layer reads back as connected).
    ///   mp3d-house  Matterport3D .house (ASCII 1.1): building, levels, regions (rooms,
    ///               corridors `h`, stairs `s`), portals (connected rooms), categories and
    ///               objects with oriented boxes. Not written: mesh records (V, S, E, images,
    ///               panoramas), tracks, mesh blocks, stamps, confidences, relations other
    ///               than connected rooms; constructions and persons are written as objects
    ///               (they read back as entities) and axis-aligned boxes stand in for missing
    ///               oriented ones (defaults: chiro_hsg::io::mp3d::to_string).
    ///
    /// The input format comes from the content (`ASCII` → .house, `"format": "chiro-hsg"` →
    /// chiro, other JSON → Spark-DSG), then the extension; the output format from the extension
    /// (`.house`, `*dsg*.json` / `*spark*.json`, `.json`) unless --to is given.
    #[command(verbatim_doc_comment)]
    Convert {
        /// Input file.
        input: PathBuf,
        /// Output file (`.house`: mp3d-house; `*dsg*.json` or `*spark*.json`: Spark-DSG; other
        /// `.json`: chiro).
        #[arg(short, long)]
        output: PathBuf,
        /// Input format (default: from the content, then the extension).
        #[arg(long, value_enum)]
        from: Option<FormatArg>,
        /// Output format (default: from the extension).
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
                    anyhow::bail!(
                        "cannot tell the output format of {} (give --to chiro|spark-dsg|mp3d-house)",
                        output.display()
                    )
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
