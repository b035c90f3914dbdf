use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct FuseArgs {
    /// Frame folder (7-Scenes layout: frame-N.color.jpg, frame-N.depth.png, frame-N.pose.txt,
    /// camera-intrinsics.txt).
    pub frames: PathBuf,
    /// Voxel edge length in metres.
    #[arg(long = "voxel-size", default_value_t = 0.02)]
    pub voxel_size_m: f32,
    /// Truncation distance in metres.
    #[arg(long = "truncation", default_value_t = 0.08)]
    pub truncation_m: f32,
    /// Depth readings beyond this many metres are ignored.
    #[arg(long = "max-depth", default_value_t = 4.0)]
    pub max_depth_m: f32,
    /// Output mesh (PLY).
    #[arg(short, long, default_value = "mesh.ply")]
    pub output: PathBuf,
}

pub fn run(_args: FuseArgs) -> anyhow::Result<()> {
    Err(super::not_built("fuse", "the TSDF, issue 3"))
}
