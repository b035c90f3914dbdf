//! Integration tests of chiro-hsg: file formats against real data, malformed input.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use chiro_hsg::io::{self, Format};
use chiro_hsg::{Attributes, Common, EdgeKind, HsgError, LayerId, NodeId, RoomKind, SceneGraph};
use chiro_types::Stamp;
use proptest::prelude::*;

fn data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("CHIRO_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let sg = dir.join("scene-graphs");
    if sg.is_dir() {
        Some(sg)
    } else {
        eprintln!("SKIP: {} not found (set CHIRO_DATA_DIR)", sg.display());
        None
    }
}

fn spark_nodes(text: &str) -> BTreeMap<u64, serde_json::Value> {
    let v: serde_json::Value = serde_json::from_str(text).unwrap();
    v["nodes"].as_array().unwrap().iter().map(|n| (n["id"].as_u64().unwrap(), n.clone())).collect()
}

fn spark_edges(text: &str) -> BTreeMap<(u64, u64), (f64, bool)> {
    let v: serde_json::Value = serde_json::from_str(text).unwrap();
    v["edges"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let (s, t) = (e["source"].as_u64().unwrap(), e["target"].as_u64().unwrap());
            ((s.min(t), s.max(t)), (e["info"]["weight"].as_f64().unwrap(), e["info"]["weighted"].as_bool().unwrap()))
        })
        .collect()
}

#[test]
fn apartment_dsg_counts_and_round_trip() {
    let Some(dir) = data_dir() else { return };
    let path = dir.join("apartment_dsg.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let (g, format) = io::read_file(&path, None).unwrap();
    assert_eq!(format, Format::SparkDsg);
    assert_eq!(g.num_vertices(), 296);
    assert_eq!(g.num_edges(), 742);
    g.check_invariants().unwrap();
    let count = |l: LayerId| g.layer_vertices(l).count();
    assert_eq!(count(LayerId::BUILDING), 1);
    assert_eq!(count(LayerId::ROOMS), 1);
    assert_eq!(count(LayerId::ENTITIES), 7);
    assert_eq!(count(io::spark::PLACES), 185);
    assert_eq!(count(io::spark::AGENTS), 102);
    // The room R(0) keeps its Spark-DSG index and name; the building is its parent.
    let r0 = NodeId::new(LayerId::ROOMS, 0);
    assert_eq!(g.attributes(r0).unwrap().common().name, "R(0)");
    assert_eq!(g.parent(r0), Some(NodeId::new(LayerId::BUILDING, 0)));
    // Every object sits under a place; 135 places under the room.
    assert!(g.layer_vertices(LayerId::ENTITIES).all(|v| v.parents().iter().all(|p| p.layer() == io::spark::PLACES)));
    assert_eq!(g.vertex(r0).unwrap().children().len(), 135);

    // Spark-DSG → chiro → Spark-DSG keeps every node (id, layer, attributes) and edge (weight).
    let out = io::spark::to_string(&g).unwrap();
    let (a, b) = (spark_nodes(&text), spark_nodes(&out));
    assert_eq!(a.len(), 296);
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (id, na) in &a {
        let nb = &b[id];
        assert_eq!(na["layer"], nb["layer"], "node {id}");
        let (aa, ab) = (na["attributes"].as_object().unwrap(), nb["attributes"].as_object().unwrap());
        for (k, va) in aa {
            if k == "bounding_box" || k == "color" || k == "timestamp" {
                // Re-encoded for Spark-DSG v1.1 (centre + dimensions, RGBA): compared below.
                continue;
            } else if k == "position" {
                let pa: Vec<f64> = serde_json::from_value(va.clone()).unwrap();
                let pb: Vec<f64> = serde_json::from_value(ab[k].clone()).unwrap();
                assert_eq!(pa, pb, "node {id} position");
            } else {
                assert_eq!(va, &ab[k], "node {id} attribute {k}");
            }
        }
    }
    assert_eq!(spark_edges(&text), spark_edges(&out));

    // And through chiro's own JSON: the same bytes come out again.
    let chiro = io::chiro::to_string(&g);
    let g2 = io::chiro::from_str(&chiro, "mem").unwrap();
    assert_eq!(io::chiro::to_string(&g2), chiro);
    assert_eq!(io::spark::to_string(&g2).unwrap(), out);
    // Reading our own Spark-DSG output gives the same graph, boxes and colours included.
    let g3 = io::spark::from_str(&out, "mem").unwrap();
    assert_eq!(io::spark::to_string(&g3).unwrap(), out);
    let mut boxes = 0;
    for (va, vb) in g.vertices().zip(g3.vertices()) {
        assert_eq!(va.id(), vb.id());
        let (ba, bb) = (va.attributes.common().bbox, vb.attributes.common().bbox);
        assert_eq!(ba.is_some(), bb.is_some(), "{}", va.id());
        if let (Some(ba), Some(bb)) = (ba, bb) {
            assert!((ba.min - bb.min).norm() < 1e-9 && (ba.max - bb.max).norm() < 1e-9, "{}", va.id());
            boxes += 1;
        }
    }
    assert_eq!(boxes, 7, "the seven objects have boxes");
    for (id, na) in &a {
        let ca = &na["attributes"]["color"];
        let cb = &b[id]["attributes"]["color"];
        if let Some(arr) = ca.as_array() {
            assert_eq!(arr, &vec![cb["r"].clone(), cb["g"].clone(), cb["b"].clone()], "node {id} colour");
        }
    }
}

/// Object → region assignments read straight from the file's `O` records.
fn house_truth(text: &str) -> BTreeMap<u32, i64> {
    text.lines()
        .filter(|l| l.starts_with("O "))
        .map(|l| {
            let t: Vec<&str> = l.split_whitespace().collect();
            (t[1].parse().unwrap(), t[2].parse().unwrap())
        })
        .collect()
}

#[test]
fn mp3d_house_imports_building_levels_rooms_objects() {
    let Some(dir) = data_dir() else { return };
    let path = dir.join("example_mp3d_scene.house");
    let text = std::fs::read_to_string(&path).unwrap();
    let (g, format) = io::read_file(&path, None).unwrap();
    assert_eq!(format, Format::Mp3dHouse);
    g.check_invariants().unwrap();
    assert_eq!(g.layer_vertices(LayerId::BUILDING).count(), 1);
    assert_eq!(g.layer_vertices(LayerId::STORIES).count(), 1);
    assert_eq!(g.layer_vertices(LayerId::ROOMS).count(), 10);
    assert_eq!(g.layer_vertices(LayerId::ENTITIES).count(), 187);
    let truth = house_truth(&text);
    assert_eq!(truth.len(), 187);
    let mut checked = 0;
    for (obj, region) in &truth {
        let id = NodeId::new(LayerId::ENTITIES, *obj);
        let parent = g.parent(id);
        if *region < 0 {
            assert_eq!(parent, None);
        } else {
            assert_eq!(parent, Some(NodeId::new(LayerId::ROOMS, *region as u32)), "object {obj}");
            checked += 1;
        }
    }
    assert!(checked > 180);
    // Rooms all on level 0, under the one building; the kitchen is region 9 (label `k`).
    let s0 = NodeId::new(LayerId::STORIES, 0);
    assert!(g.layer_vertices(LayerId::ROOMS).all(|r| g.parent(r.id()) == Some(s0)));
    assert_eq!(g.attributes(NodeId::new(LayerId::ROOMS, 9)).unwrap().common().name, "kitchen");
    assert!(matches!(
        g.attributes(NodeId::new(LayerId::ROOMS, 0)).unwrap(),
        Attributes::Room { room_kind: RoomKind::Room, .. }
    ));
    // The building's box is the header's.
    let bb = g.attributes(NodeId::new(LayerId::BUILDING, 0)).unwrap().common().bbox.unwrap();
    assert_eq!((bb.min.x, bb.min.y, bb.min.z), (-11.5795, -2.92465, -0.113902));
    assert_eq!((bb.max.x, bb.max.y, bb.max.z), (5.99388, 5.9349, 2.78846));
    // Object 0's box: centre ± radii along its axes (0,1,0), (1,0,0), (0,0,-1).
    let b = g.attributes(NodeId::new(LayerId::ENTITIES, 0)).unwrap().common().bbox.unwrap();
    assert!((b.max.x - b.min.x - 2.0 * 2.29455).abs() < 1e-9 && (b.max.y - b.min.y - 2.0 * 2.29591).abs() < 1e-9);

    // To Spark-DSG and back: the same counts and parents.
    let spark = io::spark::to_string(&g).unwrap();
    let back = io::spark::from_str(&spark, "mem").unwrap();
    for l in [LayerId::BUILDING, LayerId::STORIES, LayerId::ROOMS, LayerId::ENTITIES] {
        assert_eq!(back.layer_vertices(l).count(), g.layer_vertices(l).count(), "{l:?}");
    }
    assert_eq!(back.num_edges(), g.num_edges());
    for (obj, region) in &truth {
        if *region >= 0 {
            let id = NodeId::new(LayerId::ENTITIES, *obj);
            assert_eq!(back.parent(id), g.parent(id));
        }
    }
}

/// The records of one kind in a `.house` text, by their index, as tokens.
fn house_records(text: &str, kind: &str) -> BTreeMap<i64, Vec<String>> {
    text.lines()
        .filter(|l| l.split_whitespace().next() == Some(kind))
        .map(|l| {
            let t: Vec<String> = l.split_whitespace().map(str::to_owned).collect();
            (t[1].parse().unwrap_or(0), t)
        })
        .collect()
}

/// Two records' tokens equal, numbers compared as numbers (`-0` = `0`, `1e-5` = `0.00001`).
fn same_tokens(a: &[String], b: &[String]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| match (x.parse::<f64>(), y.parse::<f64>()) {
            (Ok(p), Ok(q)) => p == q,
            _ => x == y,
        })
}

