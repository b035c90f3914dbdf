//! chiro-sim render speed: one camera frame (RGB, depth, labels, instances) by ray casting the
//! outdoor-to-indoor scene through parry3d's BVH, at 160×120, 320×240 and 640×480; and a
//! baseline arm, the same rays against every triangle (Möller–Trumbore) at 40×30, beside the
//! BVH at 40×30.
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::hint::black_box;

use chiro_sim::{SimConfig, Simulation};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;

fn sim(width: u32, height: u32) -> Simulation {
    let config = SimConfig { width, height, duration_s: 30.0, ..SimConfig::default() };
    match Simulation::new(config) {
        Ok(s) => s,
        Err(e) => panic!("simulation: {e}"),
    }
}

/// Nearest hit over all triangles: the reference without acceleration structure.
fn brute_force(vertices: &[[f64; 3]], triangles: &[[u32; 3]], o: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
    let mut best = f64::INFINITY;
    for t in triangles {
        let p = |k: usize| Vector3::from(vertices[t[k] as usize]);
        let (a, b, c) = (p(0), p(1), p(2));
        let (e1, e2) = (b - a, c - a);
        let pv = d.cross(&e2);
        let det = e1.dot(&pv);
        if det.abs() < 1e-12 {
            continue;
        }
        let s = o - a;
        let u = s.dot(&pv) / det;
        let q = s.cross(&e1);
        let v = d.dot(&q) / det;
        let tt = e2.dot(&q) / det;
        if u >= 0.0 && v >= 0.0 && u + v <= 1.0 && tt > 1e-9 && tt < best {
            best = tt;
        }
    }
    best
}

fn render(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim_render_frame");
    group.sample_size(10);
    for (w, h) in [(160u32, 120u32), (320, 240), (640, 480)] {
        let s = sim(w, h);
        // Frame 250: 25 s in, inside the building.
        group.bench_with_input(BenchmarkId::from_parameter(format!("{w}x{h}")), &s, |b, s| {
            b.iter(|| black_box(s.render_frame(250)))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("sim_raycast_40x30");
    group.sample_size(10);
    let s = sim(40, 30);
    let pose = s.world_from_camera(25.0);
    let cam = *s.camera();
    let rays: Vec<Vector3<f64>> = (0..30)
        .flat_map(|y| (0..40).map(move |x| (f64::from(x), f64::from(y))))
        .map(|(x, y)| pose.rotation * Vector3::new((x - cam.cx) / cam.fx, (y - cam.cy) / cam.fy, 1.0))
        .collect();
    let origin = pose.translation.vector;
    let mesh = s.scene().mesh();
    group.bench_function("bvh_parry3d", |b| {
        b.iter(|| rays.iter().map(|d| s.renderer().cast_static(&origin, d, 200.0).map_or(0.0, |h| h.t)).sum::<f64>())
    });
    group.bench_function("baseline_all_triangles", |b| {
        b.iter(|| {
            rays.iter()
                .map(|d| brute_force(&mesh.vertices, &mesh.triangles, &origin, d))
                .filter(|t| t.is_finite())
                .sum::<f64>()
        })
    });
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
