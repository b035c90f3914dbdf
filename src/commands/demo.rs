//! `chiro demo`: the whole pipeline that exists today, end to end on a simulated flight, with
//! every figure measured against the simulator's ground truth.
//!
//! 1. chiro-sim renders an `outdoor-to-indoor` flight (RGB, measured depth, labels, IMU, raw
//!    GPS L1 epochs).
//! 2. chiro-tsdf fuses each frame's measured depth and color at the simulator's TRUE camera
//!    pose (the LDMF sliding-window estimator is not built yet), with class probabilities made
//!    from the simulator's label image; marching cubes gives the mesh, compared with the
//!    simulator's box geometry.
//! 3. chiro-estimator solves single-point positions from the simulated GNSS epochs with the
//!    broadcast ephemerides the simulator used; the error is taken against the true antenna.
//! 4. chiro-hsg builds the scene graph from the fused map (its `TsdfVolume` adapter over the
//!    map and an ESDF) and compares stories, rooms and objects with the simulator's truth.
//! 5. A report (`report.md`) with the figures, and the files beside it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use chiro_estimator::gnss::{EphemerisStore, SppConfig, models, solve_all};
use chiro_hsg::volume::{SemanticVolume, TsdfVolume};
use chiro_hsg::{Builder, BuilderConfig, LayerId, SceneGraph};
use chiro_sim::{Scenario, SimConfig, SimSample, Simulation};
use chiro_tsdf::{Depth, DepthFrame, Esdf, EsdfConfig, MergedIntegrator, Mesher, PlyFormat, TsdfConfig, VolumetricMap};
use chiro_types::gnss::ObservationEpoch;
use chiro_types::{ProbabilityView, Stamp, Transform};
use clap::Args;
use nalgebra::{Point3, Vector3};

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(short, long, default_value = "out/demo")]
    pub output: PathBuf,
    /// Simulated flight duration, seconds.
    #[arg(long = "duration", default_value_t = 40.0)]
    pub duration_s: f64,
    /// Camera resolution, WxH.
    #[arg(long, default_value = "160x120")]
    pub resolution: String,
    /// TSDF voxel edge length, metres.
    #[arg(long = "voxel-size", default_value_t = 0.05)]
    pub voxel_size_m: f64,
    /// Simulator seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Probability given to the true class of a pixel (the rest is spread over the other classes).
const TRUE_CLASS_PROBABILITY: f32 = 0.9;
/// Truth trajectory rows are written every this many IMU ticks.
const TRUTH_DECIMATION: usize = 20;
/// A true entity counts as seen when its instance covered at least this many pixels in all.
const MIN_SEEN_PIXELS: u64 = 100;
/// Floor surface a story needs in the scene-graph builder, m² (the builder's default is 2).
const MIN_FLOOR_AREA_M2: f64 = 0.5;
/// At most this many mesh vertices are compared with the true geometry (evenly strided).
const MAX_ACCURACY_VERTICES: usize = 60_000;

/// Wall-clock time per stage.
#[derive(Debug, Default)]
struct Timings {
    setup: Duration,
    render: Duration,
    integrate: Duration,
    mesh: Duration,
    accuracy: Duration,
    spp: Duration,
    esdf: Duration,
    hsg: Duration,
    write: Duration,
}

/// One epoch's SPP outcome against the truth.
#[derive(Debug, Clone, Copy)]
struct SppRow {
    stamp: Stamp,
    indoors: bool,
    tracked: usize,
    /// SPP position (world ENU) and its error vector, when solved.
    fix: Option<(Vector3<f64>, Vector3<f64>)>,
}

/// Seconds of a stamp, exact to the nanosecond.
fn tum_time(stamp: Stamp) -> String {
    let ns = stamp.as_nanos();
    format!("{}.{:09}", ns.div_euclid(1_000_000_000), ns.rem_euclid(1_000_000_000))
}

