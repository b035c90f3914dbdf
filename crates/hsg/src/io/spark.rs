//! Spark-DSG JSON (what Hydra writes; the `spark-dsg` Python package reads it).
//!
//! Read: both the v1.0 encoding (`layer_ids`, dynamic nodes with `prefix` and `timestamp`) and
//! the v1.1 encoding (`SPARK_DSG_header`, `layer_keys`, nodes with `partition`). Written: v1.1.
//!
//! Layers (Spark-DSG numbers higher = more abstract; chiro's levels the other way round):
//!
//! | Spark-DSG layer | chiro layer |
//! |---|---|
//! | 5 BUILDINGS | 1 building |
//! | 6 STORIES (written by chiro) | 2 stories |
//! | 4 ROOMS | 3 rooms |
//! | 7 CONSTRUCTIONS (written by chiro) | 4 constructions |
//! | 2 OBJECTS (partition 0) | 5 entities |
//! | 3 PLACES | 6 `places` (generic) |
//! | 2 AGENTS (partition ≠ 0: the prefix) | 7 `agents` (generic) |
//! | L in 1, 8..=155 | 100 + L (generic) |
//! | 1000 + L | L (other chiro generic layers below 100) |
//!
//! Each imported vertex keeps its Spark-DSG id, layer, partition and full attribute object in
//! `extra["spark"]`, so that a graph read and written again keeps every node attribute; the
//! position, name, last-update time and bounding box are taken from chiro's attributes on
//! write. An edge joining two layers becomes a parent edge (parent = the more abstract end),
//! an edge within a layer a `connected` relation with the Spark-DSG weight.

use std::collections::BTreeMap;

use chiro_tsdf::BlockIndex;
use chiro_types::{Role, Stamp};
use nalgebra::Point3;
use serde_json::{Map, Value, json};

use crate::{
    Aabb, Attributes, Common, Edge, EdgeKind, HsgError, LayerId, LayerInfo, LayerKind, NodeId, RoomKind, SceneGraph,
};

/// chiro layer that holds Spark-DSG places.
pub const PLACES: LayerId = LayerId(6);
/// chiro layer that holds Spark-DSG agent poses.
pub const AGENTS: LayerId = LayerId(7);

const SYMBOL_INDEX_MASK: u64 = (1 << 56) - 1;
/// Spark-DSG's "no semantic label".
const NO_LABEL: u64 = 4_294_967_295;

struct Ctx<'a> {
    file: &'a str,
}

impl Ctx<'_> {
    fn err(&self, field: impl Into<String>, why: impl Into<String>) -> HsgError {
        HsgError::Parse { file: self.file.to_owned(), line: 0, field: field.into(), why: why.into() }
    }
}

/// chiro layer for a Spark-DSG layer and partition.
fn chiro_layer(layer: u64, partition: u64) -> Option<LayerId> {
    Some(match (layer, partition) {
        (5, _) => LayerId::BUILDING,
        (6, _) => LayerId::STORIES,
        (4, _) => LayerId::ROOMS,
        (7, _) => LayerId::CONSTRUCTIONS,
        (2, 0) => LayerId::ENTITIES,
        (3, _) => PLACES,
        (2, _) => AGENTS,
        (l @ (1 | 8..=155), _) => LayerId(u8::try_from(100 + l).ok()?),
        (l @ 1000..=1099, _) => LayerId(u8::try_from(l - 1000).ok()?),
        _ => return None,
    })
}

/// Spark-DSG layer number and name for a chiro layer.
fn spark_layer(info: &LayerInfo) -> (u64, String) {
    match info.id {
        LayerId::BUILDING => (5, "BUILDINGS".into()),
        LayerId::STORIES => (6, "STORIES".into()),
        LayerId::ROOMS => (4, "ROOMS".into()),
        LayerId::CONSTRUCTIONS => (7, "CONSTRUCTIONS".into()),
        LayerId::ENTITIES => (2, "OBJECTS".into()),
        PLACES => (3, "PLACES".into()),
        AGENTS => (2, "AGENTS".into()),
        LayerId(l) if l >= 100 => (u64::from(l) - 100, info.name.to_ascii_uppercase()),
        LayerId(l) => (1000 + u64::from(l), info.name.to_ascii_uppercase()),
    }
}

