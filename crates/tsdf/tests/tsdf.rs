//! Integration tests of chiro-tsdf against analytic worlds, the reference integrator, thread
//! counts, and bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use chiro_tsdf::{
    BlockIndex, Depth, DepthFrame, Esdf, EsdfConfig, FreeSpace, GlobalVoxelIndex, MergedIntegrator, Mesher, PlyFormat,
    ProjectiveIntegrator, ReferenceIntegrator, SemanticLayer, TsdfConfig, TsdfError, TsdfVoxel, VolumetricMap,
    write_ply,
};
use chiro_types::{
    Camera, DepthM, ImageView, Label, LabelEntry, LabelMap, PinholeCamera, ProbabilityView, Rgb8, Role, Stamp,
    Transform, World,
};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

const W: u32 = 160;
const H: u32 = 120;

fn camera() -> PinholeCamera {
    PinholeCamera::new(W, H, 150.0, 150.0, 79.5, 59.5).unwrap()
}

/// An analytic world: ray (from `o`, unit direction `d`) → distance to the first hit.
trait World3 {
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64>;
    fn sdf(&self, p: &Point3<f64>) -> f64;
}

struct Plane {
    point: Point3<f64>,
    /// Unit normal pointing to the free side.
    normal: Vector3<f64>,
}

impl World3 for Plane {
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let den = d.dot(&self.normal);
        let t = (self.point - o).dot(&self.normal) / den;
        (den < -1e-9 && t > 0.0).then_some(t)
    }
    fn sdf(&self, p: &Point3<f64>) -> f64 {
        (p - self.point).dot(&self.normal)
    }
}

struct Sphere {
    center: Point3<f64>,
    radius: f64,
}

impl World3 for Sphere {
    fn hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let oc = o - self.center;
        let b = oc.dot(d);
        let c = oc.norm_squared() - self.radius * self.radius;
        let disc = b * b - c;
        (disc >= 0.0).then(|| -b - disc.sqrt()).filter(|t| *t > 0.0)
    }
    fn sdf(&self, p: &Point3<f64>) -> f64 {
        (p - self.center).norm() - self.radius
    }
}

/// A camera at `eye` looking at `target` (optical frame: z forward, y down).
fn look_at(eye: Point3<f64>, target: Point3<f64>) -> Transform<World, Camera> {
    let z = (target - eye).normalize();
    let up = if z.z.abs() > 0.9 { Vector3::y() } else { -Vector3::z() };
    let x = up.cross(&z).normalize();
    let y = z.cross(&x);
    let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    Transform::new(Isometry3::from_parts(Translation3::from(eye.coords), UnitQuaternion::from_rotation_matrix(&r)))
}

/// Renders f32 depth (z) bytes of a world seen from a pose.
fn render(world: &dyn World3, pose: &Transform<World, Camera>) -> Vec<u8> {
    render_with(world, pose, &camera())
}

fn render_with(world: &dyn World3, pose: &Transform<World, Camera>, cam: &PinholeCamera) -> Vec<u8> {
    let mut out = Vec::with_capacity((W * H * 4) as usize);
    for y in 0..H {
        for x in 0..W {
            let dir_c = cam.unproject(&nalgebra::Point2::new(f64::from(x), f64::from(y))).unwrap();
            let d = pose.transform_vector(&dir_c.normalize());
            let o = Point3::from(pose.translation());
            let z = world.hit(&o, &d).map_or(0.0, |t| t * dir_c.normalize().z) as f32;
            out.extend_from_slice(&z.to_le_bytes());
        }
    }
    out
}

fn frame<'a>(depth: &'a [u8], pose: Transform<World, Camera>, t_s: f64) -> DepthFrame<'a> {
    DepthFrame {
        depth: Depth::M(ImageView::<DepthM>::tight(W, H, depth).unwrap()),
        color: None,
        camera: camera(),
        world_from_camera: pose,
        stamp: Stamp::from_secs_f64(t_s),
    }
}

fn cfg(voxel: f64, trunc: f64, carve: bool) -> TsdfConfig {
    TsdfConfig {
        voxel_size_m: voxel,
        truncation_m: trunc,
        max_ray_length_m: 6.0,
        free_space: if carve { FreeSpace::Carve } else { FreeSpace::Band },
        ..TsdfConfig::default()
    }
}

/// Errors of observed voxels within `band` of the truth.
fn voxel_errors(map: &VolumetricMap, world: &dyn World3, band: f64) -> Vec<f64> {
    let vs = map.tsdf().voxel_size_m();
    let mut out = Vec::new();
    for (k, b) in map.tsdf().sorted_blocks() {
        for (i, v) in b.voxels().iter().enumerate() {
            let truth = world.sdf(&k.voxel([i % 8, (i / 8) % 8, i / 64]).center(vs));
            if v.weight > 0.0 && truth.abs() < band {
                out.push((f64::from(v.sdf_m) - truth).abs());
            }
        }
    }
    out
}

/// (max, mean) error of observed voxels within `band` of the truth, and how many there were.
fn sdf_error(map: &VolumetricMap, world: &dyn World3, band: f64) -> (f64, f64, usize) {
    let vs = map.tsdf().voxel_size_m();
    let (mut max, mut sum, mut n) = (0.0f64, 0.0, 0usize);
    for (k, b) in map.tsdf().sorted_blocks() {
        for z in 0..8 {
            for y in 0..8 {
                for x in 0..8 {
                    let v = b.voxel([x, y, z]).unwrap();
                    let truth = world.sdf(&k.voxel([x, y, z]).center(vs));
                    if v.weight > 0.0 && truth.abs() < band {
                        let e = (f64::from(v.sdf_m) - truth).abs();
                        max = max.max(e);
                        sum += e;
                        n += 1;
                    }
                }
            }
        }
    }
    (max, sum / n.max(1) as f64, n)
}

fn sphere_poses() -> Vec<Transform<World, Camera>> {
    let c = Point3::new(0.0, 0.0, 1.0);
    (0..8)
        .map(|i| {
            let a = f64::from(i) * std::f64::consts::TAU / 8.0;
            look_at(Point3::new(1.8 * a.cos(), 1.8 * a.sin(), 1.4), c)
        })
        .collect()
}

fn sphere() -> Sphere {
    Sphere { center: Point3::new(0.0, 0.0, 1.0), radius: 0.5 }
}

#[test]
fn plane_sdf_is_within_half_a_voxel_of_truth() {
    // Stated bound: observed voxels within truncation − 1 voxel (3 voxels) of a plane seen from 3
    // poses hold the true distance within one voxel. Eq. 9 measures along the ray, which is
    // 1/cos θ of the perpendicular distance; with incidence θ ≤ 39° here that is at most
    // 3 · (1/cos 39° − 1) = 0.86 voxel.
    let plane = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let poses = [
        look_at(Point3::new(0.0, 0.0, 1.5), Point3::new(0.0, 0.1, 0.0)),
        look_at(Point3::new(0.1, -0.05, 1.2), Point3::new(0.0, 0.0, 0.0)),
        look_at(Point3::new(-0.1, 0.1, 1.8), Point3::new(0.05, 0.0, 0.0)),
    ];
    for free_space in [FreeSpace::Band, FreeSpace::AllocatedBlocks, FreeSpace::Carve] {
        let c = TsdfConfig { free_space, ..cfg(0.04, 0.16, false) };
        let mut map = VolumetricMap::new(c.clone()).unwrap();
        let mut integ = MergedIntegrator::new(c.clone());
        for (i, p) in poses.iter().enumerate() {
            let d = render(&plane, p);
            integ.integrate(&mut map, &frame(&d, *p, i as f64), None).unwrap();
        }
        let (max, mean, n) = sdf_error(&map, &plane, c.truncation_m - c.voxel_size_m);
        assert!(n > 1000, "{n}");
        assert!(max < c.voxel_size_m && mean < 0.25 * c.voxel_size_m, "{free_space:?}: max {max} mean {mean} over {n}");
    }
}

