//! The builder on chiro-sim's two-story office, fused from a simulated flight (true poses, true
//! labels, noise-free depth, 96 × 72 px at 2 Hz, 0.1 m voxels), against the simulator's ground
//! truth: stories, rooms (matched by footprint overlap), the staircase, object-to-room
//! assignment, persons tracked and discarded with their mesh blocks, ids stable across updates.
//! The figures it prints are the ones in BENCHMARKS.md (section chiro-hsg).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use chiro_hsg::volume::{SemanticVolume, TsdfVolume, block_of};
use chiro_hsg::{
    Aabb, Attributes, Builder, BuilderConfig, EdgeKind, LayerId, NodeId, RoomKind, SceneGraph, UpdateStats, UpdateWork,
};
use chiro_sim::{Scenario, SimConfig, Simulation};
use chiro_tsdf::{BlockIndex, Depth, DepthFrame, Esdf, EsdfConfig, MergedIntegrator, TsdfConfig, VolumetricMap};
use chiro_types::{ProbabilityView, Role, Stamp, Transform};
use nalgebra::Point3;

const VOXEL_M: f64 = 0.1;
/// The builder runs after every this many frames (2 s of flight).
const UPDATE_EVERY: u64 = 4;

/// Updates the ESDF within sensor range of the camera, as a robot would.
fn esdf_near(esdf: &mut Esdf, map: &VolumetricMap, camera: &Point3<f64>) {
    esdf.update(map.tsdf(), camera, 6.0);
}

/// A time-varying vertex's latest track sample: its id, stamp and position.
type TrackSampleAt = (NodeId, Stamp, Point3<f64>);

struct Flight {
    sim: Simulation,
    map: VolumetricMap,
    esdf: Esdf,
    graph: SceneGraph,
    builder: Builder,
    /// Per update: stats, the builder's time and what it re-derived.
    updates: Vec<(UpdateStats, f64, UpdateWork)>,
    /// Blocks of the time-varying layer's surface voxels at each update that saw some.
    dynamic_blocks: BTreeSet<BlockIndex>,
    last_stamp: Stamp,
    /// Per frame: its stamp and the pixels each agent (by instance id) covers.
    visible: Vec<(Stamp, BTreeMap<u32, usize>)>,
    /// Per update: its stamp and the time-varying vertices sampled at it (id, position).
    tracked: Vec<(Stamp, Vec<TrackSampleAt>)>,
}

/// Flies the office at true poses with true labels, running the builder as the map grows.
fn fly() -> Flight {
    let cfg = SimConfig {
        scenario: Scenario::TwoStoryOffice,
        width: 96,
        height: 72,
        camera_rate_hz: 2.0,
        noise_free: true,
        // Long enough to climb the stairs and visit two rooms upstairs.
        duration_s: 120.0,
        ..SimConfig::default()
    };
    let sim = Simulation::new(cfg).unwrap();
    let label_map = sim.label_map();
    let classes = label_map.len();
    let tsdf_cfg = TsdfConfig { voxel_size_m: VOXEL_M, truncation_m: 3.0 * VOXEL_M, ..TsdfConfig::default() };
    let mut map = VolumetricMap::with_semantics(tsdf_cfg.clone(), label_map).unwrap();
    let mut integrator = MergedIntegrator::new(tsdf_cfg);
    let mut graph = SceneGraph::new();
    let mut builder = Builder::new(BuilderConfig::default()).unwrap();
    let (_, n_frames, _) = sim.counts();
    let camera = *sim.camera();
    let mut probs = Vec::new();
    let mut updates = Vec::new();
    let mut dynamic_blocks = BTreeSet::new();
    let mut last_stamp = Stamp::ZERO;
    let mut esdf = Esdf::new(EsdfConfig::default(), VOXEL_M);
    let agent_ids: BTreeSet<u32> = sim.scene().truth.agents.iter().map(|a| a.instance).collect();
    let (mut visible, mut tracked) = (Vec::new(), Vec::new());
    for i in 0..n_frames {
        let frame = sim.render_frame(i);
        let mut seen: BTreeMap<u32, usize> = BTreeMap::new();
        for &inst in &frame.instances {
            if agent_ids.contains(&u32::from(inst)) {
                *seen.entry(u32::from(inst)).or_default() += 1;
            }
        }
        visible.push((frame.stamp, seen));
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
            depth: Depth::Mm(frame.depth_view(&depth_bytes).unwrap()),
            color: None,
            camera,
            world_from_camera: Transform::new(frame.world_from_camera),
            stamp: frame.stamp,
        };
        let pv = ProbabilityView::new(classes, frame.width, frame.height, &probs).unwrap();
        integrator.integrate(&mut map, &df, Some(&pv)).unwrap();
        last_stamp = frame.stamp;
        if (i + 1) % UPDATE_EVERY == 0 || i + 1 == n_frames {
            esdf_near(&mut esdf, &map, &Point3::from(frame.world_from_camera.translation.vector));
            let vol = TsdfVolume::new(&map, &esdf);
            vol.dynamic(&mut |d| {
                if d.role.is_time_varying() {
                    dynamic_blocks.insert(block_of(d.voxel));
                }
            });
            let t = Instant::now();
            let stats = builder.update(&mut graph, &vol, frame.stamp).unwrap();
            updates.push((stats, t.elapsed().as_secs_f64() * 1e3, builder.last_work().clone()));
            graph.check_invariants().unwrap();
            // Tracks with a sample from this update's window of time-varying voxels.
            let window_s = BuilderConfig::default().dynamic_window_s;
            let now: Vec<TrackSampleAt> = graph
                .layer_vertices(LayerId::ENTITIES)
                .filter_map(|v| {
                    let last = v.attributes.track()?.samples().last()?;
                    (frame.stamp.secs_since(last.stamp) < window_s).then_some((v.id(), last.stamp, last.position))
                })
                .collect();
            tracked.push((frame.stamp, now));
        }
    }
    Flight { sim, map, esdf, graph, builder, updates, dynamic_blocks, last_stamp, visible, tracked }
}

