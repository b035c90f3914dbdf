//! chiro-hsg hot paths: the builder on the synthetic two-story building (full rebuild,
//! incremental update), graph build / query / discard at realistic sizes against a simple
//! baseline (vertices and edges in flat vectors, every lookup a scan).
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

criterion_group!(benches, builder, graph);
criterion_main!(benches);
