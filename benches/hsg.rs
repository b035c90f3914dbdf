//! chiro-hsg hot paths: the builder on chiro-sim's two-story office fused from a flight (one map
//! update = one integrated frame: incremental update against a full rebuild of the same map) and
//! on the synthetic two-story building, graph build / query / discard at realistic sizes against
//! a simple baseline (vertices and edges in flat vectors, every lookup a scan), and the memory
//! per vertex (printed).
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::hint::black_box;

use chiro_hsg::synthetic;
use chiro_hsg::{
    Aabb, Attributes, Builder, BuilderConfig, Common, Edge, EdgeKind, LayerId, NodeId, RoomKind, SceneGraph,
};
use chiro_types::{Role, Stamp};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::Point3;

const ROOMS: u32 = 20;

/// The simple reference: what a scene graph without arena, per-layer index or adjacency is.
#[derive(Default)]
struct FlatGraph {
    vertices: Vec<(NodeId, Attributes)>,
    edges: Vec<Edge>,
}

impl FlatGraph {
    fn parent(&self, id: NodeId) -> Option<NodeId> {
        self.edges.iter().find(|e| e.kind == EdgeKind::Parent && e.target == id).map(|e| e.source)
    }
    fn children(&self, id: NodeId) -> Vec<NodeId> {
        let mut c: Vec<NodeId> =
            self.edges.iter().filter(|e| e.kind == EdgeKind::Parent && e.source == id).map(|e| e.target).collect();
        c.sort_unstable();
        c
    }
    fn remove(&mut self, id: NodeId) {
        self.vertices.retain(|(v, _)| *v != id);
        self.edges.retain(|e| e.source != id && e.target != id);
    }
}

/// Two stories of `ROOMS / 2` rooms each, `n` entities spread over the rooms, every fifth a
/// person, "on" relations between neighbours.
fn scene(n: u32) -> (SceneGraph, FlatGraph) {
    let mut g = SceneGraph::new();
    let mut f = FlatGraph::default();
    let t = Stamp::ZERO;
    let add = |g: &mut SceneGraph, f: &mut FlatGraph, layer, a: Attributes| {
        let id = g.add_vertex(layer, a.clone()).expect("bench vertex");
        f.vertices.push((id, a));
        id
    };
    let b = add(&mut g, &mut f, LayerId::BUILDING, Attributes::building(Common::default()));
    let mut rooms = Vec::new();
    for s in 0..2u32 {
        let z = f64::from(s) * 3.0;
        let st = add(&mut g, &mut f, LayerId::STORIES, Attributes::story(Common::default(), z, z + 3.0));
        g.add_parent(b, st, t).expect("edge");
        f.edges.push(Edge { source: b, target: st, kind: EdgeKind::Parent, weight: None, last_seen: t });
        for r in 0..ROOMS / 2 {
            let x = f64::from(r) * 4.0;
            let bbox = Aabb::from_corners(Point3::new(x, 0.0, z), Point3::new(x + 4.0, 5.0, z + 3.0));
            let c = Common::at(bbox.center()).with_bbox(bbox);
            let id = add(&mut g, &mut f, LayerId::ROOMS, Attributes::room(c, RoomKind::Room));
            g.add_parent(st, id, t).expect("edge");
            f.edges.push(Edge { source: st, target: id, kind: EdgeKind::Parent, weight: None, last_seen: t });
            rooms.push((id, bbox));
        }
    }
    let mut prev: Option<NodeId> = None;
    for i in 0..n {
        let (room, bbox) = rooms[(i % ROOMS) as usize];
        let k = f64::from(i / ROOMS);
        let p = bbox.min + nalgebra::Vector3::new(0.2 + (k * 0.37) % 3.6, 0.2 + (k * 0.53) % 4.6, 0.5);
        let role = if i % 5 == 0 { Role::Person } else { Role::Furniture };
        let mut c = Common::at(p).with_role(role);
        c.mesh_blocks.insert(chiro_tsdf::BlockIndex::new(i as i32, 0, 0));
        let mut a = Attributes::entity(c);
        if let Attributes::Entity { track: Some(tr), .. } = &mut a {
            tr.push(Stamp::ZERO, p).expect("track");
        }
        let id = add(&mut g, &mut f, LayerId::ENTITIES, a);
        g.add_parent(room, id, t).expect("edge");
        f.edges.push(Edge { source: room, target: id, kind: EdgeKind::Parent, weight: None, last_seen: t });
        if let Some(q) = prev.filter(|_| i % 3 == 1) {
            g.add_relation(id, q, EdgeKind::On, None, t).expect("edge");
            f.edges.push(Edge { source: id, target: q, kind: EdgeKind::On, weight: None, last_seen: t });
        }
        prev = Some(id);
    }
    (g, f)
}