/// Overlap area of two footprints (x, y), m².
fn overlap_xy(a: &Aabb, b: &Aabb) -> f64 {
    let dx = (a.max.x.min(b.max.x) - a.min.x.max(b.min.x)).max(0.0);
    let dy = (a.max.y.min(b.max.y) - a.min.y.max(b.min.y)).max(0.0);
    dx * dy
}

fn area_xy(a: &Aabb) -> f64 {
    (a.max.x - a.min.x) * (a.max.y - a.min.y)
}

fn truth_box(min: [f64; 3], max: [f64; 3]) -> Aabb {
    Aabb::from_corners(min.into(), max.into())
}

/// The static layers of a graph with the ids taken out: every vertex that is not time-varying
/// as its layer and attributes (first/last-seen stamps zeroed, as they record when a vertex was
/// made, not what it is), every edge between two such vertices as its two end descriptions, kind
/// and weight. Two graphs with equal canonical forms are the same graph up to a renumbering of
/// the ids (and of the time stamps).
fn canonical(g: &SceneGraph) -> (Vec<String>, Vec<String>) {
    let desc = |id: NodeId| -> Option<String> {
        let v = g.vertex(id)?;
        if v.attributes.is_time_varying() {
            return None;
        }
        let mut a = v.attributes.clone();
        let c = a.common_mut();
        c.first_seen = Stamp::ZERO;
        c.last_seen = Stamp::ZERO;
        Some(format!("{:?} {a:?}", id.layer()))
    };
    let mut vertices: Vec<String> = g.vertices().filter_map(|v| desc(v.id())).collect();
    vertices.sort();
    let mut edges: Vec<String> = g
        .edges()
        .filter_map(|e| {
            let (mut a, mut b) = (desc(e.source)?, desc(e.target)?);
            // Symmetric relations: their direction follows the ids (smaller id first).
            if matches!(e.kind, EdgeKind::Connected | EdgeKind::NextTo | EdgeKind::Distance) && b < a {
                std::mem::swap(&mut a, &mut b);
            }
            Some(format!("{a} -> {b} {:?} {:?}", e.kind, e.weight))
        })
        .collect();
    edges.sort();
    (vertices, edges)
}

/// A canonical description without the long fields (mesh blocks), for messages.
fn short(e: &str) -> String {
    let mut out = String::new();
    let mut depth = 0;
    let mut skip = false;
    for (i, ch) in e.char_indices() {
        if e[i..].starts_with("mesh_blocks: {") {
            skip = true;
        }
        if skip {
            if ch == '{' {
                depth += 1;
            } else if ch == '}' {
                depth -= 1;
                if depth == 0 {
                    skip = false;
                    out.push_str("mesh_blocks: ..");
                }
            }
            continue;
        }
        out.push(ch);
    }
    out
}