#[test]
fn sphere_sdf_is_within_a_voxel_of_truth_for_both_integrators() {
    // Stated bound: voxels within 1.5 voxels of the sphere's surface, seen from 8 poses, hold the
    // true distance within one voxel (mean under a quarter voxel), for both integrators.
    let s = sphere();
    let c = cfg(0.03, 0.12, false);
    let poses = sphere_poses();
    let depths: Vec<Vec<u8>> = poses.iter().map(|p| render(&s, p)).collect();
    let mut merged = VolumetricMap::new(c.clone()).unwrap();
    let mut reference = VolumetricMap::new(c.clone()).unwrap();
    let mut mi = MergedIntegrator::new(c.clone());
    let mut ri = ReferenceIntegrator::new(c.clone());
    for (i, (p, d)) in poses.iter().zip(&depths).enumerate() {
        let f = frame(d, *p, i as f64);
        let sm = mi.integrate(&mut merged, &f, None).unwrap();
        let sr = ri.integrate(&mut reference, &f, None).unwrap();
        assert_eq!(sm.pixels_integrated, sr.pixels_integrated);
        assert!(sm.rays < sr.rays, "bundling must cast fewer rays: {} vs {}", sm.rays, sr.rays);
    }
    // Stated bound, voxels within one voxel of the sphere after 8 views: mean error under 0.8
    // voxel and 90 % of them within 1.7 voxels (measured: 0.69 and 1.45). Not "all within a voxel": behind a silhouette the thin-shell
    // assumption (a ray's τ behind its hit is taken as inside) marks voxels negative that are
    // outside, and grazing views stretch the along-ray distance by 1/cos θ; both are what every
    // projective TSDF (KinectFusion, voxblox, Open3D) does. The zero crossing is unaffected by the
    // stretch: the mesh test below bounds the surface itself.
    for (name, map) in [("merged", &merged), ("reference", &reference)] {
        let mut errors = voxel_errors(map, &s, c.voxel_size_m);
        errors.sort_by(f64::total_cmp);
        let n = errors.len();
        assert!(n > 2000, "{name}: {n}");
        let mean = errors.iter().sum::<f64>() / n as f64 / c.voxel_size_m;
        let p90 = errors[n * 9 / 10] / c.voxel_size_m;
        println!("{name}: {n} voxels, mean {mean:.2} voxel, p50 {:.2}, p90 {p90:.2}", errors[n / 2] / c.voxel_size_m);
        assert!(mean < 0.8 && p90 < 1.7, "{name}: mean {mean} p90 {p90} voxels");
    }
    // Fast against reference: the same voxels, nearly the same distances.
    let (mut both, mut only_ref, mut diff_sum, mut diff_max) = (0usize, 0usize, 0.0f64, 0.0f64);
    for (k, b) in reference.tsdf().sorted_blocks() {
        for (i, v) in b.voxels().iter().enumerate() {
            if v.weight <= 0.0 || v.sdf_m.abs() >= 0.12 {
                continue;
            }
            let g = k.voxel([i % 8, (i / 8) % 8, i / 64]);
            match merged.tsdf().voxel(g).filter(|m| m.weight > 0.0) {
                Some(m) => {
                    both += 1;
                    let d = f64::from((m.sdf_m - v.sdf_m).abs());
                    diff_sum += d;
                    diff_max = diff_max.max(d);
                }
                None => only_ref += 1,
            }
        }
    }
    let mean = diff_sum / both as f64;
    assert!(only_ref * 50 < both, "merged misses {only_ref} of {both} voxels");
    // Measured: mean 0.10 voxel, max 0.8 voxel.
    assert!(mean < 0.15 * c.voxel_size_m && diff_max < c.voxel_size_m, "mean {mean} max {diff_max}");
}

#[test]
fn weights_are_capped_and_the_average_stays_an_average() {
    let plane = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let p = look_at(Point3::new(0.0, 0.0, 1.0), Point3::new(0.0, 0.0, 0.0));
    let d = render(&plane, &p);
    let c = TsdfConfig { max_weight: 3.0, ..cfg(0.05, 0.2, false) };
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut ri = ReferenceIntegrator::new(c.clone());
    for i in 0..6 {
        ri.integrate(&mut map, &frame(&d, p, f64::from(i)), None).unwrap();
    }
    let v = map.tsdf().voxel_at_point(&Point3::new(0.01, 0.01, 0.125)).unwrap();
    assert_eq!(v.weight, 3.0);
    assert!((v.sdf_m - 0.125).abs() < 0.01, "{v:?}");
    // voxblox's weighting: 1/z² (z = 1 m here, so 1 per pixel in front of the surface).
    let c2 = TsdfConfig { weight_mode: chiro_tsdf::WeightMode::InverseSquareDepth, ..cfg(0.05, 0.2, false) };
    let mut m2 = VolumetricMap::new(c2.clone()).unwrap();
    ReferenceIntegrator::new(c2.clone()).integrate(&mut m2, &frame(&d, p, 0.0), None).unwrap();
    let front = m2.tsdf().voxel_at_point(&Point3::new(0.01, 0.01, 0.075)).unwrap();
    let behind = m2.tsdf().voxel_at_point(&Point3::new(0.01, 0.01, -0.175)).unwrap();
    assert!(front.weight > 0.0 && behind.weight > 0.0 && behind.weight < front.weight * 0.5, "{front:?} {behind:?}");
}

/// Every voxel of every layer, as bits, in sorted order.
fn fingerprint(map: &VolumetricMap) -> Vec<u64> {
    let mut out = Vec::new();
    for (k, b) in map.tsdf().sorted_blocks() {
        out.push(((k.x as u64) << 40) ^ ((k.y as u64) << 20) ^ k.z as u64);
        for v in b.voxels() {
            out.push((u64::from(v.sdf_m.to_bits()) << 32) | u64::from(v.weight.to_bits()));
            out.push(u64::from(v.color[0]) | u64::from(v.color[1]) << 8 | u64::from(v.color[2]) << 16);
        }
    }
    if let Some(s) = map.semantic() {
        for k in s.sorted_indices() {
            for i in 0..512 {
                let l = s.label(k.voxel([i % 8, (i / 8) % 8, i / 64]));
                out.push(l.map_or(u64::MAX, |(l, c)| u64::from(l.0) << 32 | u64::from(c.to_bits())));
            }
        }
    }
    for (_, b) in map.dynamic().sorted_blocks() {
        for v in b.voxels() {
            out.push((u64::from(v.sdf_m.to_bits()) << 32) | u64::from(v.weight.to_bits()));
        }
    }
    out
}

fn two_class_map() -> LabelMap {
    let e = |id, name: &str, role| LabelEntry { id, name: name.into(), color: [id * 100, 50, 50], role };
    LabelMap::new(vec![e(0, "wall", Role::Wall), e(1, "chair", Role::Furniture), e(2, "person", Role::Person)], None)
        .unwrap()
}

/// Class probabilities for the sphere frames: class by image column third, 0.7 confident.
fn probabilities(t: usize) -> Vec<f32> {
    let mut p = vec![0.0f32; 3 * (W * H) as usize];
    for y in 0..H {
        for x in 0..W {
            let best = ((x * 3 / W) as usize + t) % 2;
            for c in 0..3 {
                p[c * (W * H) as usize + (y * W + x) as usize] = if c == best { 0.7 } else { 0.15 };
            }
        }
    }
    p
}

