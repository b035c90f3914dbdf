//! chiro-runtime: iceoryx2 publish→receive latency of a frame written in place, 64 KiB to
//! 8 MiB (the 640×480 RGB frame is 921,600 B). Each iteration loans and fills the frame outside
//! the timed span (the producer writes it once either way), then times send → receive → read
//! the last byte. Baselines in the same run: the copy-in/copy-out hop (publish a copy of the
//! bytes, copy the received sample into an `Arc`), a plain `memcpy` of the frame, and
//! clone → send → recv → read through a std channel.
//!
//! MCAP throughput on the shared files (`../shared/data/mcap`, or `CHIRO_DATA_DIR`): reading
//! (the scan behind `chiro info`, in memory; MB/s of file bytes), and writing their messages
//! into a zstd-chunked log (MB/s of payload bytes). `scripts/mcap_python_throughput.py` times
//! the Python `mcap` reader and writer on the same files for the comparison.

#![allow(clippy::expect_used)] // a bench that cannot set up has nothing to measure

use std::hint::black_box;
use std::time::{Duration, Instant};

use chiro_runtime::ipc::{ChiroNode, FrameHeader, ServiceSizing};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};

const SIZES: [usize; 4] = [64 * 1024, 640 * 480 * 3, 2 * 1024 * 1024, 8 * 1024 * 1024];

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("runtime/frame_publish_receive");
    let node = ChiroNode::new("chiro-bench").expect("iceoryx2 node");
    for &size in &SIZES {
        g.throughput(Throughput::Bytes(size as u64));
        let name = format!("chiro-bench/{}/{size}", std::process::id());
        let sizing = ServiceSizing {
            max_frame_bytes: size,
            max_subscribers: 1,
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            max_loans: 2,
        };
        let mut publisher = node.publisher(&name, sizing).expect("publisher");
        let subscriber = node.subscriber(&name, sizing).expect("subscriber");
        g.bench_with_input(BenchmarkId::new("iceoryx2", size), &size, |b, &size| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for i in 0..iters {
                    let mut frame = publisher.loan(FrameHeader::default(), size).expect("loan");
                    frame.bytes_mut()[size - 1] = i as u8;
                    let t0 = Instant::now();
                    frame.send().expect("send");
                    let f = subscriber.receive().expect("receive").expect("a frame");
                    black_box(f.bytes()[size - 1]);
                    total += t0.elapsed();
                }
                total
            })
        });
        // The old hop of `chiro node` (before the in-place path): the producer's bytes copied
        // into the loan, the received sample copied out into an `Arc`.
        let src = vec![1u8; size];
        g.bench_with_input(BenchmarkId::new("iceoryx2_copy_in_out", size), &size, |b, &size| {
            b.iter(|| {
                publisher.publish(FrameHeader::default(), &src).expect("publish");
                let f = subscriber.receive().expect("receive").expect("a frame");
                let owned: std::sync::Arc<[u8]> = f.bytes().into();
                black_box(owned[size - 1]);
            })
        });
        let mut dst = vec![0u8; size];
        g.bench_with_input(BenchmarkId::new("memcpy", size), &size, |b, &size| {
            b.iter(|| {
                dst.copy_from_slice(black_box(&src));
                black_box(dst[size - 1]);
            })
        });
        let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<u8>>(2);
        g.bench_with_input(BenchmarkId::new("std_channel_copy", size), &size, |b, &size| {
            b.iter(|| {
                tx.send(src.clone()).expect("send");
                let v = rx.recv().expect("recv");
                black_box(v[size - 1]);
            })
        });
    }
    g.finish();
}

fn data_dir() -> Option<std::path::PathBuf> {
    let dir = std::env::var_os("CHIRO_DATA_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    dir.is_dir().then_some(dir)
}

fn bench_mcap(c: &mut Criterion) {
    use chiro_runtime::log;
    let Some(dir) = data_dir() else {
        eprintln!("SKIP runtime/mcap: no ../shared/data (set CHIRO_DATA_DIR)");
        return;
    };
    let mut g = c.benchmark_group("runtime/mcap");
    let tmp = tempfile::tempdir().expect("tempdir");
    for name in ["uncompressed.mcap", "compressed.mcap", "nav2_turtlebot.mcap"] {
        let path = dir.join("mcap").join(name);
        let buf = std::fs::read(&path).expect("shared MCAP file");
        g.throughput(Throughput::Bytes(buf.len() as u64));
        g.bench_with_input(BenchmarkId::new("read_scan", name), &buf, |b, buf| {
            b.iter(|| black_box(log::summarize_bytes(buf, &path).message_count))
        });
        let msgs = log::read_messages(&path).expect("readable");
        let payload: u64 = msgs.iter().map(|m| m.data.len() as u64).sum();
        g.throughput(Throughput::Bytes(payload));
        let out = tmp.path().join(name);
        g.bench_with_input(BenchmarkId::new("write_zstd", name), &msgs, |b, msgs| {
            b.iter(|| {
                let mut w = log::LogWriter::create(&out).expect("create");
                for m in msgs {
                    let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
                        (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
                        _ => None,
                    };
                    let id = w.channel(&m.topic, &m.message_encoding, schema).expect("channel");
                    w.write(id, m.log_time_ns, &m.data).expect("write");
                }
                w.finish().expect("finish");
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench, bench_mcap);
criterion_main!(benches);