fn layer_info(id: LayerId, spark_layer: u64, names: &BTreeMap<u64, String>) -> LayerInfo {
    if let Some(paper) = LayerInfo::paper_layers().into_iter().find(|l| l.id == id) {
        return paper;
    }
    let generic = |name: &str, level| LayerInfo {
        id,
        name: name.to_owned(),
        kind: LayerKind::Generic,
        level,
        single_parent: false,
    };
    match id {
        PLACES => generic("places", 35),
        AGENTS => generic("agents", 55),
        _ => {
            let name =
                names.get(&spark_layer).map(|n| n.to_ascii_lowercase()).unwrap_or(format!("spark_{spark_layer}"));
            // Keep Spark-DSG's order: a higher Spark layer is more abstract (smaller chiro level).
            generic(&name, 100 - 10 * i32::try_from(spark_layer.min(1000)).unwrap_or(1000))
        }
    }
}

fn number(v: &Value) -> Option<f64> {
    v.as_f64().filter(|x| x.is_finite())
}

fn point(v: Option<&Value>) -> Option<Point3<f64>> {
    let a = v?.as_array()?;
    match a.as_slice() {
        [x, y, z] => Some(Point3::new(number(x)?, number(y)?, number(z)?)),
        _ => None,
    }
}

/// Bounding box of either encoding; `Ok(None)` for `"type": "INVALID"` or absent.
fn bbox(attrs: &Map<String, Value>, ctx: &Ctx, field: &str) -> Result<Option<Aabb>, HsgError> {
    let Some(b) = attrs.get("bounding_box") else { return Ok(None) };
    let bad = || ctx.err(format!("{field}.bounding_box"), "expected min/max or dimensions/world_P_center of 3 numbers");
    if b.get("type").and_then(Value::as_str) == Some("INVALID") {
        return Ok(None);
    }
    if let (Some(min), Some(max)) = (b.get("min"), b.get("max")) {
        let (min, max) = (point(Some(min)).ok_or_else(bad)?, point(Some(max)).ok_or_else(bad)?);
        return Ok(Some(Aabb::from_corners(min, max)));
    }
    let c = point(b.get("world_P_center")).ok_or_else(bad)?;
    let d = point(b.get("dimensions")).ok_or_else(bad)?;
    let half = d.coords.abs() / 2.0;
    Ok(Some(Aabb { min: c - half, max: c + half }))
}

fn stamp(v: Option<&Value>) -> Stamp {
    v.and_then(|x| x.as_i64().or_else(|| x.as_u64().map(|u| i64::try_from(u).unwrap_or(i64::MAX))))
        .map(Stamp::from_nanos)
        .unwrap_or(Stamp::ZERO)
}