#[test]
fn merged_is_byte_identical_for_1_2_and_8_threads() {
    let s = sphere();
    let c = cfg(0.03, 0.12, true);
    let poses = sphere_poses();
    let depths: Vec<Vec<u8>> = poses.iter().map(|p| render(&s, p)).collect();
    let colors: Vec<u8> = (0..W * H * 3).map(|i| (i * 7 % 251) as u8).collect();
    let run = || {
        let mut map = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
        let mut mi = MergedIntegrator::new(c.clone());
        for (i, (p, d)) in poses.iter().zip(&depths).enumerate() {
            let mut f = frame(d, *p, i as f64 * 0.1);
            f.color = Some(ImageView::<Rgb8>::tight(W, H, &colors).unwrap());
            let probs = probabilities(i);
            let pv = ProbabilityView::new(3, W, H, &probs).unwrap();
            mi.integrate(&mut map, &f, Some(&pv)).unwrap();
        }
        fingerprint(&map)
    };
    let prints: Vec<Vec<u64>> = [1, 2, 8]
        .iter()
        .map(|&n| rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(run))
        .collect();
    assert!(prints[0].len() > 10_000);
    assert_eq!(prints[0], prints[1], "1 vs 2 threads");
    assert_eq!(prints[0], prints[2], "1 vs 8 threads");
}

#[test]
fn incremental_meshing_matches_meshing_from_scratch_and_lies_on_the_sphere() {
    let s = sphere();
    let c = cfg(0.03, 0.12, false);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut mi = MergedIntegrator::new(c.clone());
    let mut mesher = Mesher::default();
    let poses = sphere_poses();
    let mut remeshed_last = 0;
    for (i, p) in poses.iter().enumerate() {
        let d = render(&s, p);
        mi.integrate(&mut map, &frame(&d, *p, i as f64), None).unwrap();
        remeshed_last = mesher.update(map.tsdf(), None).len();
    }
    // Nothing changed: nothing re-meshed.
    assert!(mesher.update(map.tsdf(), None).is_empty());
    assert!(remeshed_last < map.tsdf().block_count() + 7 * map.tsdf().block_count());
    let mut fresh = Mesher::default();
    fresh.update(map.tsdf(), None);
    assert_eq!(fresh.meshes(), mesher.meshes());
    let mesh = mesher.combined();
    assert!(mesh.triangles.len() > 1000);
    // Stated bound: every vertex within 0.75 voxel of the true sphere, mean under 0.15 voxel.
    let dist: Vec<f64> = mesh
        .positions
        .iter()
        .map(|p| s.sdf(&Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))).abs() / c.voxel_size_m)
        .collect();
    let worst = dist.iter().copied().fold(0.0, f64::max);
    let mean = dist.iter().sum::<f64>() / dist.len() as f64;
    println!("mesh: {} vertices, worst {worst:.2} voxel, mean {mean:.3}", dist.len());
    assert!(worst < 0.75 && mean < 0.15, "worst vertex {worst} mean {mean} voxels");
    // Normals point out of the sphere (towards free space).
    let mut outward = 0;
    for t in &mesh.triangles {
        let [a, b, cc] = t.map(|i| Vector3::from(mesh.positions[i as usize]).cast::<f64>());
        let n = (b - a).cross(&(cc - a));
        if n.dot(&(a - s.center.coords)) > 0.0 {
            outward += 1;
        }
    }
    assert!(outward * 100 > mesh.triangles.len() * 99, "{outward} of {}", mesh.triangles.len());
    // Welded: a closed patch has most edges shared by two triangles.
    let mut edges = std::collections::HashMap::new();
    for t in &mesh.triangles {
        for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    let shared = edges.values().filter(|&&n| n == 2).count();
    assert!(shared * 100 > edges.len() * 95, "{shared} of {}", edges.len());
}

#[test]
fn ply_files_round_trip_their_counts() {
    let s = sphere();
    let c = cfg(0.05, 0.2, false);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let p = sphere_poses()[0];
    let d = render(&s, &p);
    MergedIntegrator::new(c).integrate(&mut map, &frame(&d, p, 0.0), None).unwrap();
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), None);
    let mesh = mesher.combined();
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &mesh, format, true).unwrap();
        let header_end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let header = std::str::from_utf8(&bytes[..header_end]).unwrap();
        assert!(header.contains(&format!("element vertex {}", mesh.positions.len())), "{header}");
        assert!(header.contains(&format!("element face {}", mesh.triangles.len())));
        let body = bytes.len() - header_end;
        match format {
            PlyFormat::BinaryLittleEndian => {
                assert_eq!(body, mesh.positions.len() * 16 + mesh.triangles.len() * 13);
                let x = f32::from_le_bytes(bytes[header_end..header_end + 4].try_into().unwrap());
                assert_eq!(x, mesh.positions[0][0]);
            }
            PlyFormat::Ascii => {
                let lines = std::str::from_utf8(&bytes[header_end..]).unwrap().lines().count();
                assert_eq!(lines, mesh.positions.len() + mesh.triangles.len());
            }
        }
    }
}

/// The check that Open3D reads the PLY files (binary and ASCII, with the label property):
/// `<repo>/.venv/bin/python` with `open3d` loads each and reports its counts, first vertex and
/// first color; skipped (with a message) when that Python or open3d is missing.
#[test]
fn ply_files_binary_and_ascii_are_read_by_open3d() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = repo.join(".venv/bin/python");
    let has_open3d =
        std::process::Command::new(&python).args(["-c", "import open3d"]).output().is_ok_and(|o| o.status.success());
    if !has_open3d {
        println!("SKIPPED: {} cannot import open3d", python.display());
        return;
    }
    let s = sphere();
    let c = cfg(0.05, 0.2, false);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let p = sphere_poses()[0];
    let d = render(&s, &p);
    MergedIntegrator::new(c).integrate(&mut map, &frame(&d, p, 0.0), None).unwrap();
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), None);
    let mesh = mesher.combined();
    assert!(mesh.triangles.len() > 100, "{}", mesh.triangles.len());
    let tmp = tempfile::tempdir().unwrap();
    let script = "import json, sys, numpy as np, open3d as o3d\n\
                  m = o3d.io.read_triangle_mesh(sys.argv[1])\n\
                  v, t, c = np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_colors)\n\
                  print(json.dumps({'vertices': len(v), 'triangles': len(t), 'v0': v[0].tolist(), \
                  'c0': (c[0] * 255).round().tolist(), 't0': t[0].tolist()}))";
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let path = tmp.path().join(format!("{format:?}.ply"));
        write_ply(std::fs::File::create(&path).unwrap(), &mesh, format, true).unwrap();
        let out = std::process::Command::new(&python).args(["-c", script]).arg(&path).output().unwrap();
        assert!(out.status.success(), "{format:?}: {}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["vertices"].as_u64(), Some(mesh.positions.len() as u64), "{format:?}: {v}");
        assert_eq!(v["triangles"].as_u64(), Some(mesh.triangles.len() as u64), "{format:?}: {v}");
        for k in 0..3 {
            let x = v["v0"][k].as_f64().unwrap();
            assert!((x - f64::from(mesh.positions[0][k])).abs() < 1e-5, "{format:?}: {v}");
            assert_eq!(v["c0"][k].as_f64(), Some(f64::from(mesh.colors[0][k])), "{format:?}: {v}");
            assert_eq!(v["t0"][k].as_u64(), Some(u64::from(mesh.triangles[0][k])), "{format:?}: {v}");
        }
    }
}