/// The office flight of `crates/hsg/tests/sim_building.rs` (96 × 72 px at 2 Hz, 0.1 m voxels,
/// true poses and labels): the map after `frames - STEPS` frames with the builder run on it every
/// 10 frames, then `STEPS` more single-frame map updates, each with its ESDF near the camera.
struct OfficeFlight {
    builder: Builder,
    graph: SceneGraph,
    maps: Vec<(chiro_tsdf::VolumetricMap, chiro_tsdf::Esdf, Stamp)>,
}

const STEPS: usize = 4;

fn office_flight() -> OfficeFlight {
    use chiro_hsg::volume::TsdfVolume;
    use chiro_tsdf::{Depth, DepthFrame, Esdf, EsdfConfig, MergedIntegrator, TsdfConfig, VolumetricMap};
    let cfg = chiro_sim::SimConfig {
        scenario: chiro_sim::Scenario::TwoStoryOffice,
        width: 96,
        height: 72,
        camera_rate_hz: 2.0,
        noise_free: true,
        duration_s: 120.0,
        ..chiro_sim::SimConfig::default()
    };
    let sim = chiro_sim::Simulation::new(cfg).expect("sim");
    let label_map = sim.label_map();
    let classes = label_map.len();
    let tsdf_cfg = TsdfConfig { voxel_size_m: 0.1, truncation_m: 0.3, ..TsdfConfig::default() };
    let mut map = VolumetricMap::with_semantics(tsdf_cfg.clone(), label_map).expect("map");
    let mut integrator = MergedIntegrator::new(tsdf_cfg);
    let mut esdf = Esdf::new(EsdfConfig::default(), 0.1);
    let mut graph = SceneGraph::new();
    let mut builder = Builder::new(BuilderConfig::default()).expect("config");
    let n = sim.counts().1 as usize;
    let mut maps = Vec::new();
    let mut probs = Vec::new();
    for i in 0..n {
        let frame = sim.render_frame(i as u64);
        let plane = frame.labels.len();
        probs.clear();
        probs.resize(classes * plane, 0.01 / classes as f32);
        for (px, &label) in frame.labels.iter().enumerate() {
            if let Some(p) = probs.get_mut(usize::from(label) * plane + px) {
                *p = 0.99;
            }
        }
        let depth_bytes = frame.depth_mm_bytes();
        let df = DepthFrame {
            depth: Depth::Mm(frame.depth_view(&depth_bytes).expect("depth")),
            color: None,
            camera: *sim.camera(),
            world_from_camera: chiro_types::Transform::new(frame.world_from_camera),
            stamp: frame.stamp,
        };
        let pv = chiro_types::ProbabilityView::new(classes, frame.width, frame.height, &probs).expect("probs");
        integrator.integrate(&mut map, &df, Some(&pv)).expect("integrate");
        esdf.update(map.tsdf(), &Point3::from(frame.world_from_camera.translation.vector), 6.0);
        if i + STEPS < n {
            if (i + 1) % 10 == 0 || i + STEPS + 1 == n {
                builder.update(&mut graph, &TsdfVolume::new(&map, &esdf), frame.stamp).expect("update");
                graph.drain_changes();
            }
        } else {
            maps.push((map.clone(), esdf.clone(), frame.stamp));
        }
    }
    OfficeFlight { builder, graph, maps }
}

