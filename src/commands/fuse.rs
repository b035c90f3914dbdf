//! `chiro fuse`: a folder of RGB-D frames (the 7-Scenes layout) into a TSDF and a PLY mesh.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use chiro_tsdf::{
    DEFAULT_ALLOCATION_STRIDE, Depth, DepthFrame, FreeSpace, IntegrationStats, MergedIntegrator, Mesher, PlyFormat,
    ProjectiveIntegrator, PruneStats, TsdfConfig, TsdfError, VolumetricMap, write_ply,
};
use chiro_types::{Camera, DepthMm, ImageView, PinholeCamera, Rgb8, Stamp, Transform, World};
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
    /// Write ASCII PLY instead of binary.
    #[arg(long)]
    pub ascii: bool,
    /// Free space the rays mark: `band` (truncation band only, fastest), `allocated` (also free
    /// space inside existing blocks, as Open3D does) or `carve` (the whole ray, for an ESDF).
    #[arg(long = "free-space", default_value = "allocated", value_parser = ["band", "allocated", "carve"])]
    pub free_space: String,
    /// Fuse at most this many frames (0: all).
    #[arg(long, default_value_t = 0)]
    pub max_frames: usize,
    /// Integrator: `projective` (per block, voxels projected into the depth image: fast) or
    /// `merged` (the paper's packaged raycasting).
    #[arg(long, default_value = "projective", value_parser = ["projective", "merged"])]
    pub integrator: String,
    /// Projective integrator: allocate blocks from every N-th pixel in x and y (1: all pixels).
    #[arg(long = "allocation-stride", default_value_t = DEFAULT_ALLOCATION_STRIDE)]
    pub allocation_stride: usize,
    /// Memory bound: after each frame drop blocks whose centre is farther than this from the
    /// camera, metres (0: no radius bound).
    #[arg(long = "keep-radius", default_value_t = 0.0)]
    pub keep_radius_m: f64,
    /// Memory bound: after each frame drop the farthest blocks beyond this many (0: no budget).
    #[arg(long = "max-blocks", default_value_t = 0)]
    pub max_blocks: usize,
}

/// One of the two integrators `chiro fuse` can use.
enum Integrator {
    Projective(ProjectiveIntegrator),
    Merged(MergedIntegrator),
}

impl Integrator {
    fn integrate(&mut self, map: &mut VolumetricMap, frame: &DepthFrame) -> Result<IntegrationStats, TsdfError> {
        match self {
            Integrator::Projective(i) => i.integrate(map, frame, None),
            Integrator::Merged(i) => i.integrate(map, frame, None),
        }
    }
}

/// A frame read and decoded (by the reader thread, ahead of the integration).
struct Decoded {
    pose: Transform<World, Camera>,
    width: u32,
    height: u32,
    depth: Vec<u8>,
    color: Option<image::RgbImage>,
}

fn decode(dir: &Path, stem: &str) -> anyhow::Result<Decoded> {
    let pose = read_pose(&dir.join(format!("frame-{stem}.pose.txt")))?;
    let (width, height, depth) = read_depth(&dir.join(format!("frame-{stem}.depth.png")))?;
    let color = read_color(dir, stem).filter(|c| c.dimensions() == (width, height));
    Ok(Decoded { pose, width, height, depth, color })
}

/// Frame ids found in the folder (from `frame-N.depth.png`), sorted.
fn frame_ids(dir: &Path) -> anyhow::Result<Vec<(u64, String)>> {
    let mut ids = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading frame folder {}", dir.display()))? {
        let name = entry.with_context(|| format!("listing {}", dir.display()))?.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(stem) = name.strip_prefix("frame-").and_then(|s| s.strip_suffix(".depth.png"))
            && let Ok(n) = stem.parse::<u64>()
        {
            ids.push((n, stem.to_owned()));
        }
    }
    ids.sort();
    Ok(ids)
}

/// Whitespace-separated numbers of a text file.
fn read_numbers(path: &Path) -> anyhow::Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.split_whitespace()
        .enumerate()
        .map(|(i, t)| {
            t.parse::<f64>().with_context(|| format!("{}: value {} `{t}` is not a number", path.display(), i + 1))
        })
        .collect()
}