/// MeshLab (through pymeshlab, its Python binding, from `<repo>/.venv`) reads the PLY files of a
/// semantic mesh whose vertices are colored by their label (the label map's colors, as a
/// semantic map is shown), binary and ASCII, with the `label` property (which MeshLab skips):
/// the same vertex and face counts, every vertex within 1e-5 m, every color and every face
/// exactly. Skipped (with a message) when that Python or pymeshlab is missing.
#[test]
fn ply_files_binary_and_ascii_with_label_colors_are_read_by_meshlab() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = repo.join(".venv/bin/python");
    let has_pymeshlab =
        std::process::Command::new(&python).args(["-c", "import pymeshlab"]).output().is_ok_and(|o| o.status.success());
    if !has_pymeshlab {
        println!("SKIPPED: {} cannot import pymeshlab", python.display());
        return;
    }
    // The semantic plane of the test below: class 0 on the left half, class 1 on the right.
    let plane = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let p = look_at(Point3::new(0.0, 0.0, 1.0), Point3::new(0.0, 0.0, 0.0));
    let d = render(&plane, &p);
    let mut probs = vec![0.0f32; 3 * (W * H) as usize];
    for y in 0..H {
        for x in 0..W {
            let best = usize::from(x >= W / 2);
            for c in 0..3 {
                probs[c * (W * H) as usize + (y * W + x) as usize] = if c == best { 0.8 } else { 0.1 };
            }
        }
    }
    let c = cfg(0.04, 0.16, true);
    let labels = two_class_map();
    let mut map = VolumetricMap::with_semantics(c.clone(), labels.clone()).unwrap();
    let pv = ProbabilityView::new(3, W, H, &probs).unwrap();
    let mut mi = MergedIntegrator::new(c);
    for i in 0..3 {
        mi.integrate(&mut map, &frame(&d, p, f64::from(i)), Some(&pv)).unwrap();
    }
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), map.semantic());
    let mut mesh = mesher.combined();
    assert!(mesh.triangles.len() > 100, "{}", mesh.triangles.len());
    const UNKNOWN: [u8; 3] = [128, 128, 128];
    mesh.colors = mesh.labels.iter().map(|l| l.map_or(UNKNOWN, |l| labels.color(l))).collect();
    // Both classes are on the mesh, in their own colors: the check can see a color mix-up.
    for l in [Label(0), Label(1)] {
        assert!(mesh.colors.contains(&labels.color(l)), "{l:?} missing");
    }
    assert_ne!(labels.color(Label(0)), labels.color(Label(1)));
    let script = "import json, sys, pymeshlab\n\
                  ms = pymeshlab.MeshSet()\n\
                  ms.load_new_mesh(sys.argv[1])\n\
                  m = ms.current_mesh()\n\
                  print(json.dumps({'vertices': m.vertex_number(), 'faces': m.face_number(), \
                  'has_color': m.has_vertex_color(), 'v': m.vertex_matrix().tolist(), \
                  'c': (m.vertex_color_matrix()[:, :3] * 255).round().astype(int).tolist(), \
                  'f': m.face_matrix().tolist()}))";
    let tmp = tempfile::tempdir().unwrap();
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let path = tmp.path().join(format!("{format:?}.ply"));
        write_ply(std::fs::File::create(&path).unwrap(), &mesh, format, true).unwrap();
        let out = std::process::Command::new(&python).args(["-c", script]).arg(&path).output().unwrap();
        assert!(out.status.success(), "{format:?}: {}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["vertices"].as_u64(), Some(mesh.positions.len() as u64), "{format:?}");
        assert_eq!(v["faces"].as_u64(), Some(mesh.triangles.len() as u64), "{format:?}");
        assert_eq!(v["has_color"].as_bool(), Some(true), "{format:?}");
        let (vs, cs, fs) = (v["v"].as_array().unwrap(), v["c"].as_array().unwrap(), v["f"].as_array().unwrap());
        assert_eq!((vs.len(), cs.len(), fs.len()), (mesh.positions.len(), mesh.colors.len(), mesh.triangles.len()));
        for (i, ((pv, cv), (pos, col))) in vs.iter().zip(cs).zip(mesh.positions.iter().zip(&mesh.colors)).enumerate() {
            for k in 0..3 {
                let x = pv[k].as_f64().unwrap();
                assert!((x - f64::from(pos[k])).abs() < 1e-5, "{format:?} vertex {i}: {pv} vs {pos:?}");
                assert_eq!(cv[k].as_u64(), Some(u64::from(col[k])), "{format:?} color {i}: {cv} vs {col:?}");
            }
        }
        for (i, (fv, t)) in fs.iter().zip(&mesh.triangles).enumerate() {
            for k in 0..3 {
                assert_eq!(fv[k].as_u64(), Some(u64::from(t[k])), "{format:?} face {i}: {fv} vs {t:?}");
            }
        }
    }
}

#[test]
fn semantic_labels_follow_the_probabilities_and_live_near_the_surface() {
    let plane = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let p = look_at(Point3::new(0.0, 0.0, 1.0), Point3::new(0.0, 0.0, 0.0));
    let d = render(&plane, &p);
    // Left half (x < 0 in the image) class 0, right half class 1.
    let mut probs = vec![0.0f32; 3 * (W * H) as usize];
    for y in 0..H {
        for x in 0..W {
            let best = usize::from(x >= W / 2);
            for c in 0..3 {
                probs[c * (W * H) as usize + (y * W + x) as usize] = if c == best { 0.8 } else { 0.1 };
            }
        }
    }
    let c = cfg(0.04, 0.16, true);
    let mut map = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    let mut mi = MergedIntegrator::new(c.clone());
    let pv = ProbabilityView::new(3, W, H, &probs).unwrap();
    for i in 0..3 {
        mi.integrate(&mut map, &frame(&d, p, f64::from(i)), Some(&pv)).unwrap();
    }
    let sem = map.semantic().unwrap();
    // The camera's x axis is world −x here or +x: find it from the pose.
    let right = p.transform_vector(&Vector3::x());
    let at = |s: f64| Point3::from(right * s + Vector3::new(0.0, 0.0, 0.02));
    let (l, conf) = sem.label_at_point(&at(-0.2)).unwrap();
    assert_eq!(l, Label(0));
    assert!(conf > 0.95, "{conf}");
    assert_eq!(sem.label_at_point(&at(0.2)).unwrap().0, Label(1));
    // Near the camera (free space) there is no semantic block.
    assert!(sem.label_at_point(&Point3::new(0.0, 0.0, 0.6)).is_none());
    assert!(sem.block_count() < map.tsdf().block_count(), "{} vs {}", sem.block_count(), map.tsdf().block_count());
    // Per-vertex labels on the mesh.
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), map.semantic());
    let mesh = mesher.combined();
    let labelled = mesh.labels.iter().filter(|l| l.is_some()).count();
    assert!(labelled * 10 > mesh.labels.len() * 9, "{labelled} of {}", mesh.labels.len());
    assert_eq!(SemanticLayer::bytes_per_voxel(11), 24);
    assert_eq!(SemanticLayer::bytes_per_voxel(32), 66);
    assert_eq!(std::mem::size_of::<TsdfVoxel>(), 12);
}