fn builder_office(c: &mut Criterion) {
    use chiro_hsg::volume::TsdfVolume;
    let flight = office_flight();
    let mut group = c.benchmark_group("hsg_builder_office_flight");
    group.sample_size(20);
    let mut k = 0usize;
    group.bench_function("incremental_update_one_frame", |b| {
        b.iter_batched(
            || {
                k = (k + 1) % STEPS;
                (flight.builder.clone(), flight.graph.clone(), k)
            },
            |(mut bl, mut g, k)| {
                let (map, esdf, t) = &flight.maps[k];
                black_box(bl.update(&mut g, &TsdfVolume::new(map, esdf), *t).expect("update"))
            },
            criterion::BatchSize::LargeInput,
        )
    });
    let (map, esdf, t) = flight.maps.last().expect("maps");
    group.bench_function("full_rebuild", |b| {
        b.iter(|| {
            let mut g = SceneGraph::new();
            let mut bl = Builder::new(BuilderConfig::default()).expect("config");
            black_box(bl.update(&mut g, &TsdfVolume::new(map, esdf), *t).expect("update"))
        })
    });
    let mut g = flight.graph.clone();
    let mut bl = flight.builder.clone();
    bl.update(&mut g, &TsdfVolume::new(map, esdf), *t).expect("update");
    let vol = TsdfVolume::new(map, esdf);
    group
        .bench_function("update_unchanged_map", |b| b.iter(|| black_box(bl.update(&mut g, &vol, *t).expect("update"))));
    group.finish();
    let n = g.num_vertices().max(1);
    let heap: usize = g
        .vertices()
        .map(|v| {
            let c = v.attributes.common();
            c.name.capacity()
                + c.class.capacity()
                + c.mesh_blocks.len() * std::mem::size_of::<chiro_tsdf::BlockIndex>()
                + (v.parents().len() + v.children().len() + v.siblings().len()) * std::mem::size_of::<NodeId>()
                + v.attributes.track().map_or(0, |t| std::mem::size_of_val(t.samples()))
        })
        .sum();
    println!(
        "office graph: {} vertices, {} edges; size_of Vertex {} B, Edge {} B; heap per vertex ~{} B \
         (names, classes, mesh-block sets, adjacency, tracks; B-tree node overhead not counted)",
        g.num_vertices(),
        g.num_edges(),
        std::mem::size_of::<chiro_hsg::Vertex>(),
        std::mem::size_of::<Edge>(),
        heap / n
    );
    let pts: Vec<Point3<f64>> = g.vertices().map(|v| v.attributes.common().position).take(200).collect();
    let mut q = c.benchmark_group("hsg_query_office");
    q.bench_function("room_of_point_x200_bbox", |b| b.iter(|| pts.iter().filter_map(|p| g.room_of_point(p)).count()));
    q.bench_function("room_containing_x200_cells", |b| {
        b.iter(|| pts.iter().filter_map(|p| bl.room_containing(p)).count())
    });
    // The path of rooms between the first and the last room (across both stories when the
    // stairs are found), and "what is on" each static entity.
    let rooms: Vec<NodeId> = g.layer_vertices(LayerId::ROOMS).map(|v| v.id()).collect();
    if let (Some(&first), Some(&last)) = (rooms.first(), rooms.last()) {
        q.bench_function("room_path_first_to_last", |b| b.iter(|| black_box(g.room_path(first, last))));
    }
    let entities: Vec<NodeId> =
        g.layer_vertices(LayerId::ENTITIES).filter(|v| !v.attributes.is_time_varying()).map(|v| v.id()).collect();
    q.bench_function("on_each_entity", |b| b.iter(|| entities.iter().map(|&e| g.on(e).len()).sum::<usize>()));
    let relations = g
        .edges()
        .filter(|e| matches!(e.kind, EdgeKind::On | EdgeKind::NextTo | EdgeKind::InFrontOf))
        .map(|e| format!("{:?}", e.kind))
        .fold(std::collections::BTreeMap::<String, usize>::new(), |mut m, k| {
            *m.entry(k).or_default() += 1;
            m
        });
    println!("office graph: {} rooms, {} static entities, relations {relations:?}", rooms.len(), entities.len());
    q.finish();
}

