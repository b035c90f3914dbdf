//! `chiro sim`: a procedural building and flight into sensor data with full ground truth.
//!
//! The simulator (chiro-sim) streams the log as `SimSample`s. Writing them into an MCAP log is
//! chiro-runtime's job; until its MCAP writer exists, `-o log.mcap` is refused with a clear
//! error and `--images DIR` writes what can be written honestly: per frame RGB, class labels,
//! depth (u16 mm) and instance PNGs, and the IMU, ground truth, GNSS, scene description, label
//! map and labelled mesh beside them.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use chiro_hsg::{Aabb, Attributes, Common, EdgeKind, LayerId, NodeId, RoomKind, SceneGraph};
use chiro_sim::scene::{ElementTruth, SceneTruth};
use chiro_sim::{SimConfig, SimSample, Simulation, TruthState, gnss, imu_csv_row};
use chiro_types::Stamp;
use clap::Args;

#[derive(Debug, Args)]
pub struct SimArgs {
    /// Scenario: two-story-office, apartment, outdoor-to-indoor.
    #[arg(long, default_value = "outdoor-to-indoor")]
    pub scenario: String,
    /// Random seed; the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Flight duration in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Camera resolution, WxH.
    #[arg(long, default_value = "320x240")]
    pub resolution: String,
    /// Output MCAP log (needs chiro-runtime's MCAP writer; not available yet).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Write the training export here: rgb/, labels/, depth/, instances/ PNGs per frame plus
    /// imu.csv, truth.csv, gnss.jsonl, camera_poses.tum, scene.json (simulator schema), scene_hsg.json
    /// (chiro's scene-graph JSON), label_map.json, camera.json, mesh.ply.
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// No random errors (exact IMU, noise-free depth, RGB and GNSS) for consistency checks.
    #[arg(long)]
    pub noise_free: bool,
    /// GPS broadcast ephemerides from this RINEX 2 navigation file instead of the embedded
    /// ones (set the start time to match with the config defaults' GPS week and second).
    #[arg(long)]
    pub nav: Option<PathBuf>,
}

fn mcap_unavailable(path: &Path) -> anyhow::Error {
    anyhow::anyhow!(
        "cannot write {}: MCAP output needs chiro-runtime's MCAP writer (ROS 2 CDR messages), which is not built yet; \
         chiro-sim produces the samples (chiro_sim::Simulation::samples) for it. Use `--images DIR` for the \
         training export (RGB, labels, depth, instances, IMU, GNSS and ground truth) meanwhile",
        path.display()
    )
}

fn create(path: &Path) -> anyhow::Result<BufWriter<File>> {
    Ok(BufWriter::new(File::create(path).with_context(|| format!("cannot create {}", path.display()))?))
}

fn aabb(min: [f64; 3], max: [f64; 3]) -> Aabb {
    Aabb::from_corners(min.into(), max.into())
}

fn touches(a: &Aabb, b: &Aabb, margin_xy: f64, margin_z: f64) -> bool {
    let m = [margin_xy, margin_xy, margin_z];
    (0..3).all(|i| a.min[i] <= b.max[i] + m[i] && b.min[i] <= a.max[i] + m[i])
}

