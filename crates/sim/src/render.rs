//! Ray casting the scene with parry3d: RGB (procedural texture × lighting + sensor noise),
//! depth (true and measured: noise, range limits, grazing-angle and glass dropouts), class
//! labels and instance ids, one ray per pixel, rows in parallel with rayon.
//!
//! Every pixel is a pure function of (scene, pose, time, frame index, seed, pixel), so the
//! images are identical for any number of threads.

use chiro_types::{DepthMm, ImageView, Label, PinholeCamera, Rgb8};
use nalgebra::{Isometry3, Vector3};
use parry3d::math::Vector as PVec;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{Cuboid, TriMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::scene::{Agent, Class, FACE_NORMALS, STORY_HEIGHT_M, Scene, SurfaceMesh};
use crate::texture::{albedo, gaussian, hash3, sky, unit};
use crate::{SimError, Stamp};

/// Depth-sensor and camera noise (a structured-light / active-stereo RGB-D camera).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthNoise {
    /// Farthest valid depth, m (default 8).
    pub max_range_m: f64,
    /// Nearest valid depth, m (default 0.2).
    pub min_range_m: f64,
    /// Depth noise σ = `sigma_const_m + sigma_quadratic_per_m · z²`: constant part, m
    /// (default 0.0015).
    pub sigma_const_m: f64,
    /// Quadratic part, 1/m (default 0.0012: σ ≈ 6 mm at 2 m, 3 cm at 5 m).
    pub sigma_quadratic_per_m: f64,
    /// Probability that a valid pixel drops out at random (default 0.005).
    pub dropout_probability: f64,
    /// Pixels whose |cos(incidence)| is below this are invalid (default 0.12).
    pub min_incidence_cos: f64,
    /// RGB sensor noise σ, digital numbers of 255 (default 2).
    pub rgb_noise_std_dn: f64,
}

impl Default for DepthNoise {
    fn default() -> Self {
        DepthNoise {
            max_range_m: 8.0,
            min_range_m: 0.2,
            sigma_const_m: 0.0015,
            sigma_quadratic_per_m: 0.0012,
            dropout_probability: 0.005,
            min_incidence_cos: 0.12,
            rgb_noise_std_dn: 2.0,
        }
    }
}

impl DepthNoise {
    /// Positive range checks.
    pub fn validate(&self) -> Result<(), SimError> {
        let checks: [(&'static str, f64, bool, &'static str); 7] = [
            (
                "depth.max_range_m",
                self.max_range_m,
                self.max_range_m > self.min_range_m && self.max_range_m <= 65.0,
                "in (min_range_m, 65]",
            ),
            ("depth.min_range_m", self.min_range_m, self.min_range_m >= 0.0 && self.min_range_m < 5.0, "in [0, 5)"),
            (
                "depth.sigma_const_m",
                self.sigma_const_m,
                self.sigma_const_m >= 0.0 && self.sigma_const_m < 1.0,
                "in [0, 1)",
            ),
            (
                "depth.sigma_quadratic_per_m",
                self.sigma_quadratic_per_m,
                self.sigma_quadratic_per_m >= 0.0 && self.sigma_quadratic_per_m < 1.0,
                "in [0, 1)",
            ),
            (
                "depth.dropout_probability",
                self.dropout_probability,
                self.dropout_probability >= 0.0 && self.dropout_probability <= 1.0,
                "in [0, 1]",
            ),
            (
                "depth.min_incidence_cos",
                self.min_incidence_cos,
                self.min_incidence_cos >= 0.0 && self.min_incidence_cos < 1.0,
                "in [0, 1)",
            ),
            (
                "depth.rgb_noise_std_dn",
                self.rgb_noise_std_dn,
                self.rgb_noise_std_dn >= 0.0 && self.rgb_noise_std_dn <= 50.0,
                "in [0, 50]",
            ),
        ];
        for (field, value, ok, why) in checks {
            if !ok {
                return Err(SimError::Invalid { field, value, why });
            }
        }
        Ok(())
    }
}

