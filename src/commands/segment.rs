//! `chiro segment`: BatNet on image files, class-id and colorized PNGs out.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use chiro_segnet::{Segmenter, SegnetConfig};
use chiro_types::image::{ImageView, Rgb8};
use chiro_types::labels::LabelMap;
use clap::Args;
use image::{DynamicImage, GrayImage, RgbImage};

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

/// File extensions read from an input folder (case-insensitive).
const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

pub fn run(args: SegmentArgs) -> anyhow::Result<()> {
    let inputs = collect_inputs(&args.input)?;
    let config = SegnetConfig { intra_threads: args.threads, ..Default::default() };
    let mut segmenter = Segmenter::load(&args.model, &config)?;
    std::fs::create_dir_all(&args.output)
        .with_context(|| format!("creating output folder {}", args.output.display()))?;

    let bar = indicatif::ProgressBar::new(inputs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg} [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut in_network = Duration::ZERO;
    for path in &inputs {
        let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or("image").to_owned();
        bar.set_message(name.clone());
        let rgb = read_rgb8(path)?;
        let (w, h) = rgb.dimensions();
        let view = ImageView::<Rgb8>::tight(w, h, rgb.as_raw()).with_context(|| format!("{}", path.display()))?;
        let t0 = Instant::now();
        let seg = segmenter.segment_at_image_size(&view).with_context(|| format!("segmenting {}", path.display()))?;
        in_network += t0.elapsed();
        write_outputs(&args.output, &name, seg.labels(), w, h, segmenter.labels())?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let count = inputs.len();
    let mean_ms = in_network.as_secs_f64() * 1e3 / count as f64;
    println!(
        "segmented {count} image{} into {} with {}: {mean_ms:.1} ms per image (preprocess + run + postprocess)",
        if count == 1 { "" } else { "s" },
        args.output.display(),
        args.model.display()
    );
    Ok(())
}

/// The input file, or the images of the input folder in name order.
fn collect_inputs(input: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_owned()]);
    }
    if !input.is_dir() {
        bail!("input {} is neither an image file nor a folder", input.display());
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(input)
        .with_context(|| format!("reading folder {}", input.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no {} images in {}", IMAGE_EXTENSIONS.join("/"), input.display());
    }
    Ok(files)
}

/// Decodes an image that must be 8-bit RGB (an alpha channel is dropped). Grayscale, 16-bit
/// and float images are refused rather than silently converted: a model trained on RGB
/// frames gives meaningless classes on them.
fn read_rgb8(path: &Path) -> anyhow::Result<RgbImage> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("opening {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("reading {}", path.display()))?
        .decode()
        .with_context(|| format!("decoding {}", path.display()))?;
    let rgb = match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        DynamicImage::ImageRgba8(rgba) => DynamicImage::ImageRgba8(rgba).to_rgb8(),
        other => bail!(
            "{}: {:?} image; BatNet needs 8-bit RGB (convert it first, e.g. to an RGB PNG)",
            path.display(),
            other.color()
        ),
    };
    if rgb.width() == 0 || rgb.height() == 0 {
        bail!("{}: image is empty ({}x{})", path.display(), rgb.width(), rgb.height());
    }
    Ok(rgb)
}

fn write_outputs(dir: &Path, name: &str, labels: &[u8], w: u32, h: u32, map: &LabelMap) -> anyhow::Result<()> {
    let ids = GrayImage::from_raw(w, h, labels.to_vec()).context("label buffer does not match the image size")?;
    let ids_path = dir.join(format!("{name}.png"));
    ids.save(&ids_path).with_context(|| format!("writing {}", ids_path.display()))?;
    let mut color = Vec::with_capacity(labels.len() * 3);
    for &l in labels {
        color.extend_from_slice(&map.color(chiro_types::image::Label(l)));
    }
    let color = RgbImage::from_raw(w, h, color).context("color buffer does not match the image size")?;
    let color_path = dir.join(format!("{name}.color.png"));
    color.save(&color_path).with_context(|| format!("writing {}", color_path.display()))?;
    Ok(())
}