/// Levels, rooms (name, kind, box, story) and objects (class, role, box, room) of a graph, by id.
fn house_view(g: &SceneGraph) -> Vec<String> {
    let mut out = Vec::new();
    for l in [LayerId::BUILDING, LayerId::STORIES, LayerId::ROOMS, LayerId::ENTITIES] {
        for v in g.layer_vertices(l) {
            let c = v.attributes.common();
            let kind = match &v.attributes {
                Attributes::Room { room_kind, .. } => format!("{room_kind:?}"),
                Attributes::Story { floor_z_m, ceiling_z_m, .. } => format!("{floor_z_m} {ceiling_z_m}"),
                _ => String::new(),
            };
            out.push(format!(
                "{} parent={:?} name={} class={} role={:?} kind={kind} pos={:?} bbox={:?}",
                v.id(),
                g.parent(v.id()),
                c.name,
                c.class,
                c.role,
                c.position,
                c.bbox
            ));
        }
    }
    out
}

#[test]
fn mp3d_house_round_trips_through_chiro() {
    let Some(dir) = data_dir() else { return };
    let path = dir.join("example_mp3d_scene.house");
    let original = std::fs::read_to_string(&path).unwrap();
    let (g1, _) = io::read_file(&path, None).unwrap();
    // .house -> chiro -> .house -> chiro: the same levels, rooms, objects and room assignments.
    let house1 = io::to_string(&g1, Format::Mp3dHouse).unwrap();
    let g2 = io::from_str(&house1, Format::Mp3dHouse, "out.house").unwrap();
    g2.check_invariants().unwrap();
    assert_eq!(g2.layer_vertices(LayerId::STORIES).count(), 1);
    assert_eq!(g2.layer_vertices(LayerId::ROOMS).count(), 10);
    assert_eq!(g2.layer_vertices(LayerId::ENTITIES).count(), 187);
    assert_eq!(house_view(&g2), house_view(&g1));
    assert_eq!(g2.num_edges(), g1.num_edges());
    for (obj, region) in house_truth(&original) {
        let want = (region >= 0).then(|| NodeId::new(LayerId::ROOMS, region as u32));
        assert_eq!(g2.parent(NodeId::new(LayerId::ENTITIES, obj)), want, "object {obj}");
    }
    // Through chiro JSON in between, too.
    let via_json = io::chiro::from_str(&io::chiro::to_string(&g1), "mem.json").unwrap();
    assert_eq!(io::to_string(&via_json, Format::Mp3dHouse).unwrap(), house1);
    // Writing again gives the same bytes.
    assert_eq!(io::to_string(&g2, Format::Mp3dHouse).unwrap(), house1);
    // Against the file itself: every L, R and O record, and the C record of every category in
    // use, is the original's, field for field.
    // (The file's level record says 0 regions although all 10 are on it; chiro writes the count.)
    for kind in ["L", "R", "O"] {
        let (a, b) = (house_records(&original, kind), house_records(&house1, kind));
        assert_eq!(a.len(), b.len(), "{kind}");
        for (i, rec) in &a {
            let (mut rec, mut w) = (rec.clone(), b[i].clone());
            if kind == "L" {
                assert_eq!((rec[2].as_str(), w[2].as_str()), ("0", "10"));
                rec.remove(2);
                w.remove(2);
            }
            assert!(same_tokens(&rec, &w), "{kind} {i}:\n  file    {rec:?}\n  written {w:?}");
        }
    }
    let (cats, written) = (house_records(&original, "C"), house_records(&house1, "C"));
    let used: BTreeSet<i64> = house_records(&original, "O").values().map(|t| t[3].parse().unwrap()).collect();
    assert_eq!(written.keys().copied().collect::<BTreeSet<_>>(), used.iter().copied().filter(|c| *c >= 0).collect());
    for (i, rec) in &written {
        assert!(same_tokens(rec, &cats[i]), "C {i}: {rec:?} vs {:?}", cats[i]);
    }
    let (h0, h1) = (house_records(&original, "H"), house_records(&house1, "H"));
    let (h0, h1) = (h0.values().next().unwrap(), h1.values().next().unwrap());
    assert!(same_tokens(&h0[18..24], &h1[18..24]), "building box");
    let n_used = used.iter().filter(|c| **c >= 0).count().to_string();
    assert_eq!(&h1[8..13], &["187", n_used.as_str(), "10", "0", "1"].map(String::from)[..]);
}