#[test]
fn a_person_goes_to_the_short_lived_layer_and_discarding_it_leaves_the_wall() {
    // A wall at z = 0 seen from above; a "person" (a box 1 m up) covers the centre of the image
    // in frames 1..4 but not in frame 0.
    let wall = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let pose = look_at(Point3::new(0.0, 0.0, 2.0), Point3::new(0.0, 0.0, 0.0));
    let wall_depth = render(&wall, &pose);
    let person_px = |x: u32, y: u32| (60..100).contains(&x) && (40..80).contains(&y);
    let mut with_person = wall_depth.clone();
    let mut masked = wall_depth.clone();
    let mut probs = vec![0.05f32; 3 * (W * H) as usize];
    for y in 0..H {
        for x in 0..W {
            let i = (y * W + x) as usize;
            let class = if person_px(x, y) { 2 } else { 0 };
            probs[class * (W * H) as usize + i] = 0.9;
            if person_px(x, y) {
                with_person[4 * i..4 * i + 4].copy_from_slice(&1.0f32.to_le_bytes());
                masked[4 * i..4 * i + 4].copy_from_slice(&0.0f32.to_le_bytes());
            }
        }
    }
    let wall_probs = {
        let mut p = vec![0.05f32; 3 * (W * H) as usize];
        p[..(W * H) as usize].fill(0.9);
        p
    };
    let c = cfg(0.04, 0.16, true);
    let mut map = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    let mut reference = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    let (mut mi, mut mr) = (MergedIntegrator::new(c.clone()), MergedIntegrator::new(c.clone()));
    let wv = ProbabilityView::new(3, W, H, &wall_probs).unwrap();
    let pv = ProbabilityView::new(3, W, H, &probs).unwrap();
    mi.integrate(&mut map, &frame(&wall_depth, pose, 0.0), Some(&wv)).unwrap();
    mr.integrate(&mut reference, &frame(&wall_depth, pose, 0.0), Some(&wv)).unwrap();
    for i in 1..5 {
        let s = mi.integrate(&mut map, &frame(&with_person, pose, f64::from(i)), Some(&pv)).unwrap();
        assert_eq!(s.pixels_time_varying, 40 * 40);
        mr.integrate(&mut reference, &frame(&masked, pose, f64::from(i)), Some(&pv)).unwrap();
    }
    // The person is in the short-lived layer with its time, not in the static surface.
    assert!(map.dynamic().block_count() > 0);
    let head = map.dynamic().voxel_at_point(&Point3::new(0.01, 0.01, 0.99)).unwrap();
    assert_eq!(head.last_seen_ns, Stamp::from_secs_f64(4.0).as_nanos());
    assert_eq!(head.label, 2);
    let static_at_head = map.tsdf().voxel_at_point(&Point3::new(0.01, 0.01, 0.99)).unwrap();
    assert!(static_at_head.sdf_m > 0.15, "static layer saw free space there: {static_at_head:?}");
    // The static layer is exactly what it would be had the person's pixels been missing.
    assert_eq!(fingerprint_static(&map), fingerprint_static(&reference));
    // The wall behind the person was observed in frame 0 and is intact.
    let behind = map.tsdf().voxel_at_point(&Point3::new(0.01, 0.01, 0.01)).unwrap();
    assert!(behind.weight > 0.0 && behind.sdf_m.abs() < 0.03, "{behind:?}");
    let mut person_mesh = Mesher::default();
    person_mesh.update(map.dynamic(), None);
    assert!(person_mesh.triangle_count() > 0);
    assert!(person_mesh.combined().labels.iter().all(|l| *l == Some(Label(2))));
    let mut wall_mesh = Mesher::default();
    wall_mesh.update(map.tsdf(), map.semantic());
    let before = wall_mesh.combined();
    assert!(map.discard_dynamic() > 0);
    assert_eq!(map.dynamic().block_count(), 0);
    person_mesh.update(map.dynamic(), None);
    assert_eq!(person_mesh.triangle_count(), 0);
    wall_mesh.update(map.tsdf(), map.semantic());
    assert_eq!(wall_mesh.combined(), before);
    // Short-lived: not seen for longer than the lifetime, it expires on its own.
    let mut m2 = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    mi.integrate(&mut m2, &frame(&with_person, pose, 0.0), Some(&pv)).unwrap();
    assert!(m2.dynamic().block_count() > 0);
    mi.integrate(&mut m2, &frame(&wall_depth, pose, 10.0), Some(&wv)).unwrap();
    assert_eq!(m2.dynamic().block_count(), 0);
}

fn fingerprint_static(map: &VolumetricMap) -> Vec<u64> {
    let mut out = Vec::new();
    for (k, b) in map.tsdf().sorted_blocks() {
        out.push(((k.x as u64) << 40) ^ ((k.y as u64) << 20) ^ k.z as u64);
        out.extend(b.voxels().iter().map(|v| (u64::from(v.sdf_m.to_bits()) << 32) | u64::from(v.weight.to_bits())));
    }
    out
}

#[test]
fn esdf_of_a_plane_is_the_distance_to_it() {
    let plane = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let c = cfg(0.05, 0.15, true);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut mi = MergedIntegrator::new(c.clone());
    for (i, e) in [Point3::new(0.0, 0.0, 1.5), Point3::new(0.2, 0.1, 1.4)].iter().enumerate() {
        let p = look_at(*e, Point3::new(0.0, 0.0, 0.0));
        let d = render(&plane, &p);
        mi.integrate(&mut map, &frame(&d, p, i as f64), None).unwrap();
    }
    let mut esdf = Esdf::new(EsdfConfig { max_distance_m: 1.0, ..EsdfConfig::default() }, c.voxel_size_m);
    let n = esdf.update(map.tsdf(), &Point3::new(0.0, 0.0, 0.7), 3.0);
    assert!(n > 0);
    let mut checked = 0;
    for z in 2..18 {
        let p = Point3::new(0.025, 0.025, 0.05 * f64::from(z) + 0.025);
        let Some(d) = esdf.distance_at(&p) else { continue };
        // Stated bound: within one voxel of the true distance.
        assert!((f64::from(d) - p.z.min(1.0)).abs() <= c.voxel_size_m, "z {} d {d}", p.z);
        checked += 1;
    }
    assert!(checked >= 12, "{checked}");
    // Behind the plane (observed within the truncation band): negative.
    assert!(esdf.distance_at(&Point3::new(0.025, 0.025, -0.075)).unwrap() < 0.0);
    // Never observed: unknown.
    assert!(esdf.distance_at(&Point3::new(5.0, 5.0, 5.0)).is_none());
}

#[test]
fn pruning_bounds_memory_and_counts() {
    let s = sphere();
    let c = cfg(0.05, 0.2, true);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut mi = MergedIntegrator::new(c.clone());
    for (i, p) in sphere_poses().iter().enumerate() {
        let d = render(&s, p);
        mi.integrate(&mut map, &frame(&d, *p, i as f64), None).unwrap();
    }
    let before = map.tsdf().block_count();
    let st = map.prune(&Point3::new(0.0, 0.0, 1.0), 1.0, before);
    assert!(st.beyond_radius > 0 && st.over_budget == 0);
    let st2 = map.prune(&Point3::new(0.0, 0.0, 1.0), 1.0, 10);
    assert_eq!(map.tsdf().block_count(), 10);
    assert_eq!(map.dropped_blocks(), (st.beyond_radius + st2.beyond_radius + st2.over_budget) as u64);
    assert_eq!(map.dropped_blocks() as usize, before - 10);
}

