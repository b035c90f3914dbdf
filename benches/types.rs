//! chiro-types hot paths: depth conversion over a view (row iteration vs per-pixel `get`,
//! the simple reference) and geodetic conversion.

use chiro_types::geo::Geodetic;
use chiro_types::{DepthMm, ImageView};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::Vector3;
use std::hint::black_box;

fn depth_to_metres(c: &mut Criterion) {
    let mut group = c.benchmark_group("depth_mm_to_m");
    for &(w, h) in &[(320u32, 240u32), (640, 480)] {
        let bytes: Vec<u8> = (0..w * h).flat_map(|i| ((i % 4000) as u16).to_le_bytes()).collect();
        let view = ImageView::<DepthMm>::tight(w, h, &bytes).expect("bench image");
        group.throughput(Throughput::Elements(u64::from(w * h)));
        let mut out = Vec::with_capacity((w * h) as usize);
        group.bench_with_input(BenchmarkId::new("rows", format!("{w}x{h}")), &view, |b, v| {
            b.iter(|| {
                v.to_metres_into(&mut out);
                black_box(out.len())
            })
        });
        group.bench_with_input(BenchmarkId::new("per_pixel_get_baseline", format!("{w}x{h}")), &view, |b, v| {
            b.iter(|| {
                out.clear();
                for y in 0..v.height() {
                    for x in 0..v.width() {
                        out.push(v.get(x, y).and_then(DepthMm::metres).unwrap_or(f32::NAN));
                    }
                }
                black_box(out.len())
            })
        });
    }
    group.finish();
}

fn ecef_to_geodetic(c: &mut Criterion) {
    let station = Vector3::new(-3_976_219.5082, 3_382_372.5671, 3_652_512.9849);
    c.bench_function("ecef_to_geodetic", |b| b.iter(|| Geodetic::from_ecef(black_box(&station))));
}

criterion_group!(benches, depth_to_metres, ecef_to_geodetic);
criterion_main!(benches);