/// The simulator's ground-truth scene as chiro's hierarchical scene graph: building →
/// stories → rooms (corridors and stairwells by kind) → constructions (parents: the rooms they
/// bound) → entities (parent: their room); doors give `connected` edges between rooms.
fn scene_graph(truth: &SceneTruth) -> anyhow::Result<SceneGraph> {
    let mut g = SceneGraph::new();
    let fp = aabb(
        [truth.footprint_min[0], truth.footprint_min[1], 0.0],
        [truth.footprint_max[0], truth.footprint_max[1], truth.story_height_m * truth.stories.len() as f64],
    );
    let building =
        g.add_vertex(LayerId::BUILDING, Attributes::building(Common::at(fp.center()).named("building").with_bbox(fp)))?;
    let mut stories = Vec::new();
    for s in &truth.stories {
        let c = Common::at([fp.center().x, fp.center().y, s.floor_z_m].into()).named(format!("story {}", s.index));
        let id = g.add_vertex(LayerId::STORIES, Attributes::story(c, s.floor_z_m, s.ceiling_z_m))?;
        g.add_parent(building, id, Stamp::ZERO)?;
        stories.push(id);
    }
    let mut rooms: Vec<(u32, u32, NodeId, Aabb)> = Vec::new();
    for r in &truth.rooms {
        let b = aabb(r.min, r.max);
        let kind = match r.kind.as_str() {
            "corridor" => RoomKind::Corridor,
            "stairwell" => RoomKind::Stairs,
            _ => RoomKind::Room,
        };
        let mut c = Common::at(b.center()).named(r.name.clone()).with_bbox(b);
        c.class = r.kind.clone();
        let id = g.add_vertex(LayerId::ROOMS, Attributes::room(c, kind))?;
        if let Some(&story) = stories.get(r.story as usize) {
            g.add_parent(story, id, Stamp::ZERO)?;
        }
        rooms.push((r.id, r.story, id, b));
    }
    let room_node = |id: u32| rooms.iter().find(|r| r.0 == id).map(|r| r.2);
    for r in &truth.rooms {
        for &other in r.adjacent.iter().filter(|&&o| o > r.id) {
            if let (Some(a), Some(b)) = (room_node(r.id), room_node(other)) {
                g.add_relation(a, b, EdgeKind::Connected, None, Stamp::ZERO)?;
            }
        }
    }
    let common_of = |e: &ElementTruth| {
        let b = aabb(e.min, e.max);
        let mut c =
            Common::at(b.center()).named(format!("{} {}", e.class.name(), e.instance)).with_role(e.role).with_bbox(b);
        c.class = e.class.name().to_owned();
        c.extra.insert("instance".to_owned(), e.instance.into());
        c
    };
    for e in &truth.constructions {
        let c = common_of(e);
        let b = c.bbox.unwrap_or(fp);
        let id = g.add_vertex(LayerId::CONSTRUCTIONS, Attributes::construction(c))?;
        // A construction bounds the rooms it touches (a slab half: the story it faces; a wall:
        // the rooms on both sides; the stairs: the halls of both stories).
        for (_, _, node, rb) in &rooms {
            if touches(&b, rb, 0.2, 0.05) {
                g.add_parent(*node, id, Stamp::ZERO)?;
            }
        }
    }
    for e in truth.entities.iter().filter(|e| e.room.is_some()) {
        let id = g.add_vertex(LayerId::ENTITIES, Attributes::entity(common_of(e)))?;
        if let Some(room) = e.room.and_then(room_node) {
            g.add_parent(room, id, Stamp::ZERO)?;
        }
    }
    Ok(g)
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    let scenario = args.scenario.parse()?;
    let Some((width, height)) = SimConfig::parse_resolution(&args.resolution) else {
        bail!("--resolution `{}` is not WxH (like 320x240)", args.resolution);
    };
    let Some(dir) = args.images.as_deref() else {
        return Err(match &args.output {
            Some(out) => mcap_unavailable(out),
            None => anyhow::anyhow!("nothing to write: give --images DIR (and, once chiro-runtime can, -o log.mcap)"),
        });
    };
    let config = SimConfig {
        scenario,
        seed: args.seed,
        duration_s: args.duration,
        width,
        height,
        noise_free: args.noise_free,
        ..SimConfig::default()
    };
    let sim = match &args.nav {
        Some(path) => {
            let text = fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            let nav = gnss::parse_rinex2_gps_nav(&text, &path.display().to_string())?;
            Simulation::with_nav(config, nav)?
        }
        None => Simulation::new(config)?,
    };
    for sub in ["rgb", "labels", "depth", "instances"] {
        let d = dir.join(sub);
        fs::create_dir_all(&d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    fs::write(dir.join("label_map.json"), sim.label_map().to_json_string())
        .with_context(|| format!("cannot write {}", dir.join("label_map.json").display()))?;
    fs::write(dir.join("scene.json"), sim.scene().to_json())
        .with_context(|| format!("cannot write {}", dir.join("scene.json").display()))?;
    let graph = scene_graph(&sim.scene().truth).context("scene graph of the simulated building")?;
    fs::write(dir.join("scene_hsg.json"), chiro_hsg::io::chiro::to_string(&graph))
        .with_context(|| format!("cannot write {}", dir.join("scene_hsg.json").display()))?;
    let cam = sim.camera();
    let body_from_camera = chiro_sim::body_from_camera().to_homogeneous();
    let camera_text = format!(
        "{{\n  \"width\": {},\n  \"height\": {},\n  \"fx\": {},\n  \"fy\": {},\n  \"cx\": {},\n  \"cy\": {},\n  \"body_from_camera_row_major\": {:?}\n}}\n",
        cam.width,
        cam.height,
        cam.fx,
        cam.fy,
        cam.cx,
        cam.cy,
        body_from_camera.transpose().as_slice()
    );
    fs::write(dir.join("camera.json"), camera_text)
        .with_context(|| format!("cannot write {}", dir.join("camera.json").display()))?;
    let mut mesh = create(&dir.join("mesh.ply"))?;
    sim.scene()
        .mesh()
        .write_ply(&mut mesh)
        .with_context(|| format!("cannot write {}", dir.join("mesh.ply").display()))?;
    mesh.flush()?;

    let mut imu = create(&dir.join("imu.csv"))?;
    writeln!(imu, "{}", chiro_sim::IMU_CSV_HEADER)?;
    let mut truth = create(&dir.join("truth.csv"))?;
    writeln!(truth, "{}", TruthState::CSV_HEADER)?;
    let mut gnss_out = create(&dir.join("gnss.jsonl"))?;
    let mut poses = create(&dir.join("camera_poses.tum"))?;
    writeln!(poses, "# frame stamp_s tx ty tz qx qy qz qw (world_from_camera, optical frame)")?;

    let (n_imu, n_frames, n_gnss) = sim.counts();
    let bar = indicatif::ProgressBar::new(2 * n_imu + n_frames + n_gnss);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {elapsed_precise} [{bar:40}] {percent}% {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("{} s of {}", args.duration, args.scenario));
    for sample in sim.samples() {
        bar.inc(1);
        match sample {
            SimSample::Truth(t) => writeln!(truth, "{}", t.csv_row())?,
            SimSample::Imu(s) => writeln!(imu, "{}", imu_csv_row(&s))?,
            SimSample::Gnss(g) => writeln!(gnss_out, "{}", g.to_json_line())?,
            SimSample::Camera(f) => {
                let name = format!("{:06}.png", f.index);
                let (w, h) = (f.width, f.height);
                let save = |sub: &str, result: image::ImageResult<()>| {
                    result.with_context(|| format!("cannot write {}", dir.join(sub).join(&name).display()))
                };
                let rgb = image::RgbImage::from_raw(w, h, f.rgb.clone()).context("RGB frame size")?;
                save("rgb", rgb.save(dir.join("rgb").join(&name)))?;
                let labels = image::GrayImage::from_raw(w, h, f.labels.clone()).context("label frame size")?;
                save("labels", labels.save(dir.join("labels").join(&name)))?;
                let depth = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, f.depth_mm.clone())
                    .context("depth frame size")?;
                save("depth", depth.save(dir.join("depth").join(&name)))?;
                let instances = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, f.instances.clone())
                    .context("instance frame size")?;
                save("instances", instances.save(dir.join("instances").join(&name)))?;
                let t = f.world_from_camera.translation.vector;
                let q = f.world_from_camera.rotation.quaternion();
                writeln!(
                    poses,
                    "{} {} {} {} {} {} {} {} {}",
                    f.index,
                    f.stamp.as_secs_f64(),
                    t.x,
                    t.y,
                    t.z,
                    q.i,
                    q.j,
                    q.k,
                    q.w
                )?;
            }
        }
    }
    for w in [&mut imu, &mut truth, &mut gnss_out, &mut poses] {
        w.flush()?;
    }
    bar.finish_and_clear();
    eprintln!(
        "chiro sim: {} frames, {} IMU samples, {} GNSS epochs of `{}` (seed {}) in {}",
        n_frames,
        n_imu,
        n_gnss,
        args.scenario,
        args.seed,
        dir.display()
    );
    if let Some(out) = &args.output {
        return Err(mcap_unavailable(out));
    }
    Ok(())
}