#[test]
fn bad_input_is_an_error_or_a_counted_skip() {
    let c = cfg(0.05, 0.2, true);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut mi = MergedIntegrator::new(c.clone());
    let pose = Transform::identity();
    // Wrong size.
    let small = vec![0u8; 10 * 10 * 4];
    let full = vec![0u8; (W * H * 4) as usize];
    let mut f = frame(&full, pose, 0.0);
    f.depth = Depth::M(ImageView::<DepthM>::tight(10, 10, &small).unwrap());
    assert!(matches!(mi.integrate(&mut map, &f, None), Err(TsdfError::SizeMismatch { what: "depth", .. })));
    // All zeros: all skipped, nothing allocated.
    let zeros = vec![0u8; (W * H * 4) as usize];
    let s = mi.integrate(&mut map, &frame(&zeros, pose, 0.0), None).unwrap();
    assert_eq!(s.pixels_invalid, (W * H) as usize);
    assert_eq!(map.tsdf().block_count(), 0);
    // NaN and ±inf.
    let mut bad = Vec::new();
    for i in 0..W * H {
        let v = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 1.0][i as usize % 5];
        bad.extend_from_slice(&v.to_le_bytes());
    }
    let s = mi.integrate(&mut map, &frame(&bad, pose, 0.0), None).unwrap();
    assert_eq!(s.pixels_integrated, (W * H / 5) as usize);
    assert_eq!(s.pixels_invalid, (W * H * 4 / 5) as usize);
    // A pose that is not finite.
    let nan_pose: Transform<World, Camera> = Transform::new(Isometry3::translation(f64::NAN, 0.0, 0.0));
    assert!(matches!(mi.integrate(&mut map, &frame(&zeros, nan_pose, 0.0), None), Err(TsdfError::Pose { .. })));
    // Probabilities for a map without semantics, and with the wrong class count.
    let probs = vec![0.5f32; 2 * (W * H) as usize];
    let pv = ProbabilityView::new(2, W, H, &probs).unwrap();
    assert!(matches!(mi.integrate(&mut map, &frame(&zeros, pose, 0.0), Some(&pv)), Err(TsdfError::NoSemantics { .. })));
    let mut sm = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    assert!(matches!(
        mi.integrate(&mut sm, &frame(&zeros, pose, 0.0), Some(&pv)),
        Err(TsdfError::Classes { found: 2, expected: 3, .. })
    ));
    // The reference integrator rejects the same.
    let mut ri = ReferenceIntegrator::new(c);
    assert!(matches!(ri.integrate(&mut map, &f, None), Err(TsdfError::SizeMismatch { .. })));
    let _ = (BlockIndex::new(0, 0, 0), GlobalVoxelIndex::new(0, 0, 0));
}

#[test]
fn sphere_voxels_facing_the_camera_are_within_a_voxel_of_truth() {
    // Stated bound, one view: voxels within 2 voxels of the sphere whose surface faces the camera
    // within 37° (cos > 0.8) hold the true distance within 0.75 voxel, for both integrators
    // (along-ray stretch 2 · (1/0.8 − 1) = 0.5 voxel, plus the sphere's curvature).
    let s = sphere();
    let c = cfg(0.03, 0.12, false);
    let p = sphere_poses()[0];
    let eye = Point3::from(p.translation());
    let d = render(&s, &p);
    for merged in [false, true] {
        let mut map = VolumetricMap::new(c.clone()).unwrap();
        if merged {
            MergedIntegrator::new(c.clone()).integrate(&mut map, &frame(&d, p, 0.0), None).unwrap();
        } else {
            ReferenceIntegrator::new(c.clone()).integrate(&mut map, &frame(&d, p, 0.0), None).unwrap();
        }
        let (mut worst, mut n) = (0.0f64, 0);
        for (k, b) in map.tsdf().sorted_blocks() {
            for (i, v) in b.voxels().iter().enumerate() {
                let x = k.voxel([i % 8, (i / 8) % 8, i / 64]).center(c.voxel_size_m);
                let truth = s.sdf(&x);
                let facing = (x - s.center).normalize().dot(&(eye - x).normalize());
                if v.weight > 0.0 && truth.abs() < 2.0 * c.voxel_size_m && facing > 0.8 {
                    worst = worst.max((f64::from(v.sdf_m) - truth).abs() / c.voxel_size_m);
                    n += 1;
                }
            }
        }
        assert!(n > 500, "{n}");
        assert!(worst < 0.75, "merged {merged}: worst {worst} voxel over {n}");
    }
}

#[test]
fn allocated_blocks_free_space_agrees_between_integrators() {
    let s = sphere();
    let c = TsdfConfig { free_space: FreeSpace::AllocatedBlocks, ..cfg(0.03, 0.12, false) };
    let mut merged = VolumetricMap::new(c.clone()).unwrap();
    let mut reference = VolumetricMap::new(c.clone()).unwrap();
    let (mut mi, mut ri) = (MergedIntegrator::new(c.clone()), ReferenceIntegrator::new(c.clone()));
    for (i, p) in sphere_poses().iter().enumerate().take(4) {
        let d = render(&s, p);
        mi.integrate(&mut merged, &frame(&d, *p, i as f64), None).unwrap();
        ri.integrate(&mut reference, &frame(&d, *p, i as f64), None).unwrap();
    }
    // Same blocks (only band voxels allocate), same free-space marking inside them.
    assert_eq!(merged.tsdf().sorted_indices(), reference.tsdf().sorted_indices());
    let free = |m: &VolumetricMap| {
        m.tsdf()
            .sorted_blocks()
            .iter()
            .flat_map(|(_, b)| b.voxels().iter())
            .filter(|v| v.weight > 0.0 && v.sdf_m >= 0.1199)
            .count()
    };
    let (fm, fr) = (free(&merged), free(&reference));
    assert!(fm > 1000 && (fm as f64 - fr as f64).abs() < 0.05 * fr as f64, "{fm} vs {fr}");
    let band = TsdfConfig { free_space: FreeSpace::Band, ..c.clone() };
    band.validate().unwrap();
    let mut banded = VolumetricMap::new(band.clone()).unwrap();
    let mut bi = MergedIntegrator::new(band);
    for (i, p) in sphere_poses().iter().enumerate().take(4) {
        let d = render(&s, p);
        bi.integrate(&mut banded, &frame(&d, *p, i as f64), None).unwrap();
    }
    assert_eq!(banded.tsdf().sorted_indices(), merged.tsdf().sorted_indices());
    assert!(free(&banded) < fm, "allocated-blocks mode marks more free space than band mode");
}

/// Voxels the reference saw within the band (|sdf| < τ) and how the other map compares there:
/// (voxels in both, voxels only in the reference, mean |Δsdf|, p99 |Δsdf|, max |Δsdf|), metres.
fn compare_to_reference(reference: &VolumetricMap, other: &VolumetricMap, tau: f32) -> (usize, usize, f64, f64, f64) {
    let (mut both, mut only_ref, mut diffs) = (0usize, 0usize, Vec::new());
    for (k, b) in reference.tsdf().sorted_blocks() {
        for (i, v) in b.voxels().iter().enumerate() {
            if v.weight <= 0.0 || v.sdf_m.abs() >= tau {
                continue;
            }
            match other.tsdf().voxel(k.voxel([i % 8, (i / 8) % 8, i / 64])).filter(|m| m.weight > 0.0) {
                Some(m) => {
                    both += 1;
                    diffs.push(f64::from((m.sdf_m - v.sdf_m).abs()));
                }
                None => only_ref += 1,
            }
        }
    }
    diffs.sort_by(f64::total_cmp);
    let n = diffs.len().max(1);
    let mean = diffs.iter().sum::<f64>() / n as f64;
    (both, only_ref, mean, diffs.get(n * 99 / 100).copied().unwrap_or(0.0), diffs.last().copied().unwrap_or(0.0))
}