/// One rendered camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Exposure time.
    pub stamp: Stamp,
    /// Frame number from 0.
    pub index: u64,
    /// True `world_from_camera` (optical frame) at the exposure.
    pub world_from_camera: Isometry3<f64>,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// RGB8, tight rows.
    pub rgb: Vec<u8>,
    /// Measured depth, u16 millimetres, 0 = no measurement.
    pub depth_mm: Vec<u16>,
    /// True depth (z in the camera frame) of the first surface, m; NaN where the ray meets
    /// nothing (sky). Not limited by the sensor's range.
    pub depth_true_m: Vec<f32>,
    /// Class label per pixel ([`Class`] ids).
    pub labels: Vec<u8>,
    /// Instance id per pixel (0 = sky).
    pub instances: Vec<u16>,
}

impl CameraFrame {
    /// The RGB image as a view.
    pub fn rgb_view(&self) -> Result<ImageView<'_, Rgb8>, chiro_types::ImageError> {
        ImageView::tight(self.width, self.height, &self.rgb)
    }
    /// The measured depth as little-endian u16 bytes (the layout of [`DepthMm`] views).
    pub fn depth_mm_bytes(&self) -> Vec<u8> {
        self.depth_mm.iter().flat_map(|d| d.to_le_bytes()).collect()
    }
    /// The label image as a view.
    pub fn label_view(&self) -> Result<ImageView<'_, Label>, chiro_types::ImageError> {
        ImageView::tight(self.width, self.height, &self.labels)
    }
    /// A [`DepthMm`] view over `bytes` from [`CameraFrame::depth_mm_bytes`].
    pub fn depth_view<'a>(&self, bytes: &'a [u8]) -> Result<ImageView<'a, DepthMm>, chiro_types::ImageError> {
        ImageView::tight(self.width, self.height, bytes)
    }
}

/// One rendered row: RGB, measured depth, true depth, labels, instances.
type RowPlanes = (Vec<u8>, Vec<u16>, Vec<f32>, Vec<u8>, Vec<u16>);

#[derive(Debug, Clone, Copy)]
struct TriInfo {
    class: Class,
    instance: u32,
    face: u8,
}

/// The first surface along a ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Ray parameter (distance for a unit direction), m.
    pub t: f64,
    /// Class of the surface.
    pub class: Class,
    /// Instance id.
    pub instance: u32,
    /// Outward unit normal, world.
    pub normal: Vector3<f64>,
    /// Texture coordinates on the surface, m.
    pub uv: (f64, f64),
    /// Height above the object's base, m.
    pub height_m: f64,
}

/// The ray caster of one scene.
#[derive(Debug)]
pub struct Renderer {
    mesh: TriMesh,
    tris: Vec<TriInfo>,
    agents: Vec<Agent>,
    scene: Scene,
}

fn pv(v: &Vector3<f64>) -> PVec {
    PVec::new(v.x as f32, v.y as f32, v.z as f32)
}

fn nv(v: PVec) -> Vector3<f64> {
    Vector3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z))
}

impl Renderer {
    /// Builds the BVH of the scene's static surfaces.
    pub fn new(scene: &Scene) -> Result<Renderer, SimError> {
        let m = scene.mesh();
        let vertices = m.vertices.iter().map(|v| PVec::new(v[0] as f32, v[1] as f32, v[2] as f32)).collect();
        let mesh = TriMesh::new(vertices, m.triangles.clone()).map_err(|e| SimError::Geometry(format!("{e:?}")))?;
        let tris = m
            .classes
            .iter()
            .zip(&m.instances)
            .zip(&m.faces)
            .map(|((&class, &instance), &face)| TriInfo { class, instance, face })
            .collect();
        Ok(Renderer { mesh, tris, agents: scene.agents.clone(), scene: scene.clone() })
    }