#[test]
fn a_built_graph_exports_to_house_with_documented_defaults() {
    // A chiro graph with what a .house lacks (corridor kind, a construction with two rooms, a
    // person with a track, a story's floor and ceiling) and what it keeps.
    let mut g = SceneGraph::new();
    let t = Stamp::from_nanos(5);
    let bx = |a: [f64; 3], b: [f64; 3]| chiro_hsg::Aabb::from_corners(a.into(), b.into());
    let b = g.add_vertex(LayerId::BUILDING, Attributes::building(Common::default().named("office"))).unwrap();
    let s0 = g
        .add_vertex(
            LayerId::STORIES,
            Attributes::story(Common::default().with_bbox(bx([0.0; 3], [10.0, 6.0, 3.0])), 0.1, 2.9),
        )
        .unwrap();
    g.add_parent(b, s0, t).unwrap();
    let mut kitchen = Common::at([2.0, 2.0, 1.0].into()).with_bbox(bx([0.0, 0.0, 0.1], [4.0, 4.0, 2.9]));
    kitchen.class = "kitchen".into();
    let r0 = g.add_vertex(LayerId::ROOMS, Attributes::room(kitchen, RoomKind::Room)).unwrap();
    let hall = Common::at([7.0, 2.0, 1.0].into()).with_bbox(bx([4.0, 0.0, 0.1], [10.0, 2.0, 2.9]));
    let r1 = g.add_vertex(LayerId::ROOMS, Attributes::room(hall, RoomKind::Corridor)).unwrap();
    for r in [r0, r1] {
        g.add_parent(s0, r, t).unwrap();
    }
    g.add_relation(r0, r1, EdgeKind::Connected, None, t).unwrap();
    let mut table = Common::at([1.0, 1.0, 0.5].into()).with_bbox(bx([0.5, 0.5, 0.1], [1.5, 2.0, 0.8]));
    table.class = "table".into();
    table.role = Some(chiro_types::Role::Furniture);
    let o0 = g.add_vertex(LayerId::ENTITIES, Attributes::entity(table)).unwrap();
    g.add_parent(r0, o0, t).unwrap();
    let person = Common::at([8.0, 1.0, 0.9].into()).with_role(chiro_types::Role::Person);
    let p = g.add_vertex(LayerId::ENTITIES, Attributes::entity(person)).unwrap();
    g.add_parent(r1, p, t).unwrap();
    let wall = Common::at([4.0, 1.0, 1.5].into())
        .with_role(chiro_types::Role::Wall)
        .with_bbox(bx([3.9, 0.0, 0.1], [4.1, 2.0, 2.9]));
    let w = g.add_vertex(LayerId::CONSTRUCTIONS, Attributes::construction(wall)).unwrap();
    g.add_parent(r1, w, t).unwrap();
    g.add_parent(r0, w, t).unwrap();
    g.check_invariants().unwrap();

    let text = io::to_string(&g, Format::Mp3dHouse).unwrap();
    let back = io::from_str(&text, Format::Mp3dHouse, "out.house").unwrap();
    back.check_invariants().unwrap();
    let id = |l, i| NodeId::new(l, i);
    // Story: floor and ceiling kept through the level's box.
    match back.attributes(id(LayerId::STORIES, 0)).unwrap() {
        Attributes::Story { floor_z_m, ceiling_z_m, .. } => assert_eq!((*floor_z_m, *ceiling_z_m), (0.1, 2.9)),
        other => panic!("{other:?}"),
    }
    // Rooms: the kitchen by its class's label code, the corridor as `h`; boxes and story kept.
    let rk = back.attributes(id(LayerId::ROOMS, 0)).unwrap();
    assert_eq!(rk.common().name, "kitchen");
    assert_eq!(rk.common().bbox, g.attributes(r0).unwrap().common().bbox);
    assert!(matches!(
        back.attributes(id(LayerId::ROOMS, 1)),
        Some(Attributes::Room { room_kind: RoomKind::Corridor, .. })
    ));
    for r in 0..2 {
        assert_eq!(back.parent(id(LayerId::ROOMS, r)), Some(id(LayerId::STORIES, 0)));
    }
    // The door between them, as a portal.
    assert_eq!(back.edge(id(LayerId::ROOMS, 0), id(LayerId::ROOMS, 1)).unwrap().kind, EdgeKind::Connected);
    // Objects: entities first (table, person), then the wall; each in its room, boxes kept.
    let o = |i| back.attributes(id(LayerId::ENTITIES, i)).unwrap().common().clone();
    assert_eq!(back.layer_vertices(LayerId::ENTITIES).count(), 3);
    // Boxes come back to within rounding (a .house stores centre and radii).
    let near = |a: Option<chiro_hsg::Aabb>, b: Option<chiro_hsg::Aabb>| {
        let (a, b) = (a.unwrap(), b.unwrap());
        (a.min - b.min).norm() < 1e-12 && (a.max - b.max).norm() < 1e-12
    };
    assert_eq!((o(0).class.as_str(), o(0).role), ("table", Some(chiro_types::Role::Furniture)));
    assert!(near(o(0).bbox, g.attributes(o0).unwrap().common().bbox));
    assert_eq!(back.parent(id(LayerId::ENTITIES, 0)), Some(id(LayerId::ROOMS, 0)));
    assert_eq!(back.parent(id(LayerId::ENTITIES, 1)), Some(id(LayerId::ROOMS, 1)));
    assert_eq!(o(1).position, [8.0, 1.0, 0.9].into(), "a point without a box stays a point");
    assert_eq!(o(2).role, Some(chiro_types::Role::Wall));
    assert!(near(o(2).bbox, g.attributes(w).unwrap().common().bbox));
    assert_eq!(back.parent(id(LayerId::ENTITIES, 2)), Some(id(LayerId::ROOMS, 0)), "the lowest-numbered room");
    assert_eq!(back.layer_vertices(LayerId::CONSTRUCTIONS).count(), 0);
    // Its text is stable: writing the read-back graph gives the same bytes.
    assert_eq!(io::to_string(&back, Format::Mp3dHouse).unwrap(), text);
}

fn expect_parse_error(r: Result<SceneGraph, HsgError>) -> (usize, String, String) {
    match r {
        Err(HsgError::Parse { line, field, why, .. }) => (line, field, why),
        Err(e) => panic!("expected a parse error, got {e}"),
        Ok(_) => panic!("expected a parse error, got a graph"),
    }
}

#[test]
fn malformed_json_names_the_line() {
    let text = "{\n  \"nodes\": [\n    {\"id\": 1,\n";
    let (line, _, _) = expect_parse_error(io::spark::from_str(text, "t.json"));
    assert_eq!(line, 4);
    let (line, _, _) =
        expect_parse_error(io::chiro::from_str("{\"format\": \"chiro-hsg\",\n \"version\": x}", "c.json"));
    assert_eq!(line, 2);
}