/// Reads Spark-DSG JSON; `file` names the input in errors.
pub fn from_str(text: &str, file: &str) -> Result<SceneGraph, HsgError> {
    let ctx = Ctx { file };
    let root: Value = serde_json::from_str(text).map_err(|e| super::json_error(file, &e))?;
    let root = root.as_object().ok_or_else(|| ctx.err("<root>", "expected a JSON object"))?;
    let nodes =
        root.get("nodes").and_then(Value::as_array).ok_or_else(|| ctx.err("nodes", "missing or not an array"))?;
    let edges =
        root.get("edges").and_then(Value::as_array).ok_or_else(|| ctx.err("edges", "missing or not an array"))?;
    let mut names = BTreeMap::new();
    if let Some(ln) = root.get("layer_names").and_then(Value::as_object) {
        for (name, key) in ln {
            if let Some(l) = key.get("layer").and_then(Value::as_u64) {
                names.entry(l).or_insert_with(|| name.clone());
            }
        }
    }

    let mut g = SceneGraph::without_layers();
    let mut ids: BTreeMap<u64, NodeId> = BTreeMap::new();
    let mut pending: Vec<(u64, LayerId, Attributes)> = Vec::with_capacity(nodes.len());
    for (i, n) in nodes.iter().enumerate() {
        let field = format!("nodes[{i}]");
        let sid = n
            .get("id")
            .and_then(Value::as_u64)
            .ok_or_else(|| ctx.err(format!("{field}.id"), "missing or not an unsigned integer"))?;
        let field = format!("nodes[{i}] (id {sid})");
        let (layer, mut partition) = match n.get("layer") {
            Some(Value::Object(k)) => {
                (k.get("layer").and_then(Value::as_u64), k.get("partition").and_then(Value::as_u64))
            }
            Some(v) => (v.as_u64(), None),
            None => (None, None),
        };
        let layer = layer.ok_or_else(|| ctx.err(format!("{field}.layer"), "missing or not an unsigned integer"))?;
        partition = partition
            .or_else(|| n.get("partition").and_then(Value::as_u64))
            .or_else(|| n.get("prefix").and_then(Value::as_u64));
        let partition = partition.unwrap_or(0);
        let attrs = n
            .get("attributes")
            .and_then(Value::as_object)
            .ok_or_else(|| ctx.err(format!("{field}.attributes"), "missing or not an object"))?;
        let kind = attrs
            .get("type")
            .and_then(Value::as_str)
            .ok_or_else(|| ctx.err(format!("{field}.attributes.type"), "missing or not a string"))?;
        let position = point(attrs.get("position"))
            .ok_or_else(|| ctx.err(format!("{field}.attributes.position"), "missing or not 3 finite numbers"))?;
        let cl = chiro_layer(layer, partition)
            .ok_or_else(|| ctx.err(format!("{field}.layer"), format!("layer {layer} has no chiro layer")))?;
        if g.layer(cl).is_none() {
            g.insert_layer(layer_info(cl, layer, &names)).map_err(|e| ctx.err(&field, e.to_string()))?;
        }
        let mut common = Common::at(position);
        common.name = attrs.get("name").and_then(Value::as_str).unwrap_or_default().to_owned();
        common.bbox = bbox(attrs, &ctx, &field)?;
        common.last_seen = stamp(attrs.get("last_update_time_ns"));
        common.first_seen = common.last_seen.min(stamp(n.get("timestamp").or_else(|| attrs.get("timestamp"))));
        if let Some(label) = attrs.get("semantic_label").and_then(Value::as_u64).filter(|&l| l != NO_LABEL) {
            common.class = label.to_string();
        }
        if let Some(conns) = attrs.get("voxblox_mesh_connections").and_then(Value::as_array) {
            for c in conns {
                if let Some([x, y, z]) = c.get("block").and_then(Value::as_array).map(Vec::as_slice) {
                    let to_i = |v: &Value| v.as_i64().and_then(|v| i32::try_from(v).ok());
                    if let (Some(x), Some(y), Some(z)) = (to_i(x), to_i(y), to_i(z)) {
                        common.mesh_blocks.insert(BlockIndex::new(x, y, z));
                    }
                }
            }
        }
        if kind == "AgentNodeAttributes" {
            common.role = Some(Role::Agent);
        }
        let mut spark = Map::new();
        spark.insert("id".into(), json!(sid));
        spark.insert("layer".into(), json!(layer));
        spark.insert("partition".into(), json!(partition));
        spark.insert("attributes".into(), Value::Object(attrs.clone()));
        if let Some(t) = n.get("timestamp") {
            spark.insert("timestamp".into(), t.clone());
        }
        common.extra.insert("spark".into(), Value::Object(spark));
        let info_kind = g.layer(cl).map(|l| l.kind).unwrap_or(LayerKind::Generic);
        let attributes = match info_kind {
            LayerKind::Building => Attributes::building(common),
            LayerKind::Stories => {
                let (f, c) = common.bbox.map(|b| (b.min.z, b.max.z)).unwrap_or((position.z, position.z));
                Attributes::story(common, f, c)
            }
            LayerKind::Rooms => Attributes::room(common, RoomKind::Room),
            LayerKind::Constructions => Attributes::construction(common),
            LayerKind::Entities => Attributes::Entity { common, track: None },
            LayerKind::Generic => Attributes::generic(common),
        };
        pending.push((sid, cl, attributes));
    }
    // Keep Spark-DSG indices where they fit and are free; number the rest after them.
    let mut deferred = Vec::new();
    for (sid, cl, attributes) in pending {
        let index = u32::try_from(sid & SYMBOL_INDEX_MASK).ok();
        if ids.contains_key(&sid) {
            return Err(ctx.err(format!("node id {sid}"), "duplicate node id"));
        }
        match index.filter(|&i| g.vertex(NodeId::new(cl, i)).is_none()) {
            Some(i) => {
                let id = NodeId::new(cl, i);
                g.insert_vertex(id, attributes).map_err(|e| ctx.err(format!("node id {sid}"), e.to_string()))?;
                ids.insert(sid, id);
            }
            None => deferred.push((sid, cl, attributes)),
        }
    }
    for (sid, cl, attributes) in deferred {
        let id = g.add_vertex(cl, attributes).map_err(|e| ctx.err(format!("node id {sid}"), e.to_string()))?;
        ids.insert(sid, id);
    }

    for (i, e) in edges.iter().enumerate() {
        let field = format!("edges[{i}]");
        let end = |k: &str| -> Result<NodeId, HsgError> {
            let sid = e
                .get(k)
                .and_then(Value::as_u64)
                .ok_or_else(|| ctx.err(format!("{field}.{k}"), "missing or not an unsigned integer"))?;
            ids.get(&sid).copied().ok_or_else(|| ctx.err(format!("{field}.{k}"), format!("node {sid} does not exist")))
        };
        let (s, t) = (end("source")?, end("target")?);
        let info = e.get("info");
        let weighted = info.and_then(|i| i.get("weighted")).and_then(Value::as_bool).unwrap_or(false);
        let weight = if weighted { info.and_then(|i| i.get("weight")).and_then(number) } else { None };
        let edge = if s.layer() == t.layer() {
            Edge { source: s, target: t, kind: EdgeKind::Connected, weight, last_seen: Stamp::ZERO }
        } else {
            let level = |id: NodeId| g.layer(id.layer()).map(|l| l.level).unwrap_or(0);
            let (p, c) = if level(s) < level(t) { (s, t) } else { (t, s) };
            Edge { source: p, target: c, kind: EdgeKind::Parent, weight, last_seen: Stamp::ZERO }
        };
        if g.edge(s, t).is_some() {
            return Err(ctx.err(field, format!("duplicate edge {s} - {t}")));
        }
        g.insert_edge(edge).map_err(|err| ctx.err(&field, err.to_string()))?;
    }
    Ok(g)
}

