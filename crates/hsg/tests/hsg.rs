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