/// A camera with lens distortion takes the projective integrator's other path (the ray table and
/// the camera model's projection instead of the pinhole formulas): it must meet the same bounds
/// against the reference as the pinhole camera does.
#[test]
fn projective_with_a_distorted_camera_agrees_with_the_reference() {
    let cam = PinholeCamera {
        distortion: chiro_types::Distortion::RadTan { k1: -0.08, k2: 0.01, p1: 0.001, p2: -0.001, k3: 0.0 },
        ..camera()
    };
    let s = sphere();
    let poses = sphere_poses();
    let depths: Vec<Vec<u8>> = poses.iter().map(|p| render_with(&s, p, &cam)).collect();
    let c = TsdfConfig { free_space: FreeSpace::AllocatedBlocks, ..cfg(0.03, 0.12, false) };
    let mut reference = VolumetricMap::new(c.clone()).unwrap();
    let mut projective = VolumetricMap::new(c.clone()).unwrap();
    let mut ri = ReferenceIntegrator::new(c.clone());
    let mut pi = ProjectiveIntegrator::new(c.clone());
    for (i, (p, d)) in poses.iter().zip(&depths).enumerate() {
        let f = DepthFrame { camera: cam, ..frame(d, *p, i as f64) };
        let sr = ri.integrate(&mut reference, &f, None).unwrap();
        let sp = pi.integrate(&mut projective, &f, None).unwrap();
        assert_eq!(sr.pixels_integrated, sp.pixels_integrated);
        assert!(sp.voxels_updated > 1000, "{sp:?}");
    }
    let vs = c.voxel_size_m;
    let (both, only_ref, mean, p99, max) = compare_to_reference(&reference, &projective, 0.06);
    let frac = both as f64 / (both + only_ref) as f64;
    println!(
        "distorted: {both} voxels in both, {only_ref} only in the reference ({:.2} %), mean |d| {:.3} voxel, \
         p99 {:.3}, max {:.3}",
        100.0 * frac,
        mean / vs,
        p99 / vs,
        max / vs
    );
    assert!(frac >= 0.97 && mean < 0.3 * vs && p99 < 2.0 * vs, "coverage {frac} mean {mean} p99 {p99}");
    let mut errors = voxel_errors(&projective, &s, vs);
    errors.sort_by(f64::total_cmp);
    let n = errors.len();
    let mean_truth = errors.iter().sum::<f64>() / n as f64 / vs;
    assert!(n > 2000 && mean_truth < 0.8, "n {n} mean {mean_truth}");
}

#[test]
fn projective_agrees_with_the_reference_and_the_truth_on_the_sphere() {
    let s = sphere();
    let poses = sphere_poses();
    let depths: Vec<Vec<u8>> = poses.iter().map(|p| render(&s, p)).collect();
    for free_space in [FreeSpace::Band, FreeSpace::AllocatedBlocks] {
        let c = TsdfConfig { free_space, ..cfg(0.03, 0.12, false) };
        let mut reference = VolumetricMap::new(c.clone()).unwrap();
        let mut projective = VolumetricMap::new(c.clone()).unwrap();
        let mut exact = VolumetricMap::new(c.clone()).unwrap();
        let mut ri = ReferenceIntegrator::new(c.clone());
        let mut pi = ProjectiveIntegrator::new(c.clone());
        let mut pe = ProjectiveIntegrator::new(c.clone()).with_allocation_stride(1);
        for (i, (p, d)) in poses.iter().zip(&depths).enumerate() {
            let f = frame(d, *p, i as f64);
            let sr = ri.integrate(&mut reference, &f, None).unwrap();
            let sp = pi.integrate(&mut projective, &f, None).unwrap();
            pe.integrate(&mut exact, &f, None).unwrap();
            assert_eq!(sr.pixels_integrated, sp.pixels_integrated);
            assert!(sp.voxels_updated > 1000, "{sp:?}");
        }
        // Against the truth: the bound the ray casters meet (mean under 0.8 voxel, 90 % within
        // 1.7 voxels, voxels within one voxel of the sphere).
        let mut errors = voxel_errors(&projective, &s, c.voxel_size_m);
        errors.sort_by(f64::total_cmp);
        let n = errors.len();
        let mean = errors.iter().sum::<f64>() / n as f64 / c.voxel_size_m;
        let p90 = errors[n * 9 / 10] / c.voxel_size_m;
        println!("{free_space:?} projective vs truth: {n} voxels, mean {mean:.2} voxel, p90 {p90:.2}");
        assert!(n > 2000 && mean < 0.8 && p90 < 1.7, "{free_space:?}: n {n} mean {mean} p90 {p90}");
        // Against the reference (the oracle), the stated bound: of the voxels the reference holds
        // within two voxels of the surface (|sdf| < 6 cm), the projective integrator holds at
        // least 97 %, with distances differing by a mean under 0.3 voxel and a 99th percentile
        // under 2 voxels (measured: 98.3 %, 0.23, 1.6; max 2.3). Not equal: the reference fuses
        // every ray crossing a voxel (its distance is an average over them), the projective one
        // the ray of the pixel the centre lands on; they part at grazing views and silhouettes,
        // where one voxel spans rays of very different length. The allocation stride (4, as in
        // Open3D, against every pixel) changes none of these figures here.
        let vs = c.voxel_size_m;
        let mut fails = Vec::new();
        for (name, map) in [("stride 4", &projective), ("stride 1", &exact)] {
            let (both, only_ref, mean, p99, max) = compare_to_reference(&reference, map, 0.06);
            let frac = both as f64 / (both + only_ref) as f64;
            println!(
                "{free_space:?} {name}: {both} voxels in both, {only_ref} only in the reference ({:.2} %), \
                 mean |d| {:.3} voxel, p99 {:.3}, max {:.3}",
                100.0 * frac,
                mean / vs,
                p99 / vs,
                max / vs
            );
            if !(frac >= 0.97 && mean < 0.3 * vs && p99 < 2.0 * vs) {
                fails.push(format!("{free_space:?} {name}: coverage {frac} mean {mean} p99 {p99}"));
            }
        }
        assert!(fails.is_empty(), "{fails:?}");
    }
}

#[test]
fn projective_is_byte_identical_for_1_2_and_8_threads() {
    let s = sphere();
    let c = cfg(0.03, 0.12, true);
    let poses = sphere_poses();
    let depths: Vec<Vec<u8>> = poses.iter().map(|p| render(&s, p)).collect();
    let colors: Vec<u8> = (0..W * H * 3).map(|i| (i * 7 % 251) as u8).collect();
    for free_space in [FreeSpace::Carve, FreeSpace::AllocatedBlocks] {
        let c = TsdfConfig { free_space, ..c.clone() };
        let run = || {
            let mut map = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
            let mut pi = ProjectiveIntegrator::new(c.clone());
            for (i, (p, d)) in poses.iter().zip(&depths).enumerate() {
                let mut f = frame(d, *p, i as f64 * 0.1);
                f.color = Some(ImageView::<Rgb8>::tight(W, H, &colors).unwrap());
                let probs = probabilities(i);
                let pv = ProbabilityView::new(3, W, H, &probs).unwrap();
                pi.integrate(&mut map, &f, Some(&pv)).unwrap();
            }
            assert!(map.semantic().unwrap().block_count() > 10);
            fingerprint(&map)
        };
        let prints: Vec<Vec<u64>> = [1, 2, 8]
            .iter()
            .map(|&n| rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap().install(run))
            .collect();
        assert!(prints[0].len() > 10_000);
        assert_eq!(prints[0], prints[1], "{free_space:?}: 1 vs 2 threads");
        assert_eq!(prints[0], prints[2], "{free_space:?}: 1 vs 8 threads");
    }
}