    /// The first static surface along `origin + t·dir` for `t` in `(0, max_t]`.
    pub fn cast_static(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, max_t: f64) -> Option<Hit> {
        let ray = Ray::new(pv(origin), pv(dir));
        let hit = self.mesh.cast_local_ray_and_get_normal(&ray, max_t as f32, false)?;
        let info = self.tris.get(hit.subshape as usize)?;
        let t = f64::from(hit.time_of_impact);
        let p = origin + dir * t;
        let n = FACE_NORMALS[usize::from(info.face)];
        let uv = match info.face {
            0 | 1 => (p.y, p.z),
            2 | 3 => (p.x, p.z),
            _ => (p.x, p.y),
        };
        let height_m = match info.class {
            Class::Tree => p.z,
            _ => p.z.rem_euclid(STORY_HEIGHT_M),
        };
        Some(Hit { t, class: info.class, instance: info.instance, normal: Vector3::from(n), uv, height_m })
    }

    /// The first agent surface along the ray at time `t_s`.
    fn cast_agents(
        &self,
        poses: &[(Vector3<f64>, f64)],
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        max_t: f64,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (agent, (pos, yaw)) in self.agents.iter().zip(poses) {
            let (s, c) = yaw.sin_cos();
            let to_local = |v: &Vector3<f64>| Vector3::new(c * v.x + s * v.y, -s * v.x + c * v.y, v.z);
            let o = to_local(&(origin - pos));
            let d = to_local(dir);
            // Quick reject: the agent's bounding sphere (2 m).
            let closest = o + d * (-o.dot(&d) / d.norm_squared()).max(0.0);
            if (closest - Vector3::new(0.0, 0.0, 0.9)).norm() > 1.2 {
                continue;
            }
            for (pmin, pmax) in &agent.parts {
                let centre = (pmin + pmax) * 0.5;
                let half = (pmax - pmin) * 0.5;
                let cuboid = Cuboid::new(pv(&half));
                let ray = Ray::new(pv(&(o - centre)), pv(&d));
                let limit = best.map_or(max_t, |b| b.t);
                if let Some(h) = cuboid.cast_local_ray_and_get_normal(&ray, limit as f32, true) {
                    let t = f64::from(h.time_of_impact);
                    if t <= 0.0 || t >= limit {
                        continue;
                    }
                    let nl = nv(h.normal);
                    let normal = Vector3::new(c * nl.x - s * nl.y, s * nl.x + c * nl.y, nl.z);
                    let pl = o + d * t;
                    best = Some(Hit {
                        t,
                        class: agent.class,
                        instance: agent.instance,
                        normal,
                        uv: (pl.x + pl.y, pl.z),
                        height_m: pl.z,
                    });
                }
            }
        }
        best
    }

    /// The first surface, static or moving, along the ray at time `t_s` (agents posed then).
    pub fn cast(&self, t_s: f64, origin: &Vector3<f64>, dir: &Vector3<f64>, max_t: f64) -> Option<Hit> {
        let poses: Vec<(Vector3<f64>, f64)> = self.agents.iter().map(|a| a.pose_at(t_s)).collect();
        self.cast_posed(&poses, origin, dir, max_t)
    }

    fn cast_posed(
        &self,
        poses: &[(Vector3<f64>, f64)],
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        max_t: f64,
    ) -> Option<Hit> {
        let s = self.cast_static(origin, dir, max_t);
        let a = self.cast_agents(poses, origin, dir, s.map_or(max_t, |h| h.t));
        match (s, a) {
            (_, Some(a)) => Some(a),
            (s, None) => s,
        }
    }

    /// Classes of every static surface crossed from `origin` along the unit `dir` within
    /// `max_t` (for GNSS signal attenuation), at most `max_hits`.
    pub fn crossings(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, max_t: f64, max_hits: usize) -> Vec<Class> {
        let mut out = Vec::new();
        let mut o = *origin;
        let mut left = max_t;
        while out.len() < max_hits {
            let Some(h) = self.cast_static(&o, dir, left) else { break };
            out.push(h.class);
            let step = h.t + 1e-3;
            o += dir * step;
            left -= step;
            if left <= 0.0 {
                break;
            }
        }
        out
    }