/// The Spark-DSG id chiro gives a vertex without an imported one.
fn synthesized_id(id: NodeId) -> u64 {
    let index = u64::from(id.index());
    match id.layer() {
        PLACES => (u64::from(b'p') << 56) | index,
        AGENTS => (u64::from(b'a') << 56) | index,
        // Other generic layers share the prefix `L`; the layer id goes above the index.
        l if l.letter() == 'L' => (u64::from(b'L') << 56) | (u64::from(l.0) << 32) | index,
        l => ((l.letter() as u64) << 56) | index,
    }
}

fn spark_bbox(b: &Aabb) -> Value {
    let c = b.center();
    let d = b.max - b.min;
    json!({
        "type": "AABB",
        "dimensions": [d.x, d.y, d.z],
        "world_P_center": [c.x, c.y, c.z],
        "world_R_center": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0},
    })
}

fn template(kind: &str) -> Map<String, Value> {
    let mut m = Map::new();
    m.insert(
        "bounding_box".into(),
        json!({"dimensions": [0.0, 0.0, 0.0], "type": "INVALID", "world_P_center": [0.0, 0.0, 0.0],
               "world_R_center": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}),
    );
    m.insert("color".into(), json!({"a": 255, "b": 0, "g": 0, "r": 0}));
    m.insert("is_active".into(), json!(false));
    m.insert("is_predicted".into(), json!(false));
    m.insert("metadata".into(), json!({}));
    m.insert("semantic_feature".into(), json!({"cols": 0, "data": null, "rows": 0}));
    m.insert("semantic_label".into(), json!(NO_LABEL));
    m.insert("type".into(), json!(kind));
    match kind {
        "ObjectNodeAttributes" => {
            m.insert("mesh_connections".into(), json!([]));
            m.insert("registered".into(), json!(false));
            m.insert("world_R_object".into(), json!({"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}));
        }
        "RoomNodeAttributes" => {
            m.insert("semantic_class_probabilities".into(), json!({}));
        }
        _ => {}
    }
    m
}

/// Rewrites the attribute fields whose encoding changed after Spark-DSG v1.0 (what the
/// v1.1 reader insists on): boxes as centre + dimensions, colours as RGBA objects, an agent's
/// time stamp inside its attributes.
fn upgrade_v1_0(attrs: &mut Map<String, Value>, node_timestamp: Option<&Value>) {
    if let Some(b) = attrs.get("bounding_box").and_then(Value::as_object)
        && !b.contains_key("dimensions")
        && let (Some(min), Some(max)) = (point(b.get("min")), point(b.get("max")))
    {
        let mut nb = b.clone();
        nb.remove("min");
        nb.remove("max");
        let d = max - min;
        nb.insert("dimensions".into(), json!([d.x, d.y, d.z]));
        if !nb.contains_key("world_P_center") {
            let c = nalgebra::center(&min, &max);
            nb.insert("world_P_center".into(), json!([c.x, c.y, c.z]));
        }
        attrs.insert("bounding_box".into(), Value::Object(nb));
    }
    if let Some([r, g, b]) = attrs.get("color").and_then(Value::as_array).map(Vec::as_slice) {
        let rgba = json!({"r": r, "g": g, "b": b, "a": 255});
        attrs.insert("color".into(), rgba);
    }
    if attrs.get("type").and_then(Value::as_str) == Some("AgentNodeAttributes")
        && !attrs.contains_key("timestamp")
        && let Some(t) = node_timestamp
    {
        attrs.insert("timestamp".into(), t.clone());
    }
}

/// Writes Spark-DSG JSON (v1.1 encoding), sorted and deterministic.
pub fn to_string(g: &SceneGraph) -> Result<String, HsgError> {
    let err = |field: String, why: String| HsgError::Parse { file: "<output>".into(), line: 0, field, why };
    let mut sids: BTreeMap<NodeId, u64> = BTreeMap::new();
    let mut taken: BTreeMap<u64, NodeId> = BTreeMap::new();
    let mut nodes = Vec::with_capacity(g.num_vertices());
    let mut layer_keys: BTreeMap<(u64, u64), ()> = BTreeMap::new();
    let mut layer_names = Map::new();
    for info in g.layers() {
        let (l, name) = spark_layer(info);
        layer_keys.insert((l, 0), ());
        layer_names.insert(name, json!({"layer": l, "partition": 0}));
    }
    for v in g.vertices() {
        let c = v.attributes.common();
        let info = g.layer(v.id().layer()).ok_or(HsgError::UnknownLayer(v.id().layer()))?;
        let spark = c.extra.get("spark").and_then(Value::as_object);
        let (default_layer, _) = spark_layer(info);
        let sid = spark.and_then(|s| s.get("id")).and_then(Value::as_u64).unwrap_or_else(|| synthesized_id(v.id()));
        let layer = spark.and_then(|s| s.get("layer")).and_then(Value::as_u64).unwrap_or(default_layer);
        let partition = spark.and_then(|s| s.get("partition")).and_then(Value::as_u64).unwrap_or(0);
        if let Some(other) = taken.insert(sid, v.id()) {
            return Err(err(v.id().to_string(), format!("Spark-DSG id {sid} is also that of {other}")));
        }
        sids.insert(v.id(), sid);
        layer_keys.insert((layer, partition), ());
        let mut attrs = match spark.and_then(|s| s.get("attributes")).and_then(Value::as_object) {
            Some(a) => a.clone(),
            None => {
                let kind = match &v.attributes {
                    Attributes::Room { .. } => "RoomNodeAttributes",
                    Attributes::Entity { .. } => "ObjectNodeAttributes",
                    _ => "SemanticNodeAttributes",
                };
                let mut t = template(kind);
                if !c.class.is_empty()
                    && let Ok(label) = c.class.parse::<u32>()
                {
                    t.insert("semantic_label".into(), json!(label));
                }
                t
            }
        };
        upgrade_v1_0(&mut attrs, spark.and_then(|s| s.get("timestamp")));
        attrs.insert("position".into(), json!([c.position.x, c.position.y, c.position.z]));
        attrs.insert("name".into(), json!(c.name));
        attrs.insert("last_update_time_ns".into(), json!(c.last_seen.as_nanos()));
        if let Some(b) = &c.bbox {
            let keep = bbox(&attrs, &Ctx { file: "<output>" }, "").ok().flatten();
            // Keep the original encoding where the box did not change.
            if keep.is_none_or(|k| (k.min - b.min).norm() > 1e-9 || (k.max - b.max).norm() > 1e-9) {
                attrs.insert("bounding_box".into(), spark_bbox(b));
            }
        }
        let mut node = Map::new();
        node.insert("attributes".into(), Value::Object(attrs));
        node.insert("id".into(), json!(sid));
        node.insert("layer".into(), json!(layer));
        node.insert("partition".into(), json!(partition));
        nodes.push(Value::Object(node));
    }
    let mut edges = Vec::with_capacity(g.num_edges());
    for e in g.edges() {
        let (Some(&s), Some(&t)) = (sids.get(&e.source), sids.get(&e.target)) else {
            return Err(err(format!("{} - {}", e.source, e.target), "edge to a vertex not written".into()));
        };
        edges.push(json!({
            "info": {"metadata": {}, "type": "EdgeAttributes", "weight": e.weight.unwrap_or(1.0), "weighted": e.weight.is_some()},
            "source": s,
            "target": t,
        }));
    }
    let doc = json!({
        "SPARK_DSG_header": {"project_name": "main", "version": {"major": 1, "minor": 1, "patch": 3}},
        "directed": false,
        "edges": edges,
        "layer_keys": layer_keys.keys().map(|(l, p)| json!({"layer": l, "partition": p})).collect::<Vec<_>>(),
        "layer_names": layer_names,
        "metadata": {},
        "multigraph": false,
        "nodes": nodes,
    });
    serde_json::to_string(&doc).map_err(|e| err("<document>".into(), e.to_string()))
}