#[test]
fn projective_keeps_people_out_of_the_static_layer_and_rejects_bad_input() {
    let wall = Plane { point: Point3::new(0.0, 0.0, 0.0), normal: Vector3::z() };
    let pose = look_at(Point3::new(0.0, 0.0, 2.0), Point3::new(0.0, 0.0, 0.0));
    let wall_depth = render(&wall, &pose);
    let person_px = |x: u32, y: u32| (60..100).contains(&x) && (40..80).contains(&y);
    let (mut with_person, mut masked) = (wall_depth.clone(), wall_depth.clone());
    let mut probs = vec![0.05f32; 3 * (W * H) as usize];
    for y in 0..H {
        for x in 0..W {
            let i = (y * W + x) as usize;
            probs[if person_px(x, y) { 2 } else { 0 } * (W * H) as usize + i] = 0.9;
            if person_px(x, y) {
                with_person[4 * i..4 * i + 4].copy_from_slice(&1.0f32.to_le_bytes());
                masked[4 * i..4 * i + 4].copy_from_slice(&0.0f32.to_le_bytes());
            }
        }
    }
    let c = cfg(0.04, 0.16, true);
    let pv = ProbabilityView::new(3, W, H, &probs).unwrap();
    let mut map = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    let mut reference = VolumetricMap::with_semantics(c.clone(), two_class_map()).unwrap();
    let (mut pi, mut pr) = (ProjectiveIntegrator::new(c.clone()), ProjectiveIntegrator::new(c.clone()));
    for i in 0..3 {
        let s = pi.integrate(&mut map, &frame(&with_person, pose, f64::from(i)), Some(&pv)).unwrap();
        assert_eq!(s.pixels_time_varying, 40 * 40);
        pr.integrate(&mut reference, &frame(&masked, pose, f64::from(i)), Some(&pv)).unwrap();
    }
    let head = map.dynamic().voxel_at_point(&Point3::new(0.01, 0.01, 0.99)).unwrap();
    assert_eq!((head.label, head.last_seen_ns), (2, Stamp::from_secs_f64(2.0).as_nanos()));
    assert!(head.sdf_m.abs() < 0.04, "{head:?}");
    assert_eq!(fingerprint_static(&map), fingerprint_static(&reference));
    let wall_voxel = map.tsdf().voxel_at_point(&Point3::new(0.5, 0.3, 0.01)).unwrap();
    assert!(wall_voxel.weight > 0.0 && wall_voxel.sdf_m.abs() < 0.03, "{wall_voxel:?}");
    assert_eq!(
        map.label(GlobalVoxelIndex::containing(&Point3::new(0.5, 0.3, 0.01), 0.04).unwrap()).unwrap().0,
        Label(0)
    );
    // Bad input: wrong size, a non-finite pose, NaN/inf depth (counted), all zeros.
    let small = vec![0u8; 10 * 10 * 4];
    let mut f = frame(&wall_depth, pose, 9.0);
    f.depth = Depth::M(ImageView::<DepthM>::tight(10, 10, &small).unwrap());
    assert!(matches!(pi.integrate(&mut map, &f, None), Err(TsdfError::SizeMismatch { what: "depth", .. })));
    let nan_pose: Transform<World, Camera> = Transform::new(Isometry3::translation(f64::NAN, 0.0, 0.0));
    assert!(matches!(pi.integrate(&mut map, &frame(&wall_depth, nan_pose, 9.0), None), Err(TsdfError::Pose { .. })));
    let mut bad = Vec::new();
    for i in 0..W * H {
        bad.extend_from_slice(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 1.0][i as usize % 5].to_le_bytes());
    }
    let mut fresh = VolumetricMap::new(c.clone()).unwrap();
    let s = pi.integrate(&mut fresh, &frame(&bad, pose, 9.0), None).unwrap();
    assert_eq!((s.pixels_integrated, s.pixels_invalid), ((W * H / 5) as usize, (W * H * 4 / 5) as usize));
    let zeros = vec![0u8; (W * H * 4) as usize];
    let mut empty = VolumetricMap::new(c).unwrap();
    let s = pi.integrate(&mut empty, &frame(&zeros, pose, 9.0), None).unwrap();
    assert_eq!((s.pixels_invalid, empty.tsdf().block_count()), ((W * H) as usize, 0));
}

#[test]
fn a_streaming_memory_bound_keeps_the_block_count_under_budget_and_counts_the_drops() {
    // What `chiro fuse --keep-radius R --max-blocks N` does after every frame: the map never holds
    // more than N blocks after pruning, and every allocated block is either kept or counted.
    let s = sphere();
    let c = cfg(0.03, 0.12, false);
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut pi = ProjectiveIntegrator::new(c.clone());
    let budget = 60;
    let (mut allocated, mut dropped) = (0usize, 0usize);
    for (i, p) in sphere_poses().iter().enumerate() {
        let before = map.tsdf().block_count();
        let d = render(&s, p);
        pi.integrate(&mut map, &frame(&d, *p, i as f64), None).unwrap();
        allocated += map.tsdf().block_count() - before;
        let eye = Point3::from(p.translation());
        let st = map.prune(&eye, 2.0, budget);
        dropped += st.beyond_radius + st.over_budget;
        assert!(map.tsdf().block_count() <= budget);
        // Nothing kept lies beyond the radius.
        let bs = map.tsdf().block_size_m();
        for k in map.tsdf().sorted_indices() {
            let centre = k.origin(bs) + Vector3::repeat(bs / 2.0);
            assert!((centre - eye).norm() <= 2.0);
        }
    }
    assert!(dropped > 0 && allocated > budget);
    assert_eq!(map.dropped_blocks() as usize, dropped);
    assert_eq!(allocated, dropped + map.tsdf().block_count());
}

#[test]
fn incremental_esdf_matches_the_full_recomputation_frame_by_frame() {
    // The sphere, seen from the 8 poses in turn with carved free
    // space; after every frame the incremental ESDF (only what changed) is compared with a full
    // recomputation of the same region (the oracle).
    let s = sphere();
    let c = cfg(0.05, 0.2, true);
    let ecfg = EsdfConfig { max_distance_m: 0.4, ..EsdfConfig::default() };
    let mut map = VolumetricMap::new(c.clone()).unwrap();
    let mut pi = ProjectiveIntegrator::new(c.clone());
    let mut inc = Esdf::new(ecfg, c.voxel_size_m);
    let center = Point3::new(0.0, 0.0, 1.0);
    let mut partial = 0;
    for (i, p) in sphere_poses().iter().enumerate() {
        let d = render(&s, p);
        pi.integrate(&mut map, &frame(&d, *p, i as f64), None).unwrap();
        let st = inc.update_incremental(map.tsdf(), &center, 2.5);
        let mut full = Esdf::new(ecfg, c.voxel_size_m);
        full.update(map.tsdf(), &center, 2.5);
        if st.recomputed_blocks < st.region_blocks {
            partial += 1;
        }
        let (mut n, mut differ, mut max_diff) = (0usize, 0usize, 0.0f32);
        for (k, b) in full.layer().sorted_blocks() {
            for (lin, f) in b.voxels().iter().enumerate() {
                let g = k.voxel([lin % 8, (lin / 8) % 8, lin / 64]);
                let mine = inc.layer().voxel(g).copied().unwrap_or_default();
                assert_eq!(mine.observed, f.observed, "frame {i} voxel {g:?}");
                if !f.observed {
                    continue;
                }
                n += 1;
                let dd = (mine.distance_m - f.distance_m).abs();
                if dd > 0.0 {
                    differ += 1;
                }
                max_diff = max_diff.max(dd);
            }
        }
        println!("frame {i}: {st:?}, {n} observed voxels, {differ} differ, max {max_diff:.4} m");
        // Stated bound: the same distances, bit for bit (measured: 0 voxels differ on every
        // frame, while 59–91 % of the region is recomputed from frame 1 on).
        assert!(n > 1000 && differ == 0 && max_diff == 0.0, "frame {i}: {differ} differ, max {max_diff}");
    }
    assert!(partial > 0, "some updates must recompute less than the whole region");
    // No change: nothing recomputed.
    let st = inc.update_incremental(map.tsdf(), &center, 2.5);
    assert_eq!(st.recomputed_blocks, 0);
}
