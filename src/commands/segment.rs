use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct SegmentArgs {
    /// BatNet ONNX model (its label map beside it: MODEL.labels.json).
    #[arg(long)]
    pub model: PathBuf,
    /// An image or a folder of images.
    #[arg(long)]
    pub input: PathBuf,
    /// Output folder: NAME.png (class ids) and NAME.color.png per input.
    #[arg(long)]
    pub output: PathBuf,
    /// ONNX Runtime intra-op threads (0: its default).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

pub fn run(_args: SegmentArgs) -> anyhow::Result<()> {
    Err(super::not_built("segment", "BatNet inference, issue 6"))
}