fn rms(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v * v;
        n += 1;
    }
    (n > 0).then(|| (sum / n as f64).sqrt())
}

fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i.min(sorted.len() - 1)).copied()
}

/// Unsigned distance from `p` to the nearest face of the simulator's static boxes, m.
fn distance_to_boxes(p: &Vector3<f64>, boxes: &[chiro_sim::scene::SceneBox]) -> f64 {
    let mut best = f64::INFINITY;
    for b in boxes {
        let c = (b.min + b.max) * 0.5;
        let h = (b.max - b.min) * 0.5;
        let q = (p - c).abs() - h;
        let outside = q.map(|v| v.max(0.0)).norm();
        let inside = q.max().min(0.0);
        best = best.min((outside + inside).abs());
    }
    best
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".to_owned(), |x| format!("{x:.digits$}"))
}

fn create(path: &Path) -> anyhow::Result<std::io::BufWriter<std::fs::File>> {
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    Ok(std::io::BufWriter::new(f))
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let t_total = Instant::now();
    let mut times = Timings::default();
    let (width, height) = SimConfig::parse_resolution(&args.resolution)
        .with_context(|| format!("--resolution `{}` is not WxH (e.g. 160x120)", args.resolution))?;
    std::fs::create_dir_all(&args.output)
        .with_context(|| format!("creating output folder {}", args.output.display()))?;

    // ---- 1. the simulation ----
    let t0 = Instant::now();
    let config = SimConfig {
        scenario: Scenario::OutdoorToIndoor,
        seed: args.seed,
        duration_s: args.duration_s,
        width,
        height,
        ..SimConfig::default()
    };
    let sim = Simulation::new(config).context("setting up the simulation")?;
    let label_map = sim.label_map();
    let classes = label_map.len();
    let camera = *sim.camera();
    let (_, n_frames, n_epochs) = sim.counts();

    // ---- 2. the TSDF ----
    let tsdf_cfg =
        TsdfConfig { voxel_size_m: args.voxel_size_m, truncation_m: 3.0 * args.voxel_size_m, ..TsdfConfig::default() };
    tsdf_cfg.validate().context("TSDF parameters")?;
    let mut map = VolumetricMap::with_semantics(tsdf_cfg.clone(), label_map.clone()).context("creating the map")?;
    let mut integrator = MergedIntegrator::new(tsdf_cfg.clone());
    times.setup = t0.elapsed();

    let bar = indicatif::ProgressBar::new(n_frames);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {msg} [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut probs: Vec<f32> = Vec::new();
    let (mut frames_ok, mut frames_skipped) = (0usize, 0usize);
    let mut pixels_integrated = 0usize;
    let mut instance_pixels: HashMap<u16, u64> = HashMap::new();
    let mut epochs: Vec<(ObservationEpoch, Stamp, Vector3<f64>, bool)> = Vec::new();
    let mut truth_rows: Vec<String> = Vec::new();
    let mut rooms_visited: BTreeSet<u32> = BTreeSet::new();
    let (mut truth_ticks, mut ticks_indoors) = (0usize, 0usize);
    let mut last_stamp = sim.start_stamp();
    let mut samples = sim.samples();
    loop {
        let t_render = Instant::now();
        let Some(sample) = samples.next() else { break };
        times.render += t_render.elapsed();
        last_stamp = sample.stamp();
        match sample {
            SimSample::Truth(t) => {
                let p = t.body.position;
                if truth_ticks % TRUTH_DECIMATION == 0 {
                    let q = t.body.world_from_body.quaternion();
                    truth_rows.push(format!(
                        "{} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
                        tum_time(t.stamp),
                        p.x,
                        p.y,
                        p.z,
                        q.i,
                        q.j,
                        q.k,
                        q.w
                    ));
                }
                truth_ticks += 1;
                if sim.scene().is_inside(&p) {
                    ticks_indoors += 1;
                }
                if let Some(r) = sim.scene().room_at(&p) {
                    rooms_visited.insert(r.id);
                }
            }
            SimSample::Imu(_) => {}
            SimSample::Gnss(g) => {
                let truth_enu = sim.enu().to_enu(&g.receiver_ecef);
                let indoors = sim.scene().is_inside(&truth_enu);
                epochs.push((g.observations, g.stamp, truth_enu, indoors));
            }
            SimSample::Camera(frame) => {
                bar.inc(1);
                for &i in &frame.instances {
                    if i != 0 {
                        *instance_pixels.entry(i).or_default() += 1;
                    }
                }
                // One-hot-ish probabilities from the true labels, planar C×H×W.
                let plane = frame.labels.len();
                let rest = if classes > 1 { (1.0 - TRUE_CLASS_PROBABILITY) / (classes - 1) as f32 } else { 0.0 };
                probs.clear();
                probs.resize(classes * plane, rest);
                for (px, &label) in frame.labels.iter().enumerate() {
                    if let Some(p) = probs.get_mut(usize::from(label) * plane + px) {
                        *p = TRUE_CLASS_PROBABILITY;
                    }
                }
                let t_int = Instant::now();
                let outcome = (|| -> anyhow::Result<usize> {
                    let depth_bytes = frame.depth_mm_bytes();
                    let df = DepthFrame {
                        depth: Depth::Mm(frame.depth_view(&depth_bytes)?),
                        color: Some(frame.rgb_view()?),
                        camera,
                        world_from_camera: Transform::new(frame.world_from_camera),
                        stamp: frame.stamp,
                    };
                    let pv = ProbabilityView::new(classes, frame.width, frame.height, &probs)?;
                    let stats = integrator.integrate(&mut map, &df, Some(&pv))?;
                    Ok(stats.pixels_integrated)
                })();
                times.integrate += t_int.elapsed();
                match outcome {
                    Ok(n) => {
                        frames_ok += 1;
                        pixels_integrated += n;
                    }
                    Err(e) => {
                        frames_skipped += 1;
                        bar.println(format!("skipped frame {}: {e:#}", frame.index));
                    }
                }
                bar.set_message(format!("{} blocks", map.tsdf().block_count()));
            }
        }
    }
    bar.finish_and_clear();
    if frames_ok == 0 {
        bail!("none of the {n_frames} simulated frames could be fused");
    }

    // ---- mesh ----
    let t_mesh = Instant::now();
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), map.semantic());
    let mesh = mesher.combined();
    times.mesh = t_mesh.elapsed();

    // Mesh accuracy: distance of the vertices to the true (static box) surfaces.
    let t_acc = Instant::now();
    let stride = mesh.positions.len().div_ceil(MAX_ACCURACY_VERTICES).max(1);
    let mut dists: Vec<f64> = mesh
        .positions
        .iter()
        .step_by(stride)
        .map(|v| {
            distance_to_boxes(&Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])), &sim.scene().boxes)
        })
        .collect();
    dists.sort_by(f64::total_cmp);
    let mesh_mean_m = (!dists.is_empty()).then(|| dists.iter().sum::<f64>() / dists.len() as f64);
    let mesh_median_m = percentile(&dists, 0.5);
    let mesh_p90_m = percentile(&dists, 0.9);
    let within_voxel = dists.iter().filter(|&&d| d <= args.voxel_size_m).count();
    // Vertex labels vs the class of the nearest true face would need a face lookup; count labelled vertices.
    let labelled = mesh.labels.iter().filter(|l| l.is_some()).count();
    times.accuracy = t_acc.elapsed();

    // ---- 3. GNSS single-point positioning ----
    let t_spp = Instant::now();
    let nav = chiro_sim::gnss::builtin_nav().context("loading the simulator's broadcast ephemerides")?;
    let mut store = EphemerisStore::new();
    for e in &nav.ephemerides {
        store.insert(*e);
    }
    store.klobuchar = nav.ionosphere.or(Some(models::FALLBACK_KLOBUCHAR));
    let spp_cfg = SppConfig::default();
    let obs: Vec<ObservationEpoch> = epochs.iter().map(|e| e.0.clone()).collect();
    let solutions = solve_all(&obs, &store, &spp_cfg);
    let spp_rows: Vec<SppRow> = epochs
        .iter()
        .zip(&solutions)
        .map(|((o, stamp, truth, indoors), sol)| SppRow {
            stamp: *stamp,
            indoors: *indoors,
            tracked: o.observations.len(),
            fix: sol.as_ref().ok().map(|s| {
                let enu = sim.enu().to_enu(&s.position_ecef);
                (enu, enu - truth)
            }),
        })
        .collect();
    times.spp = t_spp.elapsed();
    let solved: Vec<&SppRow> = spp_rows.iter().filter(|r| r.fix.is_some()).collect();
    let err = |r: &&SppRow| r.fix.map_or(Vector3::zeros(), |f| f.1);
    let spp_h_rms = rms(solved.iter().map(|r| err(r).xy().norm()));
    let spp_3d_rms = rms(solved.iter().map(|r| err(r).norm()));
    let spp_v_rms = rms(solved.iter().map(|r| err(r).z));
    let out_total = spp_rows.iter().filter(|r| !r.indoors).count();
    let in_total = spp_rows.len() - out_total;
    let out_solved = solved.iter().filter(|r| !r.indoors).count();
    let in_solved = solved.len() - out_solved;
    let spp_out_3d = rms(solved.iter().filter(|r| !r.indoors).map(|r| err(r).norm()));
    let spp_in_3d = rms(solved.iter().filter(|r| r.indoors).map(|r| err(r).norm()));
    let mean_tracked = |indoors: bool| {
        let v: Vec<usize> = spp_rows.iter().filter(|r| r.indoors == indoors).map(|r| r.tracked).collect();
        (!v.is_empty()).then(|| v.iter().sum::<usize>() as f64 / v.len() as f64)
    };
    let mut spp_errors: BTreeMap<String, usize> = BTreeMap::new();
    for e in solutions.iter().filter_map(|s| s.as_ref().err()) {
        let text = e.to_string();
        let key = text.split(':').next().unwrap_or(&text).to_owned();
        *spp_errors.entry(key).or_default() += 1;
    }

    // ---- 4. the scene graph ----
    let t_esdf = Instant::now();
    let blocks = map.tsdf().sorted_indices();
    let bs = tsdf_cfg.block_size_m();
    let (mut lo, mut hi) =
        (Point3::from(Vector3::repeat(f64::INFINITY)), Point3::from(Vector3::repeat(f64::NEG_INFINITY)));
    for b in &blocks {
        let o = b.origin(bs);
        lo = lo.inf(&o);
        hi = hi.sup(&(o + Vector3::repeat(bs)));
    }
    let center = nalgebra::center(&lo, &hi);
    let radius = (hi - lo).norm() / 2.0;
    let mut esdf = Esdf::new(EsdfConfig::default(), tsdf_cfg.voxel_size_m);
    let esdf_blocks = if blocks.is_empty() { 0 } else { esdf.update(map.tsdf(), &center, radius) };
    times.esdf = t_esdf.elapsed();
    let t_hsg = Instant::now();
    let mut graph = SceneGraph::new();
    // The flight sees the floor only at grazing angles (its camera looks ahead): the default 2 m² of
    // floor surface per story is lowered to what it observes.
    let builder_cfg = BuilderConfig { min_floor_area_m2: MIN_FLOOR_AREA_M2, ..BuilderConfig::default() };
    let mut builder = Builder::new(builder_cfg).context("scene-graph builder")?;
    let volume = TsdfVolume::new(&map, &esdf);
    let mut surface_roles: BTreeMap<String, usize> = BTreeMap::new();
    volume.occupied(&mut |o| *surface_roles.entry(o.role.as_str().to_owned()).or_default() += 1);
    let hsg_stats = builder.update(&mut graph, &volume, last_stamp).context("building the scene graph")?;
    times.hsg = t_hsg.elapsed();
    let truth = &sim.scene().truth;
    let found_rooms: Vec<_> = graph.layer_vertices(LayerId::ROOMS).map(|v| v.attributes.common().position).collect();
    let matched_rooms: BTreeSet<u32> =
        found_rooms.iter().filter_map(|p| sim.scene().room_at(&p.coords).map(|r| r.id)).collect();
    let found_stories: Vec<f64> = graph
        .layer_vertices(LayerId::STORIES)
        .filter_map(|v| match v.attributes {
            chiro_hsg::Attributes::Story { floor_z_m, .. } => Some(floor_z_m),
            _ => None,
        })
        .collect();
    let stories_visited: BTreeSet<u32> =
        rooms_visited.iter().filter_map(|id| truth.rooms.iter().find(|r| r.id == *id).map(|r| r.story)).collect();
    let seen_entities: Vec<_> = truth
        .entities
        .iter()
        .filter(|e| {
            u16::try_from(e.instance).ok().and_then(|i| instance_pixels.get(&i)).is_some_and(|&n| n >= MIN_SEEN_PIXELS)
        })
        .collect();
    let mut found_by_class: BTreeMap<String, usize> = BTreeMap::new();
    for v in graph.layer_vertices(LayerId::ENTITIES) {
        let c = v.attributes.common();
        if c.role.is_some_and(|r| r.is_time_varying()) {
            continue;
        }
        let name = c
            .class
            .parse::<u8>()
            .ok()
            .and_then(chiro_sim::Class::from_id)
            .map_or_else(|| format!("unlabelled ({})", c.class), |k| k.name().to_owned());
        *found_by_class.entry(name).or_default() += 1;
    }
    let mut seen_by_class: BTreeMap<String, usize> = BTreeMap::new();
    for e in &seen_entities {
        *seen_by_class.entry(e.class.name().to_owned()).or_default() += 1;
    }

    // ---- files ----
    let t_write = Instant::now();
    let out = &args.output;
    let mesh_path = out.join("mesh.ply");
    chiro_tsdf::write_ply(create(&mesh_path)?, &mesh, PlyFormat::BinaryLittleEndian, true)
        .with_context(|| format!("writing {}", mesh_path.display()))?;
    let mut sem_mesh = mesh.clone();
    for (c, l) in sem_mesh.colors.iter_mut().zip(&mesh.labels) {
        *c = l.and_then(|l| chiro_sim::Class::from_id(l.0)).map_or([128, 128, 128], |k| k.color());
    }
    let sem_path = out.join("mesh_labels.ply");
    chiro_tsdf::write_ply(create(&sem_path)?, &sem_mesh, PlyFormat::BinaryLittleEndian, true)
        .with_context(|| format!("writing {}", sem_path.display()))?;
    let truth_mesh_path = out.join("truth_mesh.ply");
    sim.scene()
        .write_ply(create(&truth_mesh_path)?)
        .with_context(|| format!("writing {}", truth_mesh_path.display()))?;
    let spp_path = out.join("spp.tum");
    {
        let mut w = create(&spp_path)?;
        writeln!(w, "# chiro demo: GPS L1 single-point fixes in the world ENU frame (no attitude: identity)")?;
        for r in &spp_rows {
            if let Some((p, _)) = r.fix {
                writeln!(w, "{} {:.4} {:.4} {:.4} 0 0 0 1", tum_time(r.stamp), p.x, p.y, p.z)?;
            }
        }
        w.flush().with_context(|| format!("writing {}", spp_path.display()))?;
    }
    let truth_path = out.join("truth.tum");
    {
        let mut w = create(&truth_path)?;
        writeln!(
            w,
            "# chiro demo: true body trajectory (world ENU, world_from_body), every {TRUTH_DECIMATION} IMU ticks"
        )?;
        for row in &truth_rows {
            writeln!(w, "{row}")?;
        }
        w.flush().with_context(|| format!("writing {}", truth_path.display()))?;
    }
    let hsg_path = out.join("scene_graph.json");
    chiro_hsg::io::write_file(&graph, &hsg_path, chiro_hsg::io::Format::Chiro)
        .with_context(|| format!("writing {}", hsg_path.display()))?;
    let scene_path = out.join("scene_truth.json");
    std::fs::write(&scene_path, sim.scene().to_json()).with_context(|| format!("writing {}", scene_path.display()))?;
    times.write = t_write.elapsed();

    // ---- report ----
    let total_s = t_total.elapsed().as_secs_f64();
    let frame_s = (times.render + times.integrate).as_secs_f64();
    let fps = if frame_s > 0.0 { frames_ok as f64 / frame_s } else { 0.0 };
    let mut r = String::new();
    let _ = writeln!(r, "# chiro demo report\n");
    let _ = writeln!(
        r,
        "Scenario `outdoor-to-indoor`, seed {}, {:.1} s flight, {}x{} camera at 10 Hz, {} frames, {} GNSS epochs, \
         voxel {:.3} m. Built by `chiro demo` {}.\n",
        args.seed,
        args.duration_s,
        width,
        height,
        n_frames,
        n_epochs,
        args.voxel_size_m,
        env!("CARGO_PKG_VERSION")
    );
    let _ = writeln!(r, "## What ran\n");
    let _ = writeln!(
        r,
        "1. **chiro-sim** rendered the flight (RGB, measured depth with noise and dropouts, labels, instances, \
         IMU at 200 Hz, GPS L1 epochs at 1 Hz from the embedded broadcast ephemerides).\n\
         2. **chiro-tsdf** fused measured depth + color of every frame with the simulator's **true** \
         `world_from_camera` (not an estimate: the LDMF sliding window is not built), class probabilities \
         {TRUE_CLASS_PROBABILITY} on the true label of each pixel (the simulator's label image, not a network), \
         then marching cubes.\n\
         3. **chiro-estimator** single-point positioning (pseudorange least squares, Klobuchar + troposphere models) \
         on every simulated epoch, with an ephemeris store built from the same broadcast ephemerides.\n\
         4. **chiro-hsg** `Builder` over `TsdfVolume` (the map's surface voxels with the label map's roles + an ESDF \
         over the whole map), one update at the end of the flight.\n"
    );
    let _ = writeln!(r, "## Figures\n");
    let _ = writeln!(r, "Machine-readable lines are `` `key`: value ``.\n");
    let _ = writeln!(r, "### Reconstruction (chiro-tsdf)\n");
    let _ = writeln!(r, "- `frames_fused`: {frames_ok} ({frames_skipped} skipped)");
    let _ = writeln!(r, "- `pixels_integrated`: {pixels_integrated}");
    let _ = writeln!(r, "- `tsdf_blocks`: {}", map.tsdf().block_count());
    let _ = writeln!(r, "- `map_memory_mib`: {:.1}", map.memory_bytes() as f64 / (1024.0 * 1024.0));
    let _ = writeln!(r, "- `mesh_vertices`: {}", mesh.positions.len());
    let _ = writeln!(r, "- `mesh_triangles`: {}", mesh.triangles.len());
    let _ = writeln!(r, "- `mesh_labelled_vertices`: {labelled}");
    let _ = writeln!(
        r,
        "- Mesh accuracy: unsigned distance of {} mesh vertices (every {stride}th) to the nearest face of the \
         simulator's static boxes (a lower bound where boxes overlap; moving persons are not in the static map):",
        dists.len()
    );
    let _ = writeln!(r, "  - `mesh_error_mean_m`: {}", fmt_opt(mesh_mean_m, 4));
    let _ = writeln!(r, "  - `mesh_error_median_m`: {}", fmt_opt(mesh_median_m, 4));
    let _ = writeln!(r, "  - `mesh_error_p90_m`: {}", fmt_opt(mesh_p90_m, 4));
    let _ = writeln!(
        r,
        "  - `mesh_within_voxel_pct`: {:.1}",
        if dists.is_empty() { 0.0 } else { 100.0 * within_voxel as f64 / dists.len() as f64 }
    );
    let _ = writeln!(r, "\n### GNSS single-point positioning (chiro-estimator)\n");
    let _ = writeln!(r, "- `gnss_epochs`: {}", spp_rows.len());
    let _ = writeln!(r, "- `spp_solved`: {}", solved.len());
    let _ = writeln!(
        r,
        "- `spp_solved_outdoors`: {out_solved} of {out_total} (mean {} satellites tracked)",
        fmt_opt(mean_tracked(false), 1)
    );
    let _ = writeln!(
        r,
        "- `spp_solved_indoors`: {in_solved} of {in_total} (mean {} satellites tracked)",
        fmt_opt(mean_tracked(true), 1)
    );
    let _ = writeln!(r, "- `spp_rms_horizontal_m`: {}", fmt_opt(spp_h_rms, 2));
    let _ = writeln!(r, "- `spp_rms_vertical_m`: {}", fmt_opt(spp_v_rms, 2));
    let _ = writeln!(r, "- `spp_rms_3d_m`: {}", fmt_opt(spp_3d_rms, 2));
    let _ = writeln!(r, "- `spp_rms_3d_outdoors_m`: {}", fmt_opt(spp_out_3d, 2));
    let _ = writeln!(r, "- `spp_rms_3d_indoors_m`: {}", fmt_opt(spp_in_3d, 2));
    if !spp_errors.is_empty() {
        let list: Vec<String> = spp_errors.iter().map(|(k, n)| format!("{k} ({n})")).collect();
        let _ = writeln!(r, "- Unsolved epochs by reason: {}", list.join(", "));
    }
    let _ = writeln!(
        r,
        "- Flight time indoors: {:.0} % of the IMU ticks.",
        if truth_ticks == 0 { 0.0 } else { 100.0 * ticks_indoors as f64 / truth_ticks as f64 }
    );
    let _ = writeln!(r, "\n### Scene graph (chiro-hsg) vs the simulator's truth\n");
    let _ = writeln!(r, "- `esdf_blocks`: {esdf_blocks}");
    let _ = writeln!(
        r,
        "- `hsg_stories`: {} (floors at {} m); truth {} stories, {} visited by the flight",
        hsg_stats.stories,
        found_stories.iter().map(|z| format!("{z:.2}")).collect::<Vec<_>>().join(", "),
        truth.stories.len(),
        stories_visited.len()
    );
    let _ = writeln!(
        r,
        "- `hsg_rooms`: {}; their centres lie in {} distinct true rooms (`hsg_rooms_matched`: {}); truth {} rooms, \
         {} visited by the flight",
        hsg_stats.rooms,
        matched_rooms.len(),
        matched_rooms.len(),
        truth.rooms.len(),
        rooms_visited.len()
    );
    let _ = writeln!(r, "- `hsg_constructions`: {}", hsg_stats.constructions);
    let roles: Vec<String> = surface_roles.iter().map(|(k, n)| format!("{k} {n}")).collect();
    let _ = writeln!(r, "- Builder: default config except `min_floor_area_m2` = {MIN_FLOOR_AREA_M2} (default 2).");
    let _ = writeln!(r, "- Surface voxels the builder read, by role: {}", roles.join(", "));
    let _ = writeln!(
        r,
        "- `hsg_objects`: {}; truth {} static objects, {} of them seen (instance on at least {MIN_SEEN_PIXELS} pixels)",
        hsg_stats.entities,
        truth.entities.len(),
        seen_entities.len()
    );
    let _ = writeln!(r, "- `hsg_tracked`: {} (persons/pets; truth {} agents)", hsg_stats.tracked, truth.agents.len());
    let classes_all: BTreeSet<&String> = found_by_class.keys().chain(seen_by_class.keys()).collect();
    if !classes_all.is_empty() {
        let _ = writeln!(r, "\n| class | objects found | true objects seen |\n|---|---|---|");
        for c in classes_all {
            let _ = writeln!(
                r,
                "| {c} | {} | {} |",
                found_by_class.get(c).copied().unwrap_or(0),
                seen_by_class.get(c).copied().unwrap_or(0)
            );
        }
    }
    let _ = writeln!(r, "\n### Time per stage (this machine)\n");
    let _ = writeln!(r, "| stage | s |\n|---|---|");
    for (name, d) in [
        ("setup (scene, ray-casting structure)", times.setup),
        ("simulation (render + IMU + GNSS)", times.render),
        ("TSDF integration", times.integrate),
        ("meshing", times.mesh),
        ("mesh accuracy", times.accuracy),
        ("SPP", times.spp),
        ("ESDF", times.esdf),
        ("scene graph", times.hsg),
        ("writing files", times.write),
    ] {
        let _ = writeln!(r, "| {name} | {:.3} |", d.as_secs_f64());
    }
    let _ = writeln!(r, "\n- `frames_per_second`: {fps:.1} (render + integration)");
    let _ = writeln!(r, "- `integration_ms_per_frame`: {:.2}", times.integrate.as_secs_f64() * 1e3 / frames_ok as f64);
    let _ = writeln!(r, "- `total_s`: {total_s:.2} (before writing this report)");
    let _ = writeln!(r, "\n## Not built yet (so not in this demo)\n");
    let _ = writeln!(
        r,
        "- **LDMF sliding-window estimator** (IMU preintegration + vision + GNSS factors): the TSDF is fused at the \
         simulator's true poses, and the IMU samples are simulated but not used. The only estimate here is per-epoch SPP.\n\
         - **BatNet-sim segmentation**: no trained model is run; the semantic layer is fed the simulator's true labels.\n\
         - **The live runtime pipeline** (iceoryx2 nodes, MCAP logging of this run): not used by the demo.\n\
         - The scene graph is built once at the end, not incrementally during the flight.\n\
         - SPP fixes carry no attitude (identity quaternion in `spp.tum`)."
    );
    let _ = writeln!(r, "\n## Files\n");
    let files = [
        (&mesh_path, "fused mesh, RGB colors + `label` vertex property (binary PLY)"),
        (&sem_path, "the same mesh colored by class"),
        (&truth_mesh_path, "the simulator's true surface mesh"),
        (&spp_path, "SPP trajectory (TUM, world ENU)"),
        (&truth_path, "true trajectory (TUM, world ENU)"),
        (&hsg_path, "scene graph (chiro HSG JSON)"),
        (&scene_path, "simulator scene truth (JSON)"),
    ];
    for (p, what) in &files {
        let _ = writeln!(r, "- `{}`: {what}", p.display());
    }
    let report_path = out.join("report.md");
    std::fs::write(&report_path, &r).with_context(|| format!("writing {}", report_path.display()))?;

    println!(
        "chiro demo: {frames_ok} frames fused at {fps:.1} FPS, mesh {} triangles (median error {} m), \
         SPP {}/{} epochs (3-D RMS {} m), scene graph {} stories / {} rooms / {} objects, {total_s:.1} s",
        mesh.triangles.len(),
        fmt_opt(mesh_median_m, 3),
        solved.len(),
        spp_rows.len(),
        fmt_opt(spp_3d_rms, 2),
        hsg_stats.stories,
        hsg_stats.rooms,
        hsg_stats.entities,
    );
    for (p, what) in &files {
        println!("  {:<40} {what}", p.display());
    }
    println!("  {:<40} report", report_path.display());
    Ok(())
}