fn builder(c: &mut Criterion) {
    let mut group = c.benchmark_group("hsg_builder_two_story");
    let vol = synthetic::two_story_building();
    group.bench_function("full_rebuild", |b| {
        b.iter(|| {
            let mut g = SceneGraph::new();
            let mut bl = Builder::new(BuilderConfig::default()).expect("config");
            black_box(bl.update(&mut g, &vol, Stamp::ZERO).expect("update"))
        })
    });
    let mut g = SceneGraph::new();
    let mut bl = Builder::new(BuilderConfig::default()).expect("config");
    bl.update(&mut g, &vol, Stamp::ZERO).expect("update");
    let mut moving = vol.clone();
    let mut k = 0u32;
    group.bench_function("incremental_update_person_moving", |b| {
        b.iter(|| {
            synthetic::person_at_step(&mut moving, k % 6);
            k += 1;
            let st = bl.update(&mut g, &moving, Stamp::from_nanos(i64::from(k) * 1_000_000_000)).expect("update");
            black_box(g.drain_changes());
            black_box(st)
        })
    });
    group.finish();
}

fn graph(c: &mut Criterion) {
    let mut group = c.benchmark_group("hsg_graph");
    for n in [1_000u32, 10_000] {
        group.bench_with_input(BenchmarkId::new("build", n), &n, |b, &n| b.iter(|| black_box(scene(n).0.num_edges())));
        let (g, f) = scene(n);
        let probes: Vec<NodeId> = (0..200).map(|i| NodeId::new(LayerId::ENTITIES, (i * 37) % n)).collect();
        let rooms: Vec<NodeId> = (0..ROOMS).map(|i| NodeId::new(LayerId::ROOMS, i)).collect();
        group.bench_with_input(BenchmarkId::new("parent_x200", n), &n, |b, _| {
            b.iter(|| probes.iter().filter_map(|&p| g.parent(p)).count())
        });
        group.bench_with_input(BenchmarkId::new("parent_x200_flat_baseline", n), &n, |b, _| {
            b.iter(|| probes.iter().filter_map(|&p| f.parent(p)).count())
        });
        group.bench_with_input(BenchmarkId::new("room_children_x20", n), &n, |b, _| {
            b.iter(|| rooms.iter().map(|&r| g.vertex(r).map_or(0, |v| v.children().len())).sum::<usize>())
        });
        group.bench_with_input(BenchmarkId::new("room_children_x20_flat_baseline", n), &n, |b, _| {
            b.iter(|| rooms.iter().map(|&r| f.children(r).len()).sum::<usize>())
        });
        let pts: Vec<Point3<f64>> =
            probes.iter().filter_map(|&p| g.attributes(p).map(|a| a.common().position)).collect();
        group.bench_with_input(BenchmarkId::new("room_of_point_x200", n), &n, |b, _| {
            b.iter(|| pts.iter().filter_map(|p| g.room_of_point(p)).count())
        });
        group.bench_with_input(BenchmarkId::new("entities_in_room_at", n), &n, |b, _| {
            b.iter(|| black_box(g.entities_in_room_at(rooms[3], Stamp::ZERO).len()))
        });
        group.bench_with_input(BenchmarkId::new("discard_persons", n), &n, |b, _| {
            b.iter_batched(
                || g.clone(),
                |mut g| black_box(g.discard_time_varying().expect("discard").mesh_blocks.len()),
                criterion::BatchSize::LargeInput,
            )
        });
        let persons: BTreeSet<NodeId> =
            f.vertices.iter().filter(|(_, a)| a.is_time_varying()).map(|(id, _)| *id).collect();
        group.bench_with_input(BenchmarkId::new("discard_persons_flat_baseline", n), &n, |b, _| {
            b.iter_batched(
                || FlatGraph { vertices: f.vertices.clone(), edges: f.edges.clone() },
                |mut f| {
                    for &p in &persons {
                        f.remove(p);
                    }
                    black_box(f.vertices.len())
                },
                criterion::BatchSize::LargeInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, builder_office, builder, graph);
criterion_main!(benches);