    fn shade(&self, hit: &Hit, p: &Vector3<f64>, view_dir: &Vector3<f64>) -> [f32; 3] {
        let a = albedo(hit.class, hit.instance, hit.uv.0 as f32, hit.uv.1 as f32, hit.height_m as f32);
        let mut n = hit.normal;
        if n.dot(view_dir) > 0.0 {
            n = -n;
        }
        let (light, tint) = if self.scene.is_inside(p) {
            match self.scene.room_at(p) {
                Some(room) => {
                    let l = &room.light;
                    let to = Vector3::from(l.position) - p;
                    let d2 = to.norm_squared().max(1e-6);
                    let lambert = n.dot(&(to / d2.sqrt())).max(0.0);
                    (l.intensity * (0.35 + 0.9 * lambert / (1.0 + d2 / 9.0)), l.tint)
                }
                None => (0.5, [1.0, 1.0, 1.0]),
            }
        } else {
            (0.5 + 0.6 * n.dot(&self.scene.sun_direction).max(0.0), [1.0, 0.98, 0.95])
        };
        [a[0] * (light * tint[0]) as f32, a[1] * (light * tint[1]) as f32, a[2] * (light * tint[2]) as f32]
    }

    /// Renders one frame. `seed` and `frame_index` drive the per-pixel noise; `noise_free`
    /// turns off the random parts (RGB noise, depth noise and random dropouts) but keeps the
    /// sensor's deterministic limits (range, grazing angles, glass).
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &self,
        camera: &PinholeCamera,
        world_from_camera: &Isometry3<f64>,
        t_s: f64,
        stamp: Stamp,
        frame_index: u64,
        noise: &DepthNoise,
        noise_free: bool,
        seed: u64,
    ) -> CameraFrame {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let poses: Vec<(Vector3<f64>, f64)> = self.agents.iter().map(|a| a.pose_at(t_s)).collect();
        let origin = world_from_camera.translation.vector;
        let rot = world_from_camera.rotation;
        let max_t = 200.0;
        let frame_salt = hash3(seed, frame_index, 0xF00D);
        let rows: Vec<RowPlanes> = (0..h)
            .into_par_iter()
            .map(|y| {
                let mut rgb = Vec::with_capacity(3 * w);
                let mut depth_mm = Vec::with_capacity(w);
                let mut depth_true = Vec::with_capacity(w);
                let mut labels = Vec::with_capacity(w);
                let mut instances = Vec::with_capacity(w);
                for x in 0..w {
                    let pixel = (y * w + x) as u64;
                    let ph = hash3(frame_salt, pixel, 1);
                    let d_cam =
                        Vector3::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy, 1.0);
                    let dir = rot * d_cam;
                    let hit = self.cast_posed(&poses, &origin, &dir, max_t);
                    let (color, depth_m, label, instance) = match hit {
                        Some(hit) => {
                            let p = origin + dir * hit.t;
                            let c = self.shade(&hit, &p, &dir);
                            // Sensor validity and noise.
                            let cos_inc = (hit.normal.dot(&dir) / dir.norm()).abs();
                            let z = hit.t;
                            let mut valid = hit.class != Class::Window
                                && z >= noise.min_range_m
                                && z <= noise.max_range_m
                                && cos_inc >= noise.min_incidence_cos;
                            let mut measured = z;
                            if !noise_free && valid {
                                valid = f64::from(unit(hash3(ph, 2, 0))) >= noise.dropout_probability;
                                let sigma = noise.sigma_const_m + noise.sigma_quadratic_per_m * z * z;
                                measured += sigma * f64::from(gaussian(hash3(ph, 3, 0)));
                            }
                            let mm = if valid { (measured * 1000.0).round().clamp(1.0, 65_535.0) as u16 } else { 0 };
                            depth_mm.push(mm);
                            (c, z as f32, hit.class.id(), u16::try_from(hit.instance).unwrap_or(u16::MAX))
                        }
                        None => {
                            depth_mm.push(0);
                            let d = [dir.x as f32, dir.y as f32, dir.z as f32];
                            (sky(d), f32::NAN, Class::Sky.id(), 0)
                        }
                    };
                    for (ch, c) in color.iter().enumerate() {
                        let mut v = c * 255.0;
                        if !noise_free {
                            v += noise.rgb_noise_std_dn as f32 * gaussian(hash3(ph, 10 + ch as u64, 0));
                        }
                        rgb.push(v.round().clamp(0.0, 255.0) as u8);
                    }
                    depth_true.push(depth_m);
                    labels.push(label);
                    instances.push(instance);
                }
                (rgb, depth_mm, depth_true, labels, instances)
            })
            .collect();
        let mut frame = CameraFrame {
            stamp,
            index: frame_index,
            world_from_camera: *world_from_camera,
            width: camera.width,
            height: camera.height,
            rgb: Vec::with_capacity(3 * w * h),
            depth_mm: Vec::with_capacity(w * h),
            depth_true_m: Vec::with_capacity(w * h),
            labels: Vec::with_capacity(w * h),
            instances: Vec::with_capacity(w * h),
        };
        for (rgb, dmm, dt, l, i) in rows {
            frame.rgb.extend(rgb);
            frame.depth_mm.extend(dmm);
            frame.depth_true_m.extend(dt);
            frame.labels.extend(l);
            frame.instances.extend(i);
        }
        frame
    }
}