#[test]
fn edge_to_missing_vertex_names_the_id() {
    let spark = r#"{"nodes": [{"id": 1, "layer": 2, "attributes": {"type": "ObjectNodeAttributes", "position": [0,0,0]}}],
                    "edges": [{"source": 1, "target": 77, "info": {"weight": 1.0, "weighted": false}}]}"#;
    let (_, field, why) = expect_parse_error(io::spark::from_str(spark, "t.json"));
    assert!(field.contains("edges[0].target") && why.contains("77"), "{field}: {why}");

    let mut g = SceneGraph::new();
    let r = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Room)).unwrap();
    let o = g.add_vertex(LayerId::ENTITIES, Attributes::entity(Common::default())).unwrap();
    g.add_parent(r, o, Stamp::ZERO).unwrap();
    let text = io::chiro::to_string(&g).replace("\"source\": \"R0\"", "\"source\": \"R5\"");
    let (_, field, why) = expect_parse_error(io::chiro::from_str(&text, "c.json"));
    assert!(field.contains("R5") && why.contains("R5"), "{field}: {why}");
    // Unknown field, wrong attribute kind.
    let text = io::chiro::to_string(&g).replacen("\"version\": 1", "\"version\": 1, \"colour\": 3", 1);
    expect_parse_error(io::chiro::from_str(&text, "c.json"));
    let text = io::chiro::to_string(&g).replace("\"kind\": \"room\"", "\"kind\": \"building\"");
    let (_, field, _) = expect_parse_error(io::chiro::from_str(&text, "c.json"));
    assert!(field.contains("R0"));
}