/// `camera-intrinsics.txt`: a row-major 3×3 K.
fn read_intrinsics(path: &Path, width: u32, height: u32) -> anyhow::Result<PinholeCamera> {
    let k = read_numbers(path)?;
    if k.len() != 9 {
        bail!("{}: {} values, expected the 9 of a 3x3 camera matrix", path.display(), k.len());
    }
    PinholeCamera::from_ros(width, height, &k, "", &[]).with_context(|| format!("{}", path.display()))
}

/// `frame-N.pose.txt`: a row-major 4×4 world_from_camera.
fn read_pose(path: &Path) -> anyhow::Result<Transform<World, Camera>> {
    let v = read_numbers(path)?;
    let m: [f64; 16] = v
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("{}: {} values, expected 16 (a 4x4 matrix)", path.display(), v.len()))?;
    Transform::from_row_major_4x4(&m)
        .ok_or_else(|| anyhow::anyhow!("{}: not a rigid transform (or last row not 0 0 0 1)", path.display()))
}

/// A 16-bit depth PNG as little-endian millimetre bytes.
fn read_depth(path: &Path) -> anyhow::Result<(u32, u32, Vec<u8>)> {
    let img = image::open(path).with_context(|| format!("decoding depth {}", path.display()))?;
    if !matches!(img.color(), image::ColorType::L16 | image::ColorType::La16) {
        bail!("{}: depth must be 16-bit grayscale, found {:?}", path.display(), img.color());
    }
    let img = img.into_luma16();
    let (w, h) = img.dimensions();
    let bytes = img.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect();
    Ok((w, h, bytes))
}

fn read_color(dir: &Path, stem: &str) -> Option<image::RgbImage> {
    ["color.jpg", "color.png"]
        .iter()
        .map(|ext| dir.join(format!("frame-{stem}.{ext}")))
        .find(|p| p.exists())
        .and_then(|p| image::open(p).ok())
        .map(|i| i.into_rgb8())
}