/// The reference ray cast without an acceleration structure: the nearest hit of
/// `origin + t·dir`, `t > 0`, over every triangle of `mesh` (Möller–Trumbore in f64), as
/// (t, triangle index). The BVH cast ([`Renderer::cast_static`]) must agree with it; the render
/// bench measures both. Triangles with an index outside the vertex list are skipped.
pub fn cast_all_triangles(mesh: &SurfaceMesh, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, usize)> {
    let mut best: Option<(f64, usize)> = None;
    for (i, t) in mesh.triangles.iter().enumerate() {
        let p = |k: usize| mesh.vertices.get(t[k] as usize).map(|v| Vector3::from(*v));
        let (Some(a), Some(b), Some(c)) = (p(0), p(1), p(2)) else { continue };
        let (e1, e2) = (b - a, c - a);
        let pv = dir.cross(&e2);
        let det = e1.dot(&pv);
        if det.abs() < 1e-12 {
            continue;
        }
        let s = origin - a;
        let u = s.dot(&pv) / det;
        let q = s.cross(&e1);
        let v = dir.dot(&q) / det;
        let tt = e2.dot(&q) / det;
        if u >= 0.0 && v >= 0.0 && u + v <= 1.0 && tt > 1e-9 && best.is_none_or(|(bt, _)| tt < bt) {
            best = Some((tt, i));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Scenario;
    use nalgebra::{Translation3, UnitQuaternion};

    fn look(origin: Vector3<f64>, yaw: f64) -> Isometry3<f64> {
        // Camera looking along +x rotated by yaw, level: optical z = forward, x = right, y = down.
        let body = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        let body_from_cam =
            UnitQuaternion::from_matrix(&nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0));
        Isometry3::from_parts(Translation3::from(origin), body * body_from_cam)
    }

    #[test]
    fn depth_and_labels_agree_with_the_mesh() {
        let scene = Scene::generate(Scenario::TwoStoryOffice, 4, [35.7, 139.5, 50.0]);
        let renderer = Renderer::new(&scene).unwrap();
        let mesh = scene.mesh();
        let cam = PinholeCamera::new(48, 36, 30.0, 30.0, 24.0, 18.0).unwrap();
        let pose = look(Vector3::new(2.0, scene.truth.footprint_max[1] / 2.0, 1.35), 0.3);
        let frame = renderer.render(&cam, &pose, 1e6, Stamp::ZERO, 0, &DepthNoise::default(), true, 1);
        let mut checked = 0;
        for y in (0..36).step_by(3) {
            for x in (0..48).step_by(3) {
                let i = y * 48 + x;
                let d_cam = Vector3::new((x as f64 - 24.0) / 30.0, (y as f64 - 18.0) / 30.0, 1.0);
                let dir = pose.rotation * d_cam;
                let truth = cast_all_triangles(&mesh, &pose.translation.vector, &dir);
                let z = frame.depth_true_m[i];
                if frame.labels[i] == Class::Person.id() || frame.labels[i] == Class::Pet.id() {
                    continue;
                }
                match truth {
                    Some((t, tri)) => {
                        assert!((f64::from(z) - t).abs() < 2e-3 * t.max(1.0), "pixel {x},{y}: {z} vs {t}");
                        assert_eq!(frame.labels[i], mesh.classes[tri].id(), "pixel {x},{y}");
                        assert_eq!(u32::from(frame.instances[i]), mesh.instances[tri]);
                        let mm = frame.depth_mm[i];
                        if mm > 0 {
                            assert!((f64::from(mm) / 1000.0 - t).abs() < 2e-3 * t.max(1.0));
                        }
                        checked += 1;
                    }
                    None => assert!(z.is_nan()),
                }
            }
        }
        assert!(checked > 100, "{checked}");
    }

    #[test]
    fn noisy_depth_has_the_modelled_error() {
        let scene = Scene::generate(Scenario::Apartment, 2, [35.7, 139.5, 50.0]);
        let renderer = Renderer::new(&scene).unwrap();
        let cam = PinholeCamera::new(64, 48, 40.0, 40.0, 32.0, 24.0).unwrap();
        let pose = look(Vector3::new(2.0, scene.truth.footprint_max[1] / 2.0, 1.35), 0.0);
        let noise = DepthNoise::default();
        let f = renderer.render(&cam, &pose, 0.0, Stamp::ZERO, 3, &noise, false, 9);
        let (mut sum, mut n, mut invalid) = (0.0, 0usize, 0usize);
        for (mm, t) in f.depth_mm.iter().zip(&f.depth_true_m) {
            if *mm == 0 {
                invalid += 1;
                continue;
            }
            let z = f64::from(*t);
            let sigma = noise.sigma_const_m + noise.sigma_quadratic_per_m * z * z;
            let e = (f64::from(*mm) / 1000.0 - z) / sigma;
            sum += e * e;
            n += 1;
        }
        let rms = (sum / n as f64).sqrt();
        assert!(n > 1000 && (0.85..1.2).contains(&rms), "n {n} normalised rms {rms}");
        assert!(invalid > 0);
        let again = renderer.render(&cam, &pose, 0.0, Stamp::ZERO, 3, &noise, false, 9);
        assert_eq!(f, again);
    }

    #[test]
    fn crossings_count_walls() {
        let scene = Scene::generate(Scenario::TwoStoryOffice, 4, [35.7, 139.5, 50.0]);
        let r = Renderer::new(&scene).unwrap();
        let inside = Vector3::new(2.0, scene.truth.footprint_max[1] / 2.0, 1.35);
        let up = r.crossings(&inside, &Vector3::new(0.0, 0.0, 1.0), 500.0, 20);
        // Ceiling (2 faces of the slab's halves: ceiling, floor) of story 1 and the roof.
        assert!(up.len() >= 4, "{up:?}");
        let outside = Vector3::new(-20.0, 3.0, 1.5);
        assert!(r.crossings(&outside, &Vector3::new(0.0, 0.0, 1.0), 500.0, 20).is_empty());
    }
}