#[test]
fn malformed_house_names_line_and_field() {
    let Some(dir) = data_dir() else { return };
    let text = std::fs::read_to_string(dir.join("example_mp3d_scene.house")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let o_line = lines.iter().position(|l| l.starts_with("O ")).unwrap();
    // A record with fields missing.
    let mut cut = lines.clone();
    let short = lines[o_line].split_whitespace().take(5).collect::<Vec<_>>().join(" ");
    cut[o_line] = &short;
    let (line, field, why) = expect_parse_error(io::mp3d::from_str(&cut.join("\n"), "h.house"));
    assert_eq!((line, field.as_str()), (o_line + 1, "O record"), "{why}");
    // A field that is not a number.
    let bad = lines[o_line].replacen("0 0 0", "0 0 zero", 1);
    let mut v = lines.clone();
    v[o_line] = &bad;
    let (line, _, why) = expect_parse_error(io::mp3d::from_str(&v.join("\n"), "h.house"));
    assert_eq!(line, o_line + 1, "{why}");
    // A truncated file (fewer objects than the header says).
    let (_, field, _) = expect_parse_error(io::mp3d::from_str(&lines[..o_line + 3].join("\n"), "h.house"));
    assert!(field.contains("#objects") || field.contains("#categories"), "{field}");
    // Not a house file at all.
    assert!(io::mp3d::from_str("hello", "h.house").is_err());
    assert!(io::mp3d::from_str("", "h.house").is_err());
}

fn arb_graph() -> impl Strategy<Value = SceneGraph> {
    (1usize..6, 0usize..20, proptest::collection::vec((0usize..40, 0usize..40, 0u8..3), 0..40), any::<u64>()).prop_map(
        |(n_rooms, n_obj, pairs, seed)| {
            let mut g = SceneGraph::new();
            let s = g.add_vertex(LayerId::STORIES, Attributes::story(Common::default(), 0.0, 3.0)).unwrap();
            let mut rooms = Vec::new();
            for i in 0..n_rooms {
                let c = Common::at(nalgebra::Point3::new(i as f64 * 1.5, (seed % 97) as f64 * 0.1, 0.3))
                    .named(format!("r{i}"));
                let r = g.add_vertex(LayerId::ROOMS, Attributes::room(c, RoomKind::Room)).unwrap();
                g.add_parent(s, r, Stamp::from_nanos(i as i64)).unwrap();
                rooms.push(r);
            }
            let mut objs = Vec::new();
            for i in 0..n_obj {
                let mut c = Common::at(nalgebra::Point3::new(i as f64 / 3.0, 1.0 / (i as f64 + 1.0), 0.7));
                c.mesh_blocks.insert(chiro_tsdf::BlockIndex::new(i as i32, -(i as i32), 2));
                let o = g.add_vertex(LayerId::ENTITIES, Attributes::entity(c)).unwrap();
                g.add_parent(rooms[i % rooms.len()], o, Stamp::ZERO).unwrap();
                objs.push(o);
            }
            for (a, b, k) in pairs {
                if objs.len() > 1 {
                    let (a, b) = (objs[a % objs.len()], objs[b % objs.len()]);
                    let kind = [EdgeKind::On, EdgeKind::NextTo, EdgeKind::Distance][k as usize];
                    let _ = g.add_relation(a, b, kind, Some(a.index() as f64 * 0.25), Stamp::ZERO);
                }
            }
            g
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn chiro_json_round_trips(g in arb_graph()) {
        let text = io::chiro::to_string(&g);
        let back = io::chiro::from_str(&text, "mem").unwrap();
        prop_assert_eq!(io::chiro::to_string(&back), text);
        let ids: BTreeSet<NodeId> = g.vertices().map(|v| v.id()).collect();
        let back_ids: BTreeSet<NodeId> = back.vertices().map(|v| v.id()).collect();
        prop_assert_eq!(ids, back_ids);
        prop_assert_eq!(g.num_edges(), back.num_edges());
        back.check_invariants().unwrap();
    }

    #[test]
    fn parsers_never_panic_on_corrupted_input(cut in 0usize..2000, flip in 0usize..2000, byte in any::<u8>()) {
        let mut g = SceneGraph::new();
        let r = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Corridor)).unwrap();
        let o = g.add_vertex(LayerId::ENTITIES, Attributes::entity(Common::default())).unwrap();
        g.add_parent(r, o, Stamp::ZERO).unwrap();
        for text in [io::chiro::to_string(&g), io::spark::to_string(&g).unwrap()] {
            let mut bytes = text.into_bytes();
            if !bytes.is_empty() {
                let i = flip % bytes.len();
                bytes[i] = byte;
                bytes.truncate(cut.max(1).min(bytes.len()));
            }
            let s = String::from_utf8_lossy(&bytes);
            let _ = io::chiro::from_str(&s, "x");
            let _ = io::spark::from_str(&s, "x");
            let _ = io::mp3d::from_str(&s, "x");
        }
    }

    #[test]
    fn house_parser_never_panics_on_corrupted_input(cut in 0usize..700, flip in 0usize..700, byte in any::<u8>()) {
        let house = "ASCII 1.1\n\
            H  -  -  0 0 0 0 0 2 1 2 1  1  0 0 0 0 0 0 0 0  5 5 3  0 0 0 0 0\n\
            L  0  2  -  2 2 1  0 0 0  5 5 3  0 0 0 0 0\n\
            R  0 0  0 0  k  1 1 0  0 0 0  2 5 2.5  2.5  0 0 0 0\n\
            R  1 0  0 0  h  3 1 0  2 0 0  5 5 2.5  2.5  0 0 0 0\n\
            P  0 0 1 door  2 1 0  2.1 2 2  0 0 0 0\n\
            C  0  1 chair  3 chair  0 0 0 0 0\n\
            O  0 0 0  1 1 0.5  1 0 0  0 1 0  0.3 0.3 0.5  0 0 0 0 0 0 0 0\n\
            O  1 1 -1  4 1 0.5  1 0 0  0 1 0  0.2 0.2 0.2  0 0 0 0 0 0 0 0\n";
        let g = io::mp3d::from_str(house, "h").unwrap();
        prop_assert_eq!(g.layer_vertices(LayerId::ROOMS).count(), 2);
        prop_assert!(g.edge(NodeId::new(LayerId::ROOMS, 0), NodeId::new(LayerId::ROOMS, 1)).is_some(), "portal");
        let mut bytes = house.as_bytes().to_vec();
        let i = flip % bytes.len();
        bytes[i] = byte;
        bytes.truncate(cut.max(1).min(bytes.len()));
        let _ = io::mp3d::from_str(&String::from_utf8_lossy(&bytes), "h");
    }
}

/// Writes the Spark-DSG conversions for the Python oracle (`tests/spark_oracle.py`) where
/// `CHIRO_HSG_ORACLE_DIR` is set.
#[test]
fn write_oracle_files() {
    let Some(out) = std::env::var_os("CHIRO_HSG_ORACLE_DIR").map(PathBuf::from) else {
        eprintln!("SKIP: CHIRO_HSG_ORACLE_DIR not set (the spark_dsg oracle files are not written)");
        return;
    };
    let Some(dir) = data_dir() else { return };
    let (house, _) = io::read_file(&dir.join("example_mp3d_scene.house"), None).unwrap();
    io::write_file(&house, &out.join("mp3d_dsg.json"), Format::SparkDsg).unwrap();
    let (apt, _) = io::read_file(&dir.join("apartment_dsg.json"), None).unwrap();
    io::write_file(&apt, &out.join("apartment_roundtrip_dsg.json"), Format::SparkDsg).unwrap();
}

// ---- the builder on the synthetic two-story building ----

mod builder {
    use super::*;
    use chiro_hsg::synthetic::{self, Truth};
    use chiro_hsg::{Builder, BuilderConfig};
    use chiro_types::Role;

    fn s(k: i64) -> Stamp {
        Stamp::from_nanos(k * 1_000_000_000)
    }

    /// Which built room is truth room `name`: the one whose box overlaps its footprint most.
    fn room_named(g: &SceneGraph, truth: &Truth, name: &str) -> NodeId {
        let t = truth.rooms.iter().find(|r| r.name == name).unwrap();
        let z = truth.story_floors_m[t.story] + 1.0;
        let c = nalgebra::Point3::new((t.min_xy[0] + t.max_xy[0]) / 2.0, (t.min_xy[1] + t.max_xy[1]) / 2.0, z);
        g.room_of_point(&c).unwrap_or_else(|| panic!("no room at the centre of {name}"))
    }

    fn built() -> (SceneGraph, Builder, chiro_hsg::volume::DenseVolume) {
        let vol = synthetic::two_story_building();
        let mut g = SceneGraph::new();
        let mut b = Builder::new(BuilderConfig::default()).unwrap();
        b.update(&mut g, &vol, s(0)).unwrap();
        (g, b, vol)
    }

    #[test]
    fn stories_rooms_and_doors_match_the_truth() {
        let (g, _, _) = built();
        let truth = synthetic::truth();
        g.check_invariants().unwrap();
        let stories: Vec<f64> = g
            .layer_vertices(LayerId::STORIES)
            .map(|v| match &v.attributes {
                Attributes::Story { floor_z_m, .. } => *floor_z_m,
                _ => f64::NAN,
            })
            .collect();
        assert_eq!(stories.len(), truth.story_floors_m.len());
        for (a, b) in stories.iter().zip(&truth.story_floors_m) {
            assert!((a - b).abs() < 1e-9, "story floor {a} vs {b}");
        }
        assert_eq!(g.layer_vertices(LayerId::ROOMS).count(), 4);
        for t in &truth.rooms {
            let r = room_named(&g, &truth, t.name);
            let bb = g.attributes(r).unwrap().common().bbox.unwrap();
            // Footprint within one voxel of the truth.
            for (got, want) in
                [(bb.min.x, t.min_xy[0]), (bb.min.y, t.min_xy[1]), (bb.max.x, t.max_xy[0]), (bb.max.y, t.max_xy[1])]
            {
                assert!((got - want).abs() <= synthetic::VOXEL_M + 1e-9, "room {}: {got} vs {want}", t.name);
            }
            let story = g.parent(r).unwrap();
            let floor = match g.attributes(story).unwrap() {
                Attributes::Story { floor_z_m, .. } => *floor_z_m,
                _ => f64::NAN,
            };
            assert!((floor - truth.story_floors_m[t.story]).abs() < 1e-9, "room {} on the wrong story", t.name);
        }
        for (a, b) in &truth.doors {
            let (ra, rb) = (room_named(&g, &truth, a), room_named(&g, &truth, b));
            assert_eq!(g.edge(ra, rb).map(|e| e.kind), Some(EdgeKind::Connected), "door {a}-{b}");
        }
        let (ra, rc) = (room_named(&g, &truth, "A"), room_named(&g, &truth, "C"));
        assert!(g.edge(ra, rc).is_none(), "no stairs: stories not connected");
        assert_eq!(g.layer_vertices(LayerId::BUILDING).count(), 1);
    }

    #[test]
    fn slabs_and_walls_connect_the_rooms_they_separate() {
        let (g, _, _) = built();
        let truth = synthetic::truth();
        let r = |n| room_named(&g, &truth, n);
        let parents = |id: NodeId| g.vertex(id).unwrap().parents().iter().copied().collect::<BTreeSet<_>>();
        let constructions: Vec<NodeId> = g.layer_vertices(LayerId::CONSTRUCTIONS).map(|v| v.id()).collect();
        let with = |role: Role, rooms: &[NodeId]| {
            let want: BTreeSet<NodeId> = rooms.iter().copied().collect();
            constructions
                .iter()
                .copied()
                .filter(|&c| g.attributes(c).unwrap().common().role == Some(role) && parents(c) == want)
                .count()
        };
        // The interior wall of story 0 separates A and B; that of story 1, C and D.
        assert_eq!(with(Role::Wall, &[r("A"), r("B")]), 1);
        assert_eq!(with(Role::Wall, &[r("C"), r("D")]), 1);
        // The slab is the ceiling of A/B and the floor of C/D: its pieces connect rooms of both stories.
        assert_eq!(with(Role::Ceiling, &[r("A"), r("C")]), 1);
        assert_eq!(with(Role::Ceiling, &[r("A"), r("D")]), 1);
        assert_eq!(with(Role::Ceiling, &[r("B"), r("D")]), 1);
        assert_eq!(with(Role::Ceiling, &[r("B"), r("C")]), 0, "B is not under C");
        // Ground floor under A and B, the roof over C and D.
        assert_eq!(with(Role::Floor, &[r("A")]), 1);
        assert_eq!(with(Role::Ceiling, &[r("D")]), 1);
        // Every construction owns mesh blocks; the A–B wall's are at x ≈ 5 m (block 6 at 0.8 m).
        assert!(constructions.iter().all(|&c| !g.attributes(c).unwrap().common().mesh_blocks.is_empty()));
        g.check_invariants().unwrap();
    }

    #[test]
    fn objects_are_assigned_to_their_rooms() {
        let (g, _, _) = built();
        let truth = synthetic::truth();
        let entities: Vec<NodeId> = g.layer_vertices(LayerId::ENTITIES).map(|v| v.id()).collect();
        assert_eq!(entities.len(), truth.objects.len());
        let mut correct = 0;
        let mut ids = BTreeMap::new();
        for o in &truth.objects {
            let e = entities
                .iter()
                .copied()
                .find(|&e| g.attributes(e).unwrap().common().class == o.label.to_string())
                .unwrap_or_else(|| panic!("{} not found", o.name));
            let bb = g.attributes(e).unwrap().common().bbox.unwrap();
            for i in 0..3 {
                assert!((bb.min[i] - o.min[i]).abs() < 1e-9 && (bb.max[i] - o.max[i]).abs() < 1e-9, "{} box", o.name);
            }
            if g.parent(e) == Some(room_named(&g, &truth, o.room)) {
                correct += 1;
            }
            ids.insert(o.name, e);
        }
        assert_eq!(correct, truth.objects.len(), "object-to-room assignment accuracy");
        assert_eq!(g.on(ids["table"]), vec![ids["laptop"]], "the laptop is on the table");
        assert_eq!(g.room_path(ids["laptop"], ids["chair"]).unwrap().len(), 2);
    }

    #[test]
    fn relations_on_next_to_in_front_of_with_last_seen() {
        let (mut g, mut b, mut vol) = built();
        let p = nalgebra::Point3::new;
        // Upstairs in D: a coffee table in front of the sofa (which stands against the wall at
        // y = 5.8), a lamp beside the sofa, a box far from both.
        vol.fill(p(6.5, 3.7, 3.2), p(7.5, 4.2, 3.6), Role::Furniture, 6);
        vol.fill(p(8.2, 4.8, 3.2), p(8.5, 5.1, 4.5), Role::Furniture, 7);
        vol.fill(p(4.0, 1.0, 3.2), p(4.4, 1.4, 3.6), Role::Furniture, 8);
        vol.update_esdf(2.0);
        b.update(&mut g, &vol, s(4)).unwrap();
        g.check_invariants().unwrap();
        let by_class =
            |c: &str| g.layer_vertices(LayerId::ENTITIES).find(|v| v.attributes.common().class == c).unwrap().id();
        let (table, laptop, sofa, coffee, lamp, bx) =
            (by_class("1"), by_class("2"), by_class("4"), by_class("6"), by_class("7"), by_class("8"));
        fn rel(g: &SceneGraph, a: NodeId, b: NodeId) -> Option<(NodeId, EdgeKind, Stamp)> {
            g.edge(a, b).map(|e| (e.source, e.kind, e.last_seen))
        }
        assert_eq!(rel(&g, laptop, table).map(|r| (r.0, r.1)), Some((laptop, EdgeKind::On)));
        assert_eq!(g.on(table), vec![laptop], "what is on the table");
        assert_eq!(
            rel(&g, coffee, sofa),
            Some((coffee, EdgeKind::InFrontOf, s(4))),
            "the coffee table is in front of the sofa"
        );
        assert_eq!(rel(&g, lamp, sofa).map(|r| r.1), Some(EdgeKind::NextTo), "the lamp is next to the sofa");
        assert!(rel(&g, bx, sofa).is_none() && rel(&g, bx, coffee).is_none() && rel(&g, coffee, lamp).is_none());
        // Entities in other rooms are never next to each other.
        let chair = by_class("3");
        assert!(g.vertex(chair).unwrap().siblings().is_empty(), "{:?}", g.vertex(chair).unwrap().siblings());
        // The lamp moves away: the relation goes; the coffee table grows: its relation is seen again.
        vol.clear(p(8.2, 4.8, 3.2), p(8.5, 5.1, 4.5));
        vol.fill(p(8.9, 1.0, 3.2), p(9.2, 1.3, 4.5), Role::Furniture, 7);
        vol.fill(p(7.5, 3.7, 3.2), p(7.7, 4.2, 3.6), Role::Furniture, 6);
        vol.update_esdf(2.0);
        g.drain_changes();
        b.update(&mut g, &vol, s(5)).unwrap();
        let c = g.drain_changes();
        assert!(rel(&g, lamp, sofa).is_none(), "moved away");
        assert!(c.edges_removed.contains(&chiro_hsg::EdgeKey::new(lamp, sofa)));
        assert_eq!(rel(&g, coffee, sofa), Some((coffee, EdgeKind::InFrontOf, s(5))));
        assert!(c.edges_updated.contains(&chiro_hsg::EdgeKey::new(coffee, sofa)));
        assert_eq!(g.attributes(coffee).unwrap().common().last_seen, s(5));
        // The laptop and table did not change: their relation keeps its time.
        assert_eq!(rel(&g, laptop, table).map(|r| r.2), Some(s(0)));
        g.check_invariants().unwrap();
    }

    #[test]
    fn updates_keep_ids_and_report_only_changes() {
        let (mut g, mut b, mut vol) = built();
        let first: Vec<NodeId> = g.vertices().map(|v| v.id()).collect();
        let first_json = io::chiro::to_string(&g);
        g.drain_changes();
        // Same volume again: nothing changes.
        let st = b.update(&mut g, &vol, s(1)).unwrap();
        assert_eq!(st.vertices_changed, 0);
        assert!(g.drain_changes().is_empty());
        // A new object in D: one vertex and one parent edge added, nothing else touched.
        vol.fill(nalgebra::Point3::new(4.0, 1.0, 3.2), nalgebra::Point3::new(4.6, 1.6, 3.7), Role::Furniture, 7);
        vol.update_esdf(2.0);
        b.update(&mut g, &vol, s(2)).unwrap();
        let c = g.drain_changes();
        assert_eq!(c.vertices_added.len(), 1, "{c:?}");
        assert!(c.vertices_removed.is_empty());
        let new = *c.vertices_added.iter().next().unwrap();
        assert_eq!(g.parent(new), g.room_of_point(&nalgebra::Point3::new(4.3, 1.3, 4.0)));
        for id in &first {
            assert!(g.vertex(*id).is_some(), "{id} kept its id");
        }
        // Split the table in two: the larger part keeps the id, the smaller gets a new one.
        let table = g.layer_vertices(LayerId::ENTITIES).find(|v| v.attributes.common().class == "1").unwrap().id();
        vol.clear(nalgebra::Point3::new(1.8, 1.0, 0.6), nalgebra::Point3::new(2.0, 2.0, 0.8));
        vol.update_esdf(2.0);
        b.update(&mut g, &vol, s(3)).unwrap();
        let c = g.drain_changes();
        assert!(g.vertex(table).is_some() && c.vertices_updated.contains(&table));
        assert_eq!(c.vertices_added.len(), 1);
        let part = *c.vertices_added.iter().next().unwrap();
        assert!(g.attributes(part).unwrap().common().bbox.unwrap().min.x >= 2.0 - 1e-9);
        // Determinism: an identical history gives identical bytes.
        let (g2, _, _) = built();
        assert_eq!(io::chiro::to_string(&g2), first_json);
    }

    /// A consumer's copy, brought up to date from a drained change set and the graph's state.
    fn apply(mirror: &mut SceneGraph, g: &SceneGraph, c: &chiro_hsg::ChangeSet) {
        for k in &c.edges_removed {
            let _ = mirror.remove_edge(k.first(), k.second());
        }
        for id in &c.vertices_removed {
            mirror.remove_vertex(*id).unwrap();
        }
        for id in &c.vertices_added {
            mirror.insert_vertex(*id, g.attributes(*id).unwrap().clone()).unwrap();
        }
        for id in &c.vertices_updated {
            let a = g.attributes(*id).unwrap().clone();
            mirror.update_vertex(*id, |m| *m = a).unwrap();
        }
        for k in c.edges_added.iter().chain(&c.edges_updated) {
            mirror.insert_edge(g.edge(k.first(), k.second()).unwrap().clone()).unwrap();
        }
    }

    #[test]
    fn a_consumer_kept_up_to_date_by_drained_change_sets_equals_the_graph() {
        let (mut g, mut b, mut vol) = built();
        let mut mirror = SceneGraph::new();
        let c = g.drain_changes();
        apply(&mut mirror, &g, &c);
        assert_eq!(io::chiro::to_string(&mirror), io::chiro::to_string(&g));
        let p = nalgebra::Point3::new;
        for k in 0..8u32 {
            // A person walking, an object added, split, moved and removed, a person expiring.
            synthetic::person_at_step(&mut vol, k);
            match k {
                2 => vol.fill(p(4.0, 1.0, 3.2), p(4.6, 1.6, 3.7), Role::Furniture, 7),
                3 => vol.clear(p(1.8, 1.0, 0.6), p(2.0, 2.0, 0.8)),
                4 => {
                    vol.clear(p(4.0, 1.0, 3.2), p(4.6, 1.6, 3.7));
                    vol.fill(p(8.0, 1.0, 3.2), p(8.6, 1.6, 3.7), Role::Furniture, 7);
                }
                5 => vol.clear(p(1.4, 1.3, 0.8), p(1.8, 1.6, 0.9)),
                _ => {}
            }
            vol.update_esdf(2.0);
            let t = if k == 7 { s(100) } else { s(i64::from(k) + 1) };
            if k == 7 {
                vol.clear_dynamic();
            }
            b.update(&mut g, &vol, t).unwrap();
            let c = g.drain_changes();
            assert!(!c.is_empty(), "update {k} changed something");
            apply(&mut mirror, &g, &c);
            mirror.check_invariants().unwrap();
            assert_eq!(io::chiro::to_string(&mirror), io::chiro::to_string(&g), "after update {k}");
        }
        assert!(g.vertices().all(|v| !v.attributes.is_time_varying()), "the person expired");
    }

    #[test]
    fn persons_are_tracked_and_discarded_with_their_meshes() {
        let (mut g, mut b, mut vol) = built();
        let static_blocks: BTreeSet<chiro_tsdf::BlockIndex> =
            g.vertices().flat_map(|v| v.attributes.common().mesh_blocks.iter().copied()).collect();
        let mut truth_track = Vec::new();
        for k in 0..6 {
            truth_track.push(synthetic::person_at_step(&mut vol, k));
            b.update(&mut g, &vol, s(i64::from(k))).unwrap();
        }
        let persons: Vec<NodeId> = g
            .layer_vertices(LayerId::ENTITIES)
            .filter(|v| v.attributes.common().role == Some(Role::Person))
            .map(|v| v.id())
            .collect();
        assert_eq!(persons.len(), 1, "one person, tracked across six updates");
        let track = g.attributes(persons[0]).unwrap().track().unwrap().samples().to_vec();
        assert_eq!(track.len(), 6);
        for (got, want) in track.iter().zip(&truth_track) {
            assert!((got.position - want).norm() < 1e-9, "{:?} vs {want:?}", got.position);
        }
        let room_b = room_named(&g, &synthetic::truth(), "B");
        assert_eq!(g.parent(persons[0]), Some(room_b));
        assert_eq!(g.entities_in_room_at(room_b, s(2)).iter().filter(|&&e| e == persons[0]).count(), 1);
        let before = g.num_vertices();
        let d = g.discard_time_varying().unwrap();
        assert_eq!(d.vertices, persons);
        assert!(!d.mesh_blocks.is_empty());
        assert_eq!(g.num_vertices(), before - 1);
        assert!(g.vertices().all(|v| v.attributes.common().role != Some(Role::Person)));
        // The static vertices still own all their blocks.
        let after: BTreeSet<chiro_tsdf::BlockIndex> =
            g.vertices().flat_map(|v| v.attributes.common().mesh_blocks.iter().copied()).collect();
        assert_eq!(after, static_blocks);
        g.check_invariants().unwrap();
    }

    #[test]
    fn a_track_survives_an_occlusion_and_expires_after_its_max_age() {
        let (mut g, mut b, mut vol) = built();
        let static_blocks: BTreeSet<chiro_tsdf::BlockIndex> =
            g.vertices().flat_map(|v| v.attributes.common().mesh_blocks.iter().copied()).collect();
        let persons = |g: &SceneGraph| -> Vec<NodeId> {
            g.layer_vertices(LayerId::ENTITIES)
                .filter(|v| v.attributes.common().role == Some(Role::Person))
                .map(|v| v.id())
                .collect()
        };
        for k in 0..3 {
            synthetic::person_at_step(&mut vol, k);
            b.update(&mut g, &vol, s(i64::from(k))).unwrap();
        }
        let id = persons(&g);
        assert_eq!(id.len(), 1);
        // Occluded for two updates: nothing of the person is seen, the track is kept.
        vol.clear_dynamic();
        for t in 3..5 {
            b.update(&mut g, &vol, s(t)).unwrap();
            assert_eq!(persons(&g), id, "kept through the occlusion at {t} s");
        }
        // Seen again 1.5 m further on, where walking on at 0.5 m/s puts it: the same vertex.
        let p = synthetic::person_at_step(&mut vol, 5);
        b.update(&mut g, &vol, s(5)).unwrap();
        assert_eq!(persons(&g), id, "the same id after the occlusion");
        let track = g.attributes(id[0]).unwrap().track().unwrap().samples().to_vec();
        assert_eq!(track.len(), 4);
        assert!((track[3].position - p).norm() < 1e-9);
        // Unseen for longer than the max age: the vertex goes, its mesh blocks with it.
        vol.clear_dynamic();
        let max_age = BuilderConfig::default().track_max_age_s as i64;
        b.update(&mut g, &vol, s(5 + max_age)).unwrap();
        assert_eq!(persons(&g), id, "not yet expired at exactly the max age");
        b.update(&mut g, &vol, s(6 + max_age)).unwrap();
        assert!(persons(&g).is_empty(), "expired after the max age");
        let after: BTreeSet<chiro_tsdf::BlockIndex> =
            g.vertices().flat_map(|v| v.attributes.common().mesh_blocks.iter().copied()).collect();
        assert_eq!(after, static_blocks, "only the static blocks are owned");
        g.check_invariants().unwrap();
    }

    #[test]
    fn bad_config_is_refused() {
        let c = BuilderConfig { room_clearance_m: f64::NAN, ..BuilderConfig::default() };
        assert!(Builder::new(c).is_err());
        let c = BuilderConfig { band_low_m: 3.0, ..BuilderConfig::default() };
        assert!(Builder::new(c).is_err());
    }
}

/// A corridor opening over its full width into a hall is split from it by shape and labelled a
/// corridor; the rooms off it through doors stay rooms.
#[test]
fn a_corridor_is_split_from_the_hall_it_opens_into() {
    use chiro_hsg::volume::DenseVolume;
    use chiro_hsg::{Builder, BuilderConfig};
    use chiro_types::Role;
    use nalgebra::Point3;
    let p = Point3::new;
    // One story, 14 m × 8 m: a 2 m corridor (y 3–5) along x from the west wall to x = 9, open
    // over its full width into a hall (x 9.2–13.8); two rooms south and two north of the corridor,
    // each through a 0.9 m door.
    let mut v = DenseVolume::new(0.1, [-2, -2, -4], [141, 81, 32]);
    v.fill(p(0.0, 0.0, -0.2), p(14.0, 8.0, 0.0), Role::Floor, 10);
    v.fill(p(0.0, 0.0, 2.8), p(14.0, 8.0, 3.0), Role::Ceiling, 11);
    v.fill(p(0.0, 0.0, 0.0), p(0.2, 8.0, 2.8), Role::Wall, 12);
    v.fill(p(13.8, 0.0, 0.0), p(14.0, 8.0, 2.8), Role::Wall, 12);
    v.fill(p(0.2, 0.0, 0.0), p(13.8, 0.2, 2.8), Role::Wall, 12);
    v.fill(p(0.2, 7.8, 0.0), p(13.8, 8.0, 2.8), Role::Wall, 12);
    for (y0, y1) in [(2.8, 3.0), (5.0, 5.2)] {
        v.fill(p(0.2, y0, 0.0), p(9.0, y1, 2.8), Role::Wall, 12);
        for x in [2.0, 6.5] {
            v.clear(p(x, y0, 0.0), p(x + 0.9, y1, 2.1));
        }
    }
    v.fill(p(9.0, 0.2, 0.0), p(9.2, 2.8, 2.8), Role::Wall, 12);
    v.fill(p(9.0, 5.2, 0.0), p(9.2, 7.8, 2.8), Role::Wall, 12);
    v.fill(p(4.5, 0.2, 0.0), p(4.7, 2.8, 2.8), Role::Wall, 12);
    v.fill(p(4.5, 5.2, 0.0), p(4.7, 7.8, 2.8), Role::Wall, 12);
    v.update_esdf(2.0);
    let mut g = SceneGraph::new();
    let mut b = Builder::new(BuilderConfig::default()).unwrap();
    b.update(&mut g, &v, Stamp::ZERO).unwrap();
    // IoU of a found room's cells with a box of free space (x0, y0, x1, y1), m.
    let iou = |r: NodeId, bx: [f64; 4]| {
        let cells = b.room_cells(r).unwrap();
        let inside = |c: &[i32; 2]| {
            let (x, y) = ((f64::from(c[0]) + 0.5) * 0.1, (f64::from(c[1]) + 0.5) * 0.1);
            x >= bx[0] && x <= bx[2] && y >= bx[1] && y <= bx[3]
        };
        let o = cells.iter().filter(|c| inside(c)).count() as f64;
        let area = (bx[2] - bx[0]) * (bx[3] - bx[1]) / 0.01;
        o / (cells.len() as f64 + area - o)
    };
    let rooms: Vec<(NodeId, RoomKind)> = g
        .layer_vertices(LayerId::ROOMS)
        .filter_map(|v| match v.attributes {
            Attributes::Room { room_kind, .. } => Some((v.id(), room_kind)),
            _ => None,
        })
        .collect();
    let corridors: Vec<NodeId> = rooms.iter().filter(|r| r.1 == RoomKind::Corridor).map(|r| r.0).collect();
    assert_eq!(corridors.len(), 1, "{rooms:?}");
    let corridor = corridors[0];
    let c_iou = iou(corridor, [0.2, 3.0, 9.0, 5.0]);
    let hall = rooms
        .iter()
        .map(|r| r.0)
        .max_by(|a, b| iou(*a, [9.2, 0.2, 13.8, 7.8]).total_cmp(&iou(*b, [9.2, 0.2, 13.8, 7.8])));
    let hall = hall.unwrap();
    let h_iou = iou(hall, [9.2, 0.2, 13.8, 7.8]);
    assert!(c_iou >= 0.8, "corridor IoU {c_iou}");
    assert!(h_iou >= 0.8, "hall IoU {h_iou}");
    assert_ne!(hall, corridor);
    assert_eq!(rooms.len(), 6, "corridor, hall and four rooms: {rooms:?}");
    assert!(g.edge(corridor.min(hall), corridor.max(hall)).is_some(), "the corridor is connected to the hall");
    // The four rooms off the corridor are rooms, each matching its box.
    for bx in [[0.2, 0.2, 4.5, 2.8], [4.7, 0.2, 9.0, 2.8], [0.2, 5.2, 4.5, 7.8], [4.7, 5.2, 9.0, 7.8]] {
        let best = rooms.iter().map(|r| (iou(r.0, bx), r.1)).max_by(|a, b| a.0.total_cmp(&b.0)).unwrap();
        assert!(best.0 >= 0.8 && best.1 == RoomKind::Room, "{bx:?}: {best:?}");
    }
    // Control: with no strip narrow enough to count (corridors at most 1.25 m wide), free space
    // alone makes the corridor and the hall one room.
    let mut g2 = SceneGraph::new();
    let mut b2 = Builder::new(BuilderConfig { corridor_max_width_m: 1.25, ..BuilderConfig::default() }).unwrap();
    b2.update(&mut g2, &v, Stamp::ZERO).unwrap();
    let n_rooms = g2.layer_vertices(LayerId::ROOMS).count();
    let joined = g2.layer_vertices(LayerId::ROOMS).any(|r| {
        let cells = b2.room_cells(r.id()).unwrap();
        let has = |x: f64, y: f64| cells.contains(&[(x / 0.1) as i32, (y / 0.1) as i32]);
        has(4.0, 4.0) && has(11.5, 4.0)
    });
    assert!(joined && n_rooms == 5, "{n_rooms} rooms without the split");
}
