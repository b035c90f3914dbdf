//! chiro's own scene-graph JSON: everything the graph holds, nothing lost on a round trip.
//!
//! Schema (version 1; every field present on write, unknown fields refused on read):
//!
//! ```json
//! { "format": "chiro-hsg", "version": 1,
//!   "layers":   [ { "id": 3, "name": "rooms", "kind": "rooms", "level": 30, "single_parent": true } ],
//!   "vertices": [ { "id": "R0",
//!                   "attributes": { "kind": "room", "room_kind": "corridor",
//!                     "common": { "name": "hall", "position": [1.0, 2.0, 0.0],
//!                                 "bbox": { "min": [0, 0, 0], "max": [4, 2, 3] },
//!                                 "role": "floor", "class": "hallway", "confidence": 1.0,
//!                                 "mesh_blocks": [[0, 0, 0]], "first_seen": 0, "last_seen": 5,
//!                                 "extra": {} } } } ],
//!   "edges":    [ { "source": "S0", "target": "R0", "kind": "parent", "weight": null, "last_seen": 5 } ] }
//! ```
//!
//! - `layers[].kind`: `building | stories | rooms | constructions | entities | generic`;
//!   `level` orders abstraction (a parent's layer has the smaller level).
//! - `vertices[].id`: `B`/`S`/`R`/`C`/`O` + index for the five paper layers, `L<layer>:<index>`
//!   for others. `attributes.kind` must match the layer's kind: `building`, `story` (with
//!   `floor_z_m`, `ceiling_z_m`), `room` (with `room_kind`: `room | corridor | stairs`),
//!   `construction`, `entity` (with `track`: null or `[{"stamp": ns, "position": [x, y, z]}]`,
//!   time strictly increasing), `generic`. Positions in metres, world frame; stamps in integer
//!   nanoseconds since the Unix epoch.
//! - `edges[].kind`: `parent` (source is the parent) or a relation within one layer: `on`,
//!   `next_to`, `in_front_of`, `distance` (weight = metres), `connected`.
//!
//! Vertices and edges are written sorted by id, so equal graphs give identical bytes.

use crate::{Attributes, Edge, HsgError, LayerInfo, NodeId, SceneGraph};

/// The `format` tag of the file.
pub const FORMAT_TAG: &str = "chiro-hsg";
/// The schema version written and read.
pub const FORMAT_VERSION: u32 = 1;

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Doc {
    format: String,
    version: u32,
    layers: Vec<LayerInfo>,
    vertices: Vec<VertexDoc>,
    edges: Vec<Edge>,
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct VertexDoc {
    id: NodeId,
    attributes: Attributes,
}

/// Writes the graph as chiro JSON (pretty, sorted, deterministic).
pub fn to_string(g: &SceneGraph) -> String {
    let doc = Doc {
        format: FORMAT_TAG.to_owned(),
        version: FORMAT_VERSION,
        layers: g.layers().cloned().collect(),
        vertices: g.vertices().map(|v| VertexDoc { id: v.id(), attributes: v.attributes.clone() }).collect(),
        edges: g.edges().cloned().collect(),
    };
    // Serializing plain data with string keys cannot fail; fall back to an empty object anyway.
    serde_json::to_string_pretty(&doc).unwrap_or_else(|_| "{}".to_owned())
}

/// Reads chiro JSON; `file` names the input in errors.
pub fn from_str(text: &str, file: &str) -> Result<SceneGraph, HsgError> {
    let doc: Doc = serde_json::from_str(text).map_err(|e| super::json_error(file, &e))?;
    let at = |field: String, e: HsgError| HsgError::Parse { file: file.to_owned(), line: 0, field, why: e.to_string() };
    if doc.format != FORMAT_TAG {
        return Err(HsgError::Parse {
            file: file.to_owned(),
            line: 0,
            field: "format".into(),
            why: format!("`{}` is not `{FORMAT_TAG}`", doc.format),
        });
    }
    if doc.version != FORMAT_VERSION {
        return Err(HsgError::Parse {
            file: file.to_owned(),
            line: 0,
            field: "version".into(),
            why: format!("version {} is not supported (this build reads {FORMAT_VERSION})", doc.version),
        });
    }
    let mut g = SceneGraph::without_layers();
    for (i, l) in doc.layers.into_iter().enumerate() {
        g.insert_layer(l).map_err(|e| at(format!("layers[{i}]"), e))?;
    }
    for (i, v) in doc.vertices.into_iter().enumerate() {
        g.insert_vertex(v.id, v.attributes).map_err(|e| at(format!("vertices[{i}] ({})", v.id), e))?;
    }
    for (i, e) in doc.edges.into_iter().enumerate() {
        let name = format!("edges[{i}] ({} - {})", e.source, e.target);
        if g.edge(e.source, e.target).is_some() {
            return Err(HsgError::Parse { file: file.to_owned(), line: 0, field: name, why: "duplicate edge".into() });
        }
        g.insert_edge(e).map_err(|err| at(name, err))?;
    }
    Ok(g)
}