pub fn run(args: FuseArgs) -> anyhow::Result<()> {
    let t_start = Instant::now();
    let cfg = TsdfConfig {
        voxel_size_m: f64::from(args.voxel_size_m),
        truncation_m: f64::from(args.truncation_m),
        max_ray_length_m: f64::from(args.max_depth_m),
        free_space: match args.free_space.as_str() {
            "band" => FreeSpace::Band,
            "carve" => FreeSpace::Carve,
            _ => FreeSpace::AllocatedBlocks,
        },
        ..TsdfConfig::default()
    };
    cfg.validate().context("fuse parameters")?;
    let mut ids = frame_ids(&args.frames)?;
    if ids.is_empty() {
        bail!("{}: no frame-N.depth.png files", args.frames.display());
    }
    if args.max_frames > 0 {
        ids.truncate(args.max_frames);
    }
    let intrinsics_path = args.frames.join("camera-intrinsics.txt");
    let mut map = VolumetricMap::new(cfg.clone())?;
    let mut integrator = match args.integrator.as_str() {
        "merged" => Integrator::Merged(MergedIntegrator::new(cfg)),
        _ => Integrator::Projective(ProjectiveIntegrator::new(cfg).with_allocation_stride(args.allocation_stride)),
    };
    let mut camera: Option<PinholeCamera> = None;

    let bar = indicatif::ProgressBar::new(ids.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {msg} [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut integrated, mut skipped) = (0usize, 0usize);
    let mut in_integration = Duration::ZERO;
    let mut dropped = PruneStats::default();
    let mut peak_blocks = 0usize;
    if !(args.keep_radius_m.is_finite() && args.keep_radius_m >= 0.0) {
        bail!("--keep-radius {} must be a finite number of metres >= 0 (0: no radius bound)", args.keep_radius_m);
    }
    let bounded = args.keep_radius_m > 0.0 || args.max_blocks > 0;
    let radius_m = if args.keep_radius_m > 0.0 { args.keep_radius_m } else { f64::INFINITY };
    let budget = if args.max_blocks > 0 { args.max_blocks } else { usize::MAX };
    // PNG/JPEG decoding runs on a reader thread, a few frames ahead of the integration.
    let (tx, rx) = std::sync::mpsc::sync_channel::<(u64, String, anyhow::Result<Decoded>)>(4);
    let dir = args.frames.clone();
    let to_read = ids.clone();
    std::thread::scope(|scope| -> anyhow::Result<()> {
        scope.spawn(move || {
            for (n, stem) in to_read {
                let d = decode(&dir, &stem);
                if tx.send((n, stem, d)).is_err() {
                    break;
                }
            }
        });
        for (n, stem, decoded) in rx {
            bar.inc(1);
            let outcome = (|| -> anyhow::Result<()> {
                let d = decoded?;
                let cam = match camera {
                    Some(c) => c,
                    None => *camera.insert(read_intrinsics(&intrinsics_path, d.width, d.height)?),
                };
                let (w, h) = (d.width, d.height);
                let frame = DepthFrame {
                    depth: Depth::Mm(ImageView::<DepthMm>::tight(w, h, &d.depth)?),
                    color: d.color.as_ref().map(|c| ImageView::<Rgb8>::tight(w, h, c.as_raw())).transpose()?,
                    camera: cam,
                    world_from_camera: d.pose,
                    // 7-Scenes has no stamps: 30 Hz from the frame number.
                    stamp: Stamp::from_nanos((n as i64).saturating_mul(33_333_333)),
                };
                let t0 = Instant::now();
                integrator.integrate(&mut map, &frame).with_context(|| format!("frame {stem}"))?;
                in_integration += t0.elapsed();
                peak_blocks = peak_blocks.max(map.tsdf().block_count());
                if bounded {
                    let st = map.prune(&nalgebra::Point3::from(d.pose.translation()), radius_m, budget);
                    dropped.beyond_radius += st.beyond_radius;
                    dropped.over_budget += st.over_budget;
                }
                Ok(())
            })();
            match outcome {
                Ok(()) => integrated += 1,
                Err(e) => {
                    skipped += 1;
                    // Printed also when stderr is not a terminal (the bar is hidden there and
                    // would swallow `bar.println`).
                    bar.suspend(|| eprintln!("skipped frame {stem}: {e:#}"));
                }
            }
            bar.set_message(format!("{} blocks", map.tsdf().block_count()));
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    if integrated == 0 {
        bail!("{}: none of the {} frames could be fused", args.frames.display(), ids.len());
    }
    let t_mesh = Instant::now();
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), None);
    let mesh = mesher.combined();
    let mesh_s = t_mesh.elapsed().as_secs_f64();
    let file = std::fs::File::create(&args.output).with_context(|| format!("creating {}", args.output.display()))?;
    let format = if args.ascii { PlyFormat::Ascii } else { PlyFormat::BinaryLittleEndian };
    write_ply(file, &mesh, format, false).with_context(|| format!("writing {}", args.output.display()))?;
    if bounded {
        println!(
            "memory bound (keep radius {} m, budget {} blocks): {} blocks dropped ({} beyond the radius, {} over \
             the budget), peak {peak_blocks} blocks before pruning",
            args.keep_radius_m,
            args.max_blocks,
            map.dropped_blocks(),
            dropped.beyond_radius,
            dropped.over_budget
        );
    }
    println!(
        "fused {integrated} frames ({skipped} skipped, {} integrator): {:.2} ms/frame integration (mean), meshing \
         {:.0} ms, {} blocks, {:.1} MiB voxels, {} vertices, {} triangles -> {} ({:.2} s end to end)",
        args.integrator,
        in_integration.as_secs_f64() * 1e3 / integrated as f64,
        mesh_s * 1e3,
        map.tsdf().block_count(),
        map.memory_bytes() as f64 / (1024.0 * 1024.0),
        mesh.positions.len(),
        mesh.triangles.len(),
        args.output.display(),
        t_start.elapsed().as_secs_f64(),
    );
    Ok(())
}
