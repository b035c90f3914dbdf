//! chiro-sim render speed: one camera frame (RGB, depth, labels, instances) by ray casting the
//! outdoor-to-indoor scene through parry3d's BVH, at 160×120, 320×240 and 640×480; and a
//! baseline arm, the same rays against every triangle (`chiro_sim::render::cast_all_triangles`,
//! Möller–Trumbore, compiled in chiro-sim at the same optimisation level as the BVH cast) at
//! 40×30, beside the BVH at 40×30.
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
                .map(|d| chiro_sim::render::cast_all_triangles(&mesh, &origin, d).map_or(0.0, |h| h.0))
                .sum::<f64>()
        })
    });
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
