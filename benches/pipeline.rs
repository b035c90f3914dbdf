//! chiro-runtime: end-to-end pipeline latency per stage on the simulated log.
//!
//! `chiro sim` writes a 1 s, 160×120 flight through the apartment (the soak's and the stage
//! tests' log: 11 frames, 200 IMU samples, GNSS). For each stage of `chiro run` / `chiro node` (pose, estimator, segnet when
//! ONNX Runtime is found, tsdf, hsg) one iteration is one pass of a fresh stage over every
//! message of the log it accepts, timed two ways in the same run:
//!
//! - `direct`: [`Stage::process`] called on the prepared inputs (the baseline: the stage's
//!   own work, as in `chiro run --pace lockstep` without the log writer);
//! - `iceoryx2`: what a `chiro node` process does around it: each input published on its
//!   iceoryx2 service (the source's copy into shared memory), received by the stage's
//!   subscriber, processed, each output published on its service and received by a
//!   recorder-side subscriber that reads its last byte. One thread, so the figure is the
//!   transport's cost, not the scheduler's.
//!
//! Stage construction (and the segnet model's load) is outside the timed span; the segnet
//! stage is built once and reused (it keeps no state between frames), the others fresh per
//! pass (the TSDF map and the scene graph start empty, as in a run).
//!
//! `cargo bench --bench pipeline -- --warm-up-time 1 --measurement-time 3 --noplot` (85 s at a
//! load of 7 on the 2-core dev VM, build excluded; criterion's plots add about a minute).

#![allow(clippy::expect_used)] // a bench that cannot set up has nothing to measure

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use chiro_runtime::config::Config;
use chiro_runtime::ipc::{ChiroNode, FrameHeader, FrameKind, FramePublisher, FrameSubscriber, ServiceTopic};
use chiro_runtime::pipeline::{Envelope, Stage};
use chiro_runtime::stages::{StageName, node_stage};
use criterion::{BenchmarkId, Criterion, SamplingMode, criterion_group, criterion_main};

/// The stages' configuration: the simulator's true labels fused as semantics, the scene graph
/// every 0.5 s of log time with the floor thresholds the stage tests use for a short flight.
const CONFIG: &str = "[runtime]\nlabels_source = \"/camera/labels/image_raw\"\n\
    [segnet]\nmodel = \"models/batnet-tiny-sim.onnx\"\nintra_threads = 1\n\
    [hsg]\nperiod_s = 0.5\n[hsg.builder]\nmin_floor_area_m2 = 0.2\nmin_slab_floor_area_m2 = 0.05\n";

fn sim_log(dir: &Path) -> PathBuf {
    let log = dir.join("sim.mcap");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["sim", "--scenario", "apartment", "--duration", "1", "--resolution", "160x120", "-o"])
        .arg(&log)
        .output()
        .expect("chiro sim runs");
    assert!(out.status.success(), "chiro sim: {}", String::from_utf8_lossy(&out.stderr));
    log
}

/// The log's messages on the pipeline's services, in log order, as a stage receives them.
fn inputs(log: &Path, services: &[ServiceTopic]) -> Vec<(usize, Envelope)> {
    let mut msgs = chiro_runtime::log::read_messages(log).expect("the sim log reads");
    msgs.sort_by_key(|m| m.log_time_ns);
    msgs.iter()
        .filter_map(|m| {
            let i = services.iter().position(|s| s.topic == m.topic)?;
            Some((i, services.get(i)?.envelope(m.log_time_ns, &m.data)))
        })
        .collect()
}

/// One pass of `stage` over `inputs`, process() only.
fn pass_direct(stage: &mut dyn Stage, inputs: &[(usize, Envelope)]) -> Duration {
    let mut out = Vec::new();
    let t0 = Instant::now();
    for (_, e) in inputs {
        out.clear();
        stage.process(e, &mut out).expect("the stage processes the sim log");
        black_box(out.len());
    }
    t0.elapsed()
}

/// The services around one stage: a publisher (the source's) and the stage's subscriber per
/// input channel, made up front; a publisher (the stage's) and a recorder-side subscriber per
/// output channel, made on its first output (in criterion's warm-up).
struct Wiring<'a> {
    node: &'a ChiroNode,
    prefix: String,
    inputs: Vec<Option<(FramePublisher, FrameSubscriber)>>,
    outputs: Vec<Option<(FramePublisher, FrameSubscriber)>>,
}

