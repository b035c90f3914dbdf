//! chiro-types hot path: depth conversion over a strided view, row iteration against
//! per-pixel `get` (the simple reference).
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use chiro_types::{DepthMm, ImageView};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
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

criterion_group!(benches, depth_to_metres);
criterion_main!(benches);