#[test]
fn two_story_office_against_the_simulators_truth() {
    let t0 = Instant::now();
    let mut f = fly();
    let fly_s = t0.elapsed().as_secs_f64();
    let truth = f.sim.scene().truth.clone();
    let g = &f.graph;
    let ms: Vec<f64> = f.updates.iter().map(|u| u.1).collect();
    eprintln!(
        "flight + fusion + {} builder updates in {fly_s:.1} s; builder per update: median {:.1} ms, max {:.1} ms",
        ms.len(),
        {
            let mut m = ms.clone();
            m.sort_by(f64::total_cmp);
            m[m.len() / 2]
        },
        ms.iter().copied().fold(0.0, f64::max)
    );

    // ---- stories ----
    let stories: Vec<(NodeId, f64)> = g
        .layer_vertices(LayerId::STORIES)
        .filter_map(|v| match v.attributes {
            Attributes::Story { floor_z_m, .. } => Some((v.id(), floor_z_m)),
            _ => None,
        })
        .collect();
    eprintln!("stories: {} of {} (floors at {:?} m)", stories.len(), truth.stories.len(), stories);
    assert_eq!(stories.len(), truth.stories.len(), "both stories");
    for (s, t) in stories.iter().zip(&truth.stories) {
        assert!((s.1 - t.floor_z_m).abs() <= 1.5 * VOXEL_M, "floor {} vs {}", s.1, t.floor_z_m);
    }
    let story_floor = |id: NodeId| g.parent(id).and_then(|s| stories.iter().find(|x| x.0 == s)).map(|x| x.1);

    // ---- rooms: each found room against the true rooms of its story ----
    let visited: BTreeSet<u32> = (0..f.sim.counts().1)
        .filter_map(|i| {
            let p = f.sim.world_from_camera(i as f64 / f.sim.config().camera_rate_hz).translation.vector;
            f.sim.scene().room_at(&p).map(|r| r.id)
        })
        .collect();
    let mut free_rooms = Vec::new();
    let mut stairs = Vec::new();
    for v in g.layer_vertices(LayerId::ROOMS) {
        match v.attributes {
            Attributes::Room { room_kind: RoomKind::Stairs, .. } => stairs.push(v.id()),
            _ => free_rooms.push(v.id()),
        }
    }
    // Overlap in free-space cells: each cell of a found room lies in at most one true room of
    // its story. covers[found] = the true rooms holding half their area in it, or its best overlap.
    let cell_m = VOXEL_M;
    let mut covers: BTreeMap<NodeId, BTreeSet<u32>> = BTreeMap::new();
    let mut pairs: Vec<(f64, NodeId, u32)> = Vec::new();
    for &r in &free_rooms {
        let z = story_floor(r).unwrap();
        let cells = f.builder.room_cells(r).unwrap();
        let mut count: BTreeMap<u32, usize> = BTreeMap::new();
        for c in cells {
            let (x, y) = ((f64::from(c[0]) + 0.5) * cell_m, (f64::from(c[1]) + 0.5) * cell_m);
            if let Some(t) = truth.rooms.iter().find(|t| {
                (t.min[2] - z).abs() < 0.5 && x >= t.min[0] && x <= t.max[0] && y >= t.min[1] && y <= t.max[1]
            }) {
                *count.entry(t.id).or_default() += 1;
            }
        }
        for (&t, &o) in &count {
            let tr = truth.rooms.iter().find(|x| x.id == t).unwrap();
            let t_cells = area_xy(&truth_box(tr.min, tr.max)) / (cell_m * cell_m);
            let o = o as f64;
            if o >= 0.5 * t_cells {
                covers.entry(r).or_default().insert(t);
            }
            pairs.push((o / (cells.len() as f64 + t_cells - o), r, t));
        }
        if let Some((&t, _)) = count.iter().max_by_key(|x| *x.1) {
            covers.entry(r).or_default().insert(t);
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut used_f, mut used_t, mut matched) = (BTreeSet::new(), BTreeSet::new(), Vec::new());
    for (iou, r, t) in pairs {
        if iou >= 0.5 && !used_f.contains(&r) && !used_t.contains(&t) {
            used_f.insert(r);
            used_t.insert(t);
            matched.push((r, t, iou));
        }
    }
    let name = |t: u32| truth.rooms.iter().find(|r| r.id == t).map(|r| r.name.clone()).unwrap_or_default();
    let found_kind = |r: NodeId| match g.attributes(r) {
        Some(Attributes::Room { room_kind, .. }) => Some(*room_kind),
        _ => None,
    };
    for (r, t, iou) in &matched {
        eprintln!("  matched {r} ({:?}) = {} (IoU {iou:.2})", found_kind(*r).unwrap(), name(*t));
    }
    for &r in &free_rooms {
        let cells = f.builder.room_cells(r).unwrap();
        eprintln!(
            "  found {r} ({:?}) on story at {:.1} m: {} cells, bbox {:?}",
            found_kind(r).unwrap(),
            story_floor(r).unwrap(),
            cells.len(),
            g.attributes(r).unwrap().common().bbox.map(|b| [b.min.x, b.min.y, b.max.x, b.max.y])
        );
    }
    // Per true room kind: how many there are, how many the flight visited, how many a found room
    // matches one-to-one (IoU >= 0.5), and how many of those have the right kind (a true
    // corridor found as a corridor, any other as a room).
    let kinds: BTreeSet<String> = truth.rooms.iter().map(|t| t.kind.clone()).collect();
    let mut per_kind: BTreeMap<String, (usize, usize, usize, usize)> = BTreeMap::new();
    for k in &kinds {
        let of_kind: Vec<u32> = truth.rooms.iter().filter(|t| &t.kind == k).map(|t| t.id).collect();
        let m: Vec<&(NodeId, u32, f64)> = matched.iter().filter(|m| of_kind.contains(&m.1)).collect();
        let right =
            m.iter().filter(|m| (found_kind(m.0) == Some(RoomKind::Corridor)) == (k.as_str() == "corridor")).count();
        let v = of_kind.iter().filter(|t| visited.contains(t)).count();
        per_kind.insert(k.clone(), (of_kind.len(), v, m.len(), right));
    }
    eprintln!("per true kind (rooms, visited, matched IoU >= 0.5, matched with the right kind): {per_kind:?}");
    let merged: Vec<(NodeId, Vec<String>)> = covers
        .iter()
        .filter(|(_, ts)| ts.len() > 1)
        .map(|(r, ts)| (*r, ts.iter().map(|t| name(*t)).collect()))
        .collect();
    let covered: BTreeSet<u32> = covers.values().flatten().copied().collect();
    eprintln!(
        "rooms: {} free-space rooms + {} staircase(s); truth {} rooms ({} visited by the flight); \
         one-to-one IoU >= 0.5: {} ({} of the visited); covered by some found room: {} ({} of the visited); \
         found rooms covering several true rooms: {merged:?}",
        free_rooms.len(),
        stairs.len(),
        truth.rooms.len(),
        visited.len(),
        matched.len(),
        matched.iter().filter(|m| visited.contains(&m.1)).count(),
        covered.len(),
        covered.intersection(&visited).count(),
    );
    // Every room the flight visited matches one found room (IoU >= 0.5), the corridors (which
    // open into the stair halls over their full width) split from the halls and found as
    // corridors; no found room covers several true rooms.
    let visited_matched = matched.iter().filter(|m| visited.contains(&m.1)).count();
    assert_eq!(visited_matched, visited.len(), "every visited room matched one-to-one");
    assert_eq!(per_kind.get("corridor").map(|k| (k.2, k.3)), Some((2, 2)), "both corridors, as corridors");
    assert_eq!(per_kind.get("stairwell").map(|k| (k.2, k.3)), Some((2, 2)), "both stair halls, as rooms");
    assert!(merged.is_empty(), "{merged:?}");
    assert!(covered.intersection(&visited).count() == visited.len(), "every visited room is covered");

    // ---- stairs: one staircase, child of story 0, connected to rooms of both stories ----
    assert_eq!(stairs.len(), 1, "one staircase");
    let st = stairs[0];
    assert_eq!(g.parent(st), Some(stories[0].0));
    let linked_stories: BTreeSet<NodeId> =
        g.vertex(st).unwrap().siblings().iter().filter_map(|r| g.parent(*r)).collect();
    eprintln!("stairs {st}: connected to rooms on {} stories", linked_stories.len());
    assert_eq!(linked_stories.len(), 2, "the stairs connect both stories");
    let sb = g.attributes(st).unwrap().common().bbox.unwrap();
    let truth_stairs = truth.constructions.iter().find(|c| c.role == Role::Stairs).unwrap();
    let tb = truth_box(truth_stairs.min, truth_stairs.max);
    assert!(overlap_xy(&sb, &tb) >= 0.5 * area_xy(&tb), "stairs footprint {sb:?} vs truth {tb:?}");
    // A room path from a room upstairs to one downstairs runs through the staircase.
    let up = free_rooms.iter().copied().find(|r| g.parent(*r) == Some(stories[1].0)).unwrap();
    let down = free_rooms.iter().copied().find(|r| g.parent(*r) == Some(stories[0].0)).unwrap();
    let path = g.room_path(up, down).expect("a path between the stories");
    assert!(path.contains(&st), "{path:?}");

    // ---- objects: the true object under each found entity's centroid, and its room ----
    let (mut assigned, mut correct) = (0, 0);
    let mut seen_objects = BTreeSet::new();
    for v in g.layer_vertices(LayerId::ENTITIES).filter(|v| !v.attributes.is_time_varying()) {
        let p = v.attributes.common().position;
        let Some(obj) = truth
            .entities
            .iter()
            .filter(|e| e.room.is_some())
            .find(|e| (0..3).all(|i| p[i] >= e.min[i] - VOXEL_M && p[i] <= e.max[i] + VOXEL_M))
        else {
            continue;
        };
        seen_objects.insert(obj.instance);
        assigned += 1;
        let room = g.parent(v.id());
        if room.and_then(|r| covers.get(&r)).is_some_and(|ts| obj.room.is_some_and(|t| ts.contains(&t))) {
            correct += 1;
        }
    }
    let static_entities = g.layer_vertices(LayerId::ENTITIES).filter(|v| !v.attributes.is_time_varying()).count();
    eprintln!(
        "objects: {static_entities} entities, {assigned} on a true object ({} distinct of {}), \
         {correct} of {assigned} in the right room ({:.0} %)",
        seen_objects.len(),
        truth.entities.iter().filter(|e| e.room.is_some()).count(),
        100.0 * correct as f64 / assigned.max(1) as f64
    );
    assert!(assigned >= 10, "{assigned}");
    assert!(correct as f64 >= 0.9 * assigned as f64, "{correct} of {assigned}");

    // ---- ids stable: the same map again changes nothing ----
    let again = f.builder.update(&mut f.graph, &TsdfVolume::new(&f.map, &f.esdf), f.last_stamp).unwrap();
    assert_eq!(again.vertices_changed, 0, "{again:?}");

    // ---- the incremental updates built what a full rebuild builds ----
    let mut fresh = SceneGraph::new();
    let mut rebuild = Builder::new(BuilderConfig::default()).unwrap();
    rebuild.update(&mut fresh, &TsdfVolume::new(&f.map, &f.esdf), f.last_stamp).unwrap();
    let (inc, full) = (canonical(&f.graph), canonical(&fresh));
    eprintln!(
        "after {} incremental updates: {} static vertices, {} edges; a full rebuild of the same map: {} and {}",
        f.updates.len() + 1,
        inc.0.len(),
        inc.1.len(),
        full.0.len(),
        full.1.len()
    );
    for (x, y) in inc.0.iter().zip(&full.0).filter(|(x, y)| x != y).take(3) {
        eprintln!("  differs:\n    incremental {x}\n    rebuild     {y}");
    }
    for e in inc.1.iter().filter(|e| !full.1.contains(e)) {
        eprintln!("  edge only after the incremental updates: {}", short(e));
    }
    for e in full.1.iter().filter(|e| !inc.1.contains(e)) {
        eprintln!("  edge only in the rebuild: {}", short(e));
    }
    assert_eq!(inc.0, full.0, "static vertices equal up to ids");
    assert!(inc.1 == full.1, "edges between static vertices equal up to ids");
    let reused = f.updates.iter().filter(|u| u.2.stories_resegmented < u.0.stories).count();
    eprintln!(
        "updates that kept a story's segmentation: {reused} of {}; construction blocks relabelled per update: {:?}",
        f.updates.len(),
        f.updates.iter().map(|u| u.2.construction_blocks_relabelled).collect::<Vec<_>>()
    );

    // ---- persons: tracked, then discarded with their mesh blocks ----
    let g = &mut f.graph;
    let persons: Vec<NodeId> =
        g.layer_vertices(LayerId::ENTITIES).filter(|v| v.attributes.is_time_varying()).map(|v| v.id()).collect();
    let samples: usize = persons.iter().filter_map(|p| g.attributes(*p)?.track().map(|t| t.samples().len())).sum();
    eprintln!(
        "time-varying: {} tracked ({} track samples; truth {} agents), their voxels in {} blocks",
        persons.len(),
        samples,
        truth.agents.len(),
        f.dynamic_blocks.len()
    );
    assert!(!persons.is_empty(), "the corridor's person is tracked");

    // ---- the tracks against the simulator's walking persons and pet ----
    // An agent is observable at an update when some frame of the update's time-varying window
    // shows at least MIN_PX of its pixels (any); a track sample matches the agent whose true position
    // (feet, x and y) at the sample's time is nearest, within MATCH_M.
    const MIN_PX: usize = 1;
    const MATCH_M: f64 = 1.0;
    let cfg = BuilderConfig::default();
    let start = f.sim.start_stamp();
    let agents = f.sim.scene().agents.clone();
    let true_xy = |a: &chiro_sim::scene::Agent, t: Stamp| {
        let (p, _) = a.pose_at(t.secs_since(start));
        [p.x, p.y]
    };
    let mut ids_of: BTreeMap<u32, BTreeSet<NodeId>> = BTreeMap::new();
    let mut matched_ids: BTreeSet<NodeId> = BTreeSet::new();
    let mut all_ids: BTreeSet<NodeId> = BTreeSet::new();
    let (mut samples_total, mut samples_unmatched, mut errors) = (0usize, 0usize, Vec::new());
    // Per agent, per update: (observable, the track ids matched to it then).
    let mut per_update: BTreeMap<u32, Vec<(Stamp, bool, BTreeSet<NodeId>)>> = BTreeMap::new();
    for (t, samples) in &f.tracked {
        let observable: BTreeSet<u32> = f
            .visible
            .iter()
            .filter(|(ft, _)| ft <= t && t.secs_since(*ft) < cfg.dynamic_window_s)
            .flat_map(|(_, m)| m.iter().filter(|(_, n)| **n >= MIN_PX).map(|(k, _)| *k))
            .collect();
        let mut now: BTreeMap<u32, BTreeSet<NodeId>> = BTreeMap::new();
        for (id, st, p) in samples {
            samples_total += 1;
            all_ids.insert(*id);
            let best = agents
                .iter()
                .map(|a| {
                    let q = true_xy(a, *st);
                    (a.instance, ((p.x - q[0]).powi(2) + (p.y - q[1]).powi(2)).sqrt())
                })
                .min_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((inst, d)) if d <= MATCH_M => {
                    errors.push(d);
                    matched_ids.insert(*id);
                    ids_of.entry(inst).or_default().insert(*id);
                    now.entry(inst).or_default().insert(*id);
                }
                _ => samples_unmatched += 1,
            }
        }
        for a in &agents {
            per_update.entry(a.instance).or_default().push((
                *t,
                observable.contains(&a.instance),
                now.remove(&a.instance).unwrap_or_default(),
            ));
        }
    }
    errors.sort_by(f64::total_cmp);
    // Detection: of the (agent, update) pairs where the agent was observable, how many had a
    // matching track. Occlusion: an agent observable, then out of sight for one or more updates,
    // then observable again within track_max_age_s: did it come back under the same id?
    let (mut observable_n, mut detected_n) = (0, 0);
    let (mut reacquired_same, mut reacquired_new) = (0, 0);
    for ups in per_update.values() {
        let mut last: Option<(Stamp, BTreeSet<NodeId>)> = None;
        let mut gap = false;
        for (t, obs, ids) in ups {
            if *obs {
                observable_n += 1;
                if !ids.is_empty() {
                    detected_n += 1;
                }
            }
            if ids.is_empty() {
                gap |= last.is_some();
                continue;
            }
            if let Some((lt, lids)) = &last
                && gap
                && t.secs_since(*lt) <= cfg.track_max_age_s
            {
                if ids.iter().any(|i| lids.contains(i)) {
                    reacquired_same += 1;
                } else {
                    reacquired_new += 1;
                }
            }
            last = Some((*t, ids.clone()));
            gap = false;
        }
    }
    for (inst, ups) in &per_update {
        let line: Vec<String> = ups
            .iter()
            .filter(|u| u.1 || !u.2.is_empty())
            .map(|(t, obs, ids)| format!("{:.1}s{}{:?}", t.secs_since(start), if *obs { "*" } else { "" }, ids))
            .collect();
        eprintln!("  agent {inst}: updates with it observable (*) or tracked: {}", line.join(" "));
    }
    let seen_agents: Vec<u32> = per_update.iter().filter(|(_, u)| u.iter().any(|x| x.1)).map(|(k, _)| *k).collect();
    let tracked_agents = ids_of.len();
    let roles: BTreeMap<u32, Role> = truth.agents.iter().map(|a| (a.instance, a.role)).collect();
    eprintln!(
        "agents: {} in the sim ({:?}), {} observable at some update, {} tracked; tracks: {} time-varying \
         vertices over the flight, {} matched to an agent, ids per agent {:?}; observable (agent, update) \
         pairs {observable_n}, with a matching track {detected_n}; re-acquired after an occlusion: \
         {reacquired_same} under the same id, {reacquired_new} under a new one; track samples {samples_total}, \
         {samples_unmatched} unmatched; position error (x, y) median {:.2} m, max {:.2} m",
        agents.len(),
        roles,
        seen_agents.len(),
        tracked_agents,
        all_ids.len(),
        matched_ids.len(),
        ids_of.iter().map(|(k, v)| (*k, v.len())).collect::<BTreeMap<_, _>>(),
        errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN),
        errors.last().copied().unwrap_or(f64::NAN),
    );
    // Every agent seen is tracked, under one id for the whole flight (through its occlusions);
    // every track is a true agent; most observable moments have their track (an agent at the
    // edge of the image can leave fewer than `min_dynamic_voxels` voxels).
    assert_eq!(seen_agents.len(), agents.len(), "{seen_agents:?}");
    for a in &seen_agents {
        assert_eq!(ids_of.get(a).map(BTreeSet::len), Some(1), "agent {a}: {:?}", ids_of.get(a));
    }
    assert_eq!(matched_ids, all_ids, "no track without a true agent");
    assert_eq!(samples_unmatched, 0);
    assert!(detected_n as f64 >= 0.8 * observable_n as f64, "{detected_n} of {observable_n}");
    assert!(reacquired_same >= 1 && reacquired_new == 0, "{reacquired_same} {reacquired_new}");
    assert!(errors[errors.len() / 2] <= 0.5, "{errors:?}");
    let static_before: BTreeMap<NodeId, BTreeSet<BlockIndex>> = g
        .vertices()
        .filter(|v| !v.attributes.is_time_varying())
        .map(|v| (v.id(), v.attributes.common().mesh_blocks.clone()))
        .collect();
    let (n_v, n_e) = (g.num_vertices(), g.num_edges());
    let static_edges = |g: &SceneGraph| -> Vec<String> {
        g.edges()
            .filter(|e| [e.source, e.target].iter().all(|v| static_before.contains_key(v)))
            .map(|e| format!("{e:?}"))
            .collect()
    };
    let (edges_before, walls_before) = (static_edges(g), g.layer_vertices(LayerId::CONSTRUCTIONS).count());
    let d = g.discard_time_varying().unwrap();
    assert_eq!(d.vertices, persons);
    assert!(!d.mesh_blocks.is_empty());
    assert!(d.mesh_blocks.is_subset(&f.dynamic_blocks), "the persons owned only blocks of the time-varying layer");
    assert_eq!(g.num_vertices(), n_v - persons.len());
    assert!(g.num_edges() < n_e);
    g.check_invariants().unwrap();
    let static_after: BTreeMap<NodeId, BTreeSet<BlockIndex>> =
        g.vertices().map(|v| (v.id(), v.attributes.common().mesh_blocks.clone())).collect();
    assert_eq!(static_after, static_before, "the static vertices keep their blocks");
    assert_eq!(static_edges(g), edges_before, "the edges between static vertices are untouched");
    assert_eq!(g.layer_vertices(LayerId::CONSTRUCTIONS).count(), walls_before, "walls intact");
    assert!(g.edges().all(|e| g.vertex(e.source).is_some() && g.vertex(e.target).is_some()), "no dangling edge");
    eprintln!(
        "discarded {} vertices and {} mesh blocks (of the {} blocks the time-varying layer ever held); {} edges left",
        persons.len(),
        d.mesh_blocks.len(),
        f.dynamic_blocks.len(),
        g.num_edges()
    );
}