impl<'a> Wiring<'a> {
    fn new(node: &'a ChiroNode, prefix: String, services: &[ServiceTopic], stage: &dyn Stage) -> Self {
        let inputs = services
            .iter()
            .map(|st| {
                stage.accepts(&st.topic).then(|| {
                    let name = st.service_name(&prefix);
                    let p = node.publisher(&name, st.sizing()).expect("publisher");
                    (p, node.subscriber_with_buffer(&name, st.sizing(), st.stage_buffer()).expect("subscriber"))
                })
            })
            .collect();
        Wiring { node, prefix, inputs, outputs: services.iter().map(|_| None).collect() }
    }
}

fn header(t: u64) -> FrameHeader {
    FrameHeader { kind: FrameKind::Cdr as u32, stamp_ns: i64::try_from(t).unwrap_or(i64::MAX), ..Default::default() }
}

/// One pass of `stage` over `inputs` through the services (see the module doc).
fn pass_iceoryx2(
    stage: &mut dyn Stage,
    inputs: &[(usize, Envelope)],
    services: &[ServiceTopic],
    w: &mut Wiring<'_>,
) -> Duration {
    let mut out = Vec::new();
    let t0 = Instant::now();
    for (i, e) in inputs {
        let (Some(Some((p, sub))), Some(service)) = (w.inputs.get_mut(*i), services.get(*i)) else { continue };
        p.publish(header(e.log_time_ns), &e.data).expect("publish an input");
        let f = sub.receive().expect("receive").expect("the input arrives");
        let input = service.envelope(u64::try_from(f.header().stamp_ns).unwrap_or(0), f.bytes());
        drop(f);
        out.clear();
        stage.process(&input, &mut out).expect("the stage processes the sim log");
        for o in out.drain(..) {
            let Some(k) = services.iter().position(|s| *s.topic == *o.topic) else { continue };
            let (Some(slot), Some(st)) = (w.outputs.get_mut(k), services.get(k)) else { continue };
            let (p, sub) = slot.get_or_insert_with(|| {
                let name = st.service_name(&w.prefix);
                let p = w.node.publisher(&name, st.sizing()).expect("publisher");
                (p, w.node.subscriber(&name, st.sizing()).expect("subscriber"))
            });
            p.publish(header(o.log_time_ns), &o.data).expect("publish an output");
            let f = sub.receive().expect("receive").expect("the output arrives");
            black_box(f.bytes().last());
        }
    }
    t0.elapsed()
}

fn bench(c: &mut Criterion) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let log = sim_log(tmp.path());
    let cfg = Config::from_toml_str(CONFIG, "bench config").expect("the bench config");
    let services = chiro_runtime::ipc::service_topics(&cfg.runtime);
    let all = inputs(&log, &services);
    let node = ChiroNode::new("chiro-bench-pipeline").expect("iceoryx2 node");
    let mut g = c.benchmark_group("runtime/pipeline_stage_pass");
    g.sampling_mode(SamplingMode::Flat).sample_size(10);
    let stages = [
        ("pose", StageName::Pose),
        ("estimator", StageName::Estimator),
        ("segnet", StageName::Segnet),
        ("tsdf", StageName::Tsdf),
        ("hsg", StageName::Hsg),
    ];
    for (name, which) in stages {
        let mut stage = match node_stage(&cfg, which) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("SKIP runtime/pipeline_stage_pass/{name}: {e}");
                continue;
            }
        };
        let stage_inputs: Vec<(usize, Envelope)> =
            all.iter().filter(|(_, e)| stage.accepts(&e.topic)).cloned().collect();
        let frames = stage_inputs.iter().filter(|(_, e)| *e.topic == *chiro_runtime::import::topics::COLOR).count();
        eprintln!("runtime/pipeline_stage_pass/{name}: {} inputs per pass ({frames} color frames)", stage_inputs.len());
        // The segnet stage keeps no state between frames: built once (loading the model).
        let reuse = which == StageName::Segnet;
        let mut wiring = Wiring::new(
            &node,
            format!("chiro-bench-pipeline/{}/{name}", std::process::id()),
            &services,
            stage.as_ref(),
        );
        for transport in ["direct", "iceoryx2"] {
            g.bench_function(BenchmarkId::new(transport, name), |b| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        if !reuse {
                            stage = node_stage(&cfg, which).expect("the stage builds again");
                        }
                        stage.start().expect("start");
                        total += if transport == "direct" {
                            pass_direct(stage.as_mut(), &stage_inputs)
                        } else {
                            pass_iceoryx2(stage.as_mut(), &stage_inputs, &services, &mut wiring)
                        };
                    }
                    total
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
