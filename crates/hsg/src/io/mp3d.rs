//! Matterport3D `.house` import and export (ASCII 1.1): building → levels (stories) → regions
//! (rooms) → objects (entities), with portals as `connected` relations between rooms.
//! [`to_string`] writes a graph back (and documents the defaults for what a chiro graph lacks).
//!
//! Records read (whitespace-separated, one per line; field layout of the Matterport3D
//! `house_segmentations` documentation):
//!
//! ```text
//! H name label #images #panoramas #vertices #surfaces #segments #objects #categories #regions #portals #levels 0 0 0 0 0 xlo ylo zlo xhi yhi zhi 0 0 0 0 0
//! L level_index #regions label px py pz xlo ylo zlo xhi yhi zhi 0 0 0 0 0
//! R region_index level_index 0 0 label px py pz xlo ylo zlo xhi yhi zhi height 0 0 0 0
//! P portal_index region0_index region1_index label xlo ylo zlo xhi yhi zhi 0 0 0 0
//! C category_index category_mapping_index category_mapping_name mpcat40_index mpcat40_name 0 0 0 0 0
//! O object_index region_index category_index px py pz a0x a0y a0z a1x a1y a1z r0 r1 r2 0 0 0 0 0 0 0 0
//! ```
//!
//! Surfaces, vertices, images, panoramas and segments are skipped. The header's level, region,
//! object and category counts must match the records (a truncated file is an error). Every
//! object becomes an entity (its mpcat40 category gives the role: `wall` → [`Role::Wall`] and
//! so on), so that the object count is kept; its oriented box becomes the enclosing AABB.
//! Ids: `S<level>`, `R<region>`, `O<object>` keep the file's indices; the building is `B0`.
//! Each vertex keeps its record's values under `extra["mp3d"]["record"]` (labels, heights, an
//! object's category indices, axes and radii), so that [`to_string`] writes them back.

use std::collections::BTreeMap;

use chiro_types::{Role, Stamp};
use nalgebra::{Point3, Vector3};
use serde_json::json;

use crate::{Aabb, Attributes, Common, EdgeKind, HsgError, LayerId, NodeId, RoomKind, SceneGraph};

/// The name of a Matterport3D region label code.
pub fn region_label_name(code: &str) -> &'static str {
    match code {
        "a" => "bathroom",
        "b" => "bedroom",
        "c" => "closet",
        "d" => "dining room",
        "e" => "entryway",
        "f" => "family room",
        "g" => "garage",
        "h" => "hallway",
        "i" => "library",
        "j" => "laundry room",
        "k" => "kitchen",
        "l" => "living room",
        "m" => "meeting room",
        "n" => "lounge",
        "o" => "office",
        "p" => "porch",
        "r" => "rec room",
        "s" => "stairs",
        "t" => "toilet",
        "u" => "utility room",
        "v" => "tv room",
        "w" => "gym",
        "x" => "outdoor",
        "y" => "balcony",
        "z" => "other room",
        "B" => "bar",
        "C" => "classroom",
        "D" => "dining booth",
        "S" => "spa",
        "T" => "tv",
        "Z" => "junk",
        _ => "unlabeled",
    }
}

/// The role of an mpcat40 category name.
fn role_of_category(mpcat40: &str) -> Role {
    match mpcat40 {
        "wall" => Role::Wall,
        "floor" => Role::Floor,
        "ceiling" => Role::Ceiling,
        "door" => Role::Door,
        "window" => Role::Window,
        "stairs" => Role::Stairs,
        "railing" | "column" | "beam" => Role::Other,
        "plant" => Role::Vegetation,
        "void" | "misc" | "unlabeled" | "objects" => Role::Other,
        _ => Role::Furniture,
    }
}

struct Line<'a> {
    file: &'a str,
    line: usize,
    kind: &'a str,
    tok: Vec<&'a str>,
}

impl Line<'_> {
    fn err(&self, field: &str, why: impl Into<String>) -> HsgError {
        HsgError::Parse {
            file: self.file.to_owned(),
            line: self.line,
            field: format!("{} {}", self.kind, field),
            why: why.into(),
        }
    }
    fn need(&self, n: usize, layout: &str) -> Result<(), HsgError> {
        if self.tok.len() < n {
            return Err(self.err("record", format!("expected {n} fields ({layout}), found {}", self.tok.len())));
        }
        Ok(())
    }
    fn str(&self, i: usize, name: &str) -> Result<&str, HsgError> {
        self.tok.get(i).copied().ok_or_else(|| self.err(name, "missing"))
    }
    fn int(&self, i: usize, name: &str) -> Result<i64, HsgError> {
        let s = self.str(i, name)?;
        s.parse().map_err(|_| self.err(name, format!("`{s}` is not an integer")))
    }
    fn float(&self, i: usize, name: &str) -> Result<f64, HsgError> {
        let s = self.str(i, name)?;
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| self.err(name, format!("`{s}` is not a finite number")))
    }
    fn vec3(&self, i: usize, name: &str) -> Result<Vector3<f64>, HsgError> {
        Ok(Vector3::new(self.float(i, name)?, self.float(i + 1, name)?, self.float(i + 2, name)?))
    }
    fn index(&self, i: usize, name: &str) -> Result<u32, HsgError> {
        let v = self.int(i, name)?;
        u32::try_from(v).map_err(|_| self.err(name, format!("{v} is not a valid index")))
    }
    fn aabb(&self, i: usize, name: &str) -> Result<Aabb, HsgError> {
        let lo = self.vec3(i, name)?;
        let hi = self.vec3(i + 3, name)?;
        Ok(Aabb::from_corners(Point3::from(lo), Point3::from(hi)))
    }
}

/// Reads a `.house` file's text; `file` names the input in errors.
pub fn from_str(text: &str, file: &str) -> Result<SceneGraph, HsgError> {
    let mut lines = text.lines().enumerate();
    let first = lines.next().map(|(_, l)| l.trim()).unwrap_or_default();
    if !first.starts_with("ASCII") {
        return Err(HsgError::Parse {
            file: file.to_owned(),
            line: 1,
            field: "header".into(),
            why: format!("expected `ASCII 1.1`, found `{first}`"),
        });
    }
    let mut header: Option<(Line, [i64; 4])> = None;
    let mut levels = Vec::new();
    let mut regions = Vec::new();
    let mut portals = Vec::new();
    let mut objects = Vec::new();
    // index -> (mapping name, mpcat40 name, mapping index, mpcat40 index)
    let mut categories: BTreeMap<i64, (String, String, i64, i64)> = BTreeMap::new();
    for (i, raw) in lines {
        let tok: Vec<&str> = raw.split_whitespace().collect();
        let Some(&kind) = tok.first() else { continue };
        let l = Line { file, line: i + 1, kind, tok };
        match kind {
            "H" => {
                l.need(24, "H name label #images #panoramas #vertices #surfaces #segments #objects #categories #regions #portals #levels ... bbox")?;
                let counts =
                    [l.int(8, "#objects")?, l.int(9, "#categories")?, l.int(10, "#regions")?, l.int(12, "#levels")?];
                header = Some((l, counts));
            }
            "L" => {
                l.need(13, "L level_index #regions label px py pz xlo ylo zlo xhi yhi zhi")?;
                levels.push(l);
            }
            "R" => {
                l.need(16, "R region_index level_index 0 0 label px py pz xlo ylo zlo xhi yhi zhi height")?;
                regions.push(l);
            }
            "P" => {
                // Portals (`P index r0 r1 label ...`) and panoramas (`P name index region 0 ...`)
                // share the letter; a portal has an integer index and a non-numeric label.
                let is_portal = l.tok.get(1).is_some_and(|t| t.parse::<i64>().is_ok())
                    && l.tok.get(4).is_some_and(|t| t.parse::<f64>().is_err());
                if is_portal {
                    l.need(11, "P portal_index region0_index region1_index label xlo ylo zlo xhi yhi zhi")?;
                    portals.push(l);
                }
            }
            "C" => {
                l.need(6, "C category_index category_mapping_index category_mapping_name mpcat40_index mpcat40_name")?;
                let idx = l.int(1, "category_index")?;
                let mapping = l.int(2, "category_mapping_index")?;
                let name = l.str(3, "category_mapping_name")?.replace('#', " ");
                let cat40_index = l.int(4, "mpcat40_index")?;
                let cat40 = l.str(5, "mpcat40_name")?.replace('#', " ");
                if categories.insert(idx, (name, cat40, mapping, cat40_index)).is_some() {
                    return Err(l.err("category_index", format!("category {idx} defined twice")));
                }
            }
            "O" => {
                l.need(16, "O object_index region_index category_index px py pz a0x a0y a0z a1x a1y a1z r0 r1 r2")?;
                objects.push(l);
            }
            "S" | "V" | "I" | "E" => {}
            other => {
                return Err(l.err("record", format!("unknown record type `{other}`")));
            }
        }
    }
    let Some((h, [n_objects, n_categories, n_regions, n_levels])) = header else {
        return Err(HsgError::Parse {
            file: file.to_owned(),
            line: 0,
            field: "H".into(),
            why: "no header record".into(),
        });
    };
    for (what, want, got) in [
        ("#levels", n_levels, levels.len()),
        ("#regions", n_regions, regions.len()),
        ("#objects", n_objects, objects.len()),
        ("#categories", n_categories, categories.len()),
    ] {
        if usize::try_from(want).ok() != Some(got) {
            return Err(h.err(what, format!("header says {want}, the file has {got} records (truncated?)")));
        }
    }

    let mut g = SceneGraph::new();
    let t0 = Stamp::ZERO;
    let extra = |l: &Line, m: serde_json::Value| {
        let mut c = BTreeMap::new();
        c.insert("mp3d".to_owned(), json!({"line": l.line, "record": m}));
        c
    };
    let building_box = h.aabb(18, "bbox")?;
    let mut b = Common::at(building_box.center()).with_bbox(building_box).named(match h.str(1, "name")? {
        "-" => "",
        n => n,
    });
    b.extra = extra(&h, json!({"label": h.str(2, "label")?}));
    let building = g.add_vertex(LayerId::BUILDING, Attributes::building(b))?;

    for l in &levels {
        let idx = l.index(1, "level_index")?;
        let bbox = l.aabb(7, "bbox")?;
        let mut c = Common::at(Point3::from(l.vec3(4, "position")?)).with_bbox(bbox).named(format!("level {idx}"));
        c.extra = extra(l, json!({"label": l.str(3, "label")?}));
        let id = NodeId::new(LayerId::STORIES, idx);
        g.insert_vertex(id, Attributes::story(c, bbox.min.z, bbox.max.z))
            .map_err(|e| l.err("level_index", e.to_string()))?;
        g.add_parent(building, id, t0)?;
    }
    for l in &regions {
        let idx = l.index(1, "region_index")?;
        let level = l.int(2, "level_index")?;
        let code = l.str(5, "label")?;
        let bbox = l.aabb(9, "bbox")?;
        let label = region_label_name(code);
        let kind = match code {
            "h" => RoomKind::Corridor,
            "s" => RoomKind::Stairs,
            _ => RoomKind::Room,
        };
        let mut c = Common::at(Point3::from(l.vec3(6, "position")?)).with_bbox(bbox).named(label);
        c.class = label.to_owned();
        c.extra = extra(l, json!({"label": code, "height": l.float(15, "height")?}));
        let id = NodeId::new(LayerId::ROOMS, idx);
        g.insert_vertex(id, Attributes::room(c, kind)).map_err(|e| l.err("region_index", e.to_string()))?;
        let parent = if level < 0 {
            building
        } else {
            let s = NodeId::new(LayerId::STORIES, u32::try_from(level).map_err(|_| l.err("level_index", "too large"))?);
            if g.vertex(s).is_none() {
                return Err(l.err("level_index", format!("level {level} does not exist")));
            }
            s
        };
        g.add_parent(parent, id, t0)?;
    }
    for l in &portals {
        let (a, b) = (l.index(2, "region0_index")?, l.index(3, "region1_index")?);
        let (a, b) = (NodeId::new(LayerId::ROOMS, a), NodeId::new(LayerId::ROOMS, b));
        for r in [a, b] {
            if g.vertex(r).is_none() {
                return Err(l.err("region_index", format!("region {r} does not exist")));
            }
        }
        if a != b {
            g.add_relation(a, b, EdgeKind::Connected, None, t0).map_err(|e| l.err("record", e.to_string()))?;
        }
    }
    for l in &objects {
        let idx = l.index(1, "object_index")?;
        let region = l.int(2, "region_index")?;
        let cat = l.int(3, "category_index")?;
        let center = Point3::from(l.vec3(4, "position")?);
        let a0 = l.vec3(7, "axis0")?;
        let a1 = l.vec3(10, "axis1")?;
        let r = l.vec3(13, "radii")?;
        let a2 = a0.cross(&a1);
        // Half extent of the oriented box along each world axis.
        let half = a0.abs() * r.x.abs() + a1.abs() * r.y.abs() + a2.abs() * r.z.abs();
        let (name, cat40, mapping, cat40_index) = match categories.get(&cat) {
            Some(c) => c.clone(),
            None if cat < 0 => ("unknown".to_owned(), "unlabeled".to_owned(), -1, -1),
            None => return Err(l.err("category_index", format!("category {cat} does not exist"))),
        };
        let mut c = Common::at(center)
            .with_bbox(Aabb { min: center - half, max: center + half })
            .named(name.clone())
            .with_role(role_of_category(&cat40));
        c.class = name;
        c.extra = extra(
            l,
            json!({
                "category_index": cat,
                "category_mapping_index": mapping,
                "mpcat40_index": cat40_index,
                "mpcat40": cat40,
                "axis0": [a0.x, a0.y, a0.z],
                "axis1": [a1.x, a1.y, a1.z],
                "radii": [r.x, r.y, r.z],
            }),
        );
        let id = NodeId::new(LayerId::ENTITIES, idx);
        g.insert_vertex(id, Attributes::Entity { common: c, track: None })
            .map_err(|e| l.err("object_index", e.to_string()))?;
        if region >= 0 {
            let room =
                NodeId::new(LayerId::ROOMS, u32::try_from(region).map_err(|_| l.err("region_index", "too large"))?);
            if g.vertex(room).is_none() {
                return Err(l.err("region_index", format!("region {region} does not exist")));
            }
            g.add_parent(room, id, t0)?;
        }
    }
    Ok(g)
}

/// The mpcat40 category names, by index (Matterport3D's `mpcat40.tsv`).
const MPCAT40: [&str; 42] = [
    "void",
    "wall",
    "floor",
    "chair",
    "door",
    "table",
    "picture",
    "cabinet",
    "cushion",
    "window",
    "sofa",
    "bed",
    "curtain",
    "chest_of_drawers",
    "plant",
    "sink",
    "stairs",
    "ceiling",
    "toilet",
    "stool",
    "towel",
    "mirror",
    "tv_monitor",
    "shower",
    "column",
    "bathtub",
    "counter",
    "fireplace",
    "lighting",
    "beam",
    "railing",
    "shelving",
    "blinds",
    "gym_equipment",
    "seating",
    "board_panel",
    "furniture",
    "appliances",
    "clothes",
    "objects",
    "misc",
    "unlabeled",
];

/// The mpcat40 name for a vertex without one: its class where that is an mpcat40 name, else by
/// role (wall, floor, ceiling, door, window, stairs, plant; furniture; misc for the rest).
fn mpcat40_of(c: &Common) -> &'static str {
    let class = c.class.trim().replace(' ', "_").to_ascii_lowercase();
    if let Some(name) = MPCAT40.iter().find(|n| **n == class) {
        return name;
    }
    match c.role {
        Some(Role::Wall) => "wall",
        Some(Role::Floor | Role::Ground) => "floor",
        Some(Role::Ceiling) => "ceiling",
        Some(Role::Door) => "door",
        Some(Role::Window) => "window",
        Some(Role::Stairs) => "stairs",
        Some(Role::Vegetation) => "plant",
        Some(Role::Furniture) => "furniture",
        _ => "misc",
    }
}

/// A token for a `.house` record: no whitespace (written as `#`, as Matterport3D does), `-` when
/// empty.
fn token(s: &str) -> String {
    let t: String = s.trim().chars().map(|c| if c.is_whitespace() { '#' } else { c }).collect();
    if t.is_empty() { "-".to_owned() } else { t }
}

/// The `record` object the importer keeps under `extra["mp3d"]`.
fn record(c: &Common) -> Option<&serde_json::Map<String, serde_json::Value>> {
    c.extra.get("mp3d")?.get("record")?.as_object()
}

fn record_str<'a>(c: &'a Common, key: &str) -> Option<&'a str> {
    record(c)?.get(key)?.as_str()
}

fn record_i64(c: &Common, key: &str) -> Option<i64> {
    record(c)?.get(key)?.as_i64()
}

fn record_f64(c: &Common, key: &str) -> Option<f64> {
    record(c)?.get(key)?.as_f64().filter(|v| v.is_finite())
}

fn record_vec3(c: &Common, key: &str) -> Option<Vector3<f64>> {
    let a = record(c)?.get(key)?.as_array()?;
    let v: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).filter(|x| x.is_finite()).collect();
    match v.as_slice() {
        [x, y, z] => Some(Vector3::new(*x, *y, *z)),
        _ => None,
    }
}

/// The region label code of a room: the imported one, else the code whose name is the room's
/// class or name, else `h` for a corridor, `s` for stairs, `-` (unlabeled) otherwise.
fn region_code(c: &Common, kind: RoomKind) -> String {
    if let Some(code) = record_str(c, "label") {
        return token(code);
    }
    const CODES: &str = "abcdefghijklmnoprstuvwxyzBCDSTZ";
    for want in [&c.class, &c.name] {
        if let Some(code) = CODES.chars().map(String::from).find(|k| region_label_name(k) == want.as_str()) {
            return code;
        }
    }
    match kind {
        RoomKind::Corridor => "h".into(),
        RoomKind::Stairs => "s".into(),
        RoomKind::Room => "-".into(),
    }
}

fn fmt3(v: &Point3<f64>) -> String {
    format!("{} {} {}", v.x, v.y, v.z)
}

fn fmt_box(b: &Aabb) -> String {
    format!("{}  {}", fmt3(&b.min), fmt3(&b.max))
}

/// Writes a graph as a Matterport3D `.house` file (ASCII 1.1) with the `H`, `L`, `R`, `P`, `C`
/// and `O` records; the mesh records (`V`, `S`, `E`, images, panoramas) are not written and
/// their header counts are 0.
///
/// What goes where, and the defaults for what a chiro graph lacks:
/// - **H**: the first building vertex: its name (`-` when empty), the imported label (else `-`),
///   its box (else the union of all boxes and positions).
/// - **L**: each story in id order, numbered 0, 1, ...; its box in x and y, its
///   `floor_z_m`..`ceiling_z_m` in z (so they come back on import); the imported label, else `-`.
/// - **R**: each room-layer vertex in id order, numbered 0, 1, ...; level = its story's number, or
///   -1 without one; the label code imported, else the code of its class or name
///   ([`region_label_name`]), else `h` (corridor), `s` (stairs) or `-`; the height imported,
///   else its box's; its box, else a point box at its position.
/// - **P**: each `connected` relation between two rooms, labelled `door`, with the overlap of the
///   two rooms' boxes (their midpoint when they do not overlap).
/// - **O**: each entity in id order, then each construction in id order, numbered 0, 1, ...;
///   region = the room it is a child of (a construction's lowest-numbered room), else -1; the
///   imported oriented box (axes, radii), else the axis-aligned box: axes x and y, radii the
///   half extents (a point without a box). Constructions and persons therefore read back as
///   entities (with their role from the mpcat40 category); tracks, mesh blocks, confidence and
///   time stamps are not written.
/// - **C**: one per distinct category the objects use: the imported category (index, mapping
///   index and name, mpcat40 index and name) where there is one; otherwise a new index after the
///   largest imported one, the mapping name from the class (else the role), and the mpcat40
///   category whose name is the class, else the role's (wall, floor, ceiling, door, window,
///   stairs, plant, furniture; `misc` for the rest).
///
/// Numbers are written in Rust's shortest round-trip form, so that an imported file written
/// back reads in to the same values; a graph read from a `.house` writes back with its levels,
/// regions, objects, categories in use and portals unchanged.
pub fn to_string(g: &SceneGraph) -> String {
    use std::fmt::Write as _;
    let building = g.layer_vertices(LayerId::BUILDING).next();
    let stories: Vec<&crate::Vertex> = g.layer_vertices(LayerId::STORIES).collect();
    let rooms: Vec<&crate::Vertex> = g.layer_vertices(LayerId::ROOMS).collect();
    let objects: Vec<&crate::Vertex> =
        g.layer_vertices(LayerId::ENTITIES).chain(g.layer_vertices(LayerId::CONSTRUCTIONS)).collect();
    let story_index: BTreeMap<NodeId, usize> = stories.iter().enumerate().map(|(i, v)| (v.id(), i)).collect();
    let room_index: BTreeMap<NodeId, usize> = rooms.iter().enumerate().map(|(i, v)| (v.id(), i)).collect();
    let point_box = |p: Point3<f64>| Aabb { min: p, max: p };
    let box_of = |c: &Common| c.bbox.unwrap_or_else(|| point_box(c.position));

    // Categories: imported ones keep their index; others get new ones, one per (name, mpcat40).
    struct Category {
        mapping_index: i64,
        name: String,
        mpcat40_index: i64,
        mpcat40: String,
    }
    let mut categories: BTreeMap<i64, Category> = BTreeMap::new();
    let mut object_category: Vec<i64> = Vec::with_capacity(objects.len());
    for v in &objects {
        let c = v.attributes.common();
        if let Some(idx) = record_i64(c, "category_index") {
            if idx >= 0 && !categories.contains_key(&idx) {
                let mpcat40 = record_str(c, "mpcat40").map(str::to_owned).unwrap_or_else(|| mpcat40_of(c).to_owned());
                let mpcat40_index = record_i64(c, "mpcat40_index")
                    .or_else(|| MPCAT40.iter().position(|n| *n == mpcat40).and_then(|i| i64::try_from(i).ok()))
                    .unwrap_or(-1);
                categories.insert(
                    idx,
                    Category {
                        mapping_index: record_i64(c, "category_mapping_index").unwrap_or(-1),
                        name: c.class.clone(),
                        mpcat40_index,
                        mpcat40,
                    },
                );
            }
            object_category.push(idx);
        } else {
            object_category.push(i64::MIN);
        }
    }
    let mut next = categories.keys().next_back().map_or(0, |k| k + 1);
    let mut new_index: BTreeMap<(String, &'static str), i64> = BTreeMap::new();
    for (v, cat) in objects.iter().zip(object_category.iter_mut()) {
        if *cat != i64::MIN {
            continue;
        }
        let c = v.attributes.common();
        let mpcat40 = mpcat40_of(c);
        let name = if c.class.is_empty() { c.role.map_or("object", Role::as_str).to_owned() } else { c.class.clone() };
        let idx = *new_index.entry((name.clone(), mpcat40)).or_insert_with(|| {
            let i = next;
            next += 1;
            let mpcat40_index = MPCAT40.iter().position(|n| *n == mpcat40).and_then(|i| i64::try_from(i).ok());
            categories.insert(
                i,
                Category {
                    mapping_index: -1,
                    name: name.clone(),
                    mpcat40_index: mpcat40_index.unwrap_or(-1),
                    mpcat40: mpcat40.to_owned(),
                },
            );
            i
        });
        *cat = idx;
    }

    let portals: Vec<(usize, usize, Aabb)> = g
        .edges()
        .filter(|e| e.kind == EdgeKind::Connected)
        .filter_map(|e| {
            let (a, b) = (*room_index.get(&e.source)?, *room_index.get(&e.target)?);
            let (ba, bb) = (box_of(g.attributes(e.source)?.common()), box_of(g.attributes(e.target)?.common()));
            let (lo, hi) = (ba.min.sup(&bb.min), ba.max.inf(&bb.max));
            let bx = if (0..3).all(|i| lo[i] <= hi[i]) {
                Aabb { min: lo, max: hi }
            } else {
                point_box(nalgebra::center(&ba.center(), &bb.center()))
            };
            Some((a, b, bx))
        })
        .collect();

    let (name, label, bbox) = match building {
        Some(b) => {
            let c = b.attributes.common();
            (token(&c.name), token(record_str(c, "label").unwrap_or("-")), c.bbox)
        }
        None => ("-".to_owned(), "-".to_owned(), None),
    };
    let bbox = bbox.unwrap_or_else(|| {
        g.vertices()
            .map(|v| box_of(v.attributes.common()))
            .reduce(|a, b| a.union(&b))
            .unwrap_or_else(|| point_box(Point3::origin()))
    });
    let mut out = String::from("ASCII 1.1\n");
    // Writing to a String cannot fail.
    let _ = writeln!(
        out,
        "H  {name} {label}  0 0 0 0 0 {} {} {} {} {}  0 0 0 0 0  {}  0 0 0 0 0 ",
        objects.len(),
        categories.len(),
        rooms.len(),
        portals.len(),
        stories.len(),
        fmt_box(&bbox)
    );
    for (i, v) in stories.iter().enumerate() {
        let c = v.attributes.common();
        let mut b = box_of(c);
        if let Attributes::Story { floor_z_m, ceiling_z_m, .. } = v.attributes {
            b.min.z = floor_z_m.min(ceiling_z_m);
            b.max.z = floor_z_m.max(ceiling_z_m);
        }
        let n_rooms = v.children().iter().filter(|r| room_index.contains_key(r)).count();
        let label = token(record_str(c, "label").unwrap_or("-"));
        let _ = writeln!(out, "L  {i}  {n_rooms}  {label}  {}  {}  0 0 0 0 0 ", fmt3(&c.position), fmt_box(&b));
    }
    for (i, v) in rooms.iter().enumerate() {
        let c = v.attributes.common();
        let kind = match v.attributes {
            Attributes::Room { room_kind, .. } => room_kind,
            _ => RoomKind::Room,
        };
        let level =
            v.parents().iter().find_map(|p| story_index.get(p)).and_then(|l| i64::try_from(*l).ok()).unwrap_or(-1);
        let b = box_of(c);
        let height = record_f64(c, "height").unwrap_or(b.max.z - b.min.z);
        let _ = writeln!(
            out,
            "R  {i} {level}  0 0  {}  {}  {}  {height}  0 0 0 0 ",
            region_code(c, kind),
            fmt3(&c.position),
            fmt_box(&b)
        );
    }
    for (i, (a, b, bx)) in portals.iter().enumerate() {
        let _ = writeln!(out, "P  {i} {a} {b}  door  {}  0 0 0 0 ", fmt_box(bx));
    }
    for (i, c) in &categories {
        let _ = writeln!(
            out,
            "C  {i}  {} {}  {} {}  0 0 0 0 0 ",
            c.mapping_index,
            token(&c.name),
            c.mpcat40_index,
            token(&c.mpcat40)
        );
    }
    for (i, (v, cat)) in objects.iter().zip(&object_category).enumerate() {
        let c = v.attributes.common();
        let region =
            v.parents().iter().find_map(|p| room_index.get(p)).and_then(|r| i64::try_from(*r).ok()).unwrap_or(-1);
        let (a0, a1, r) = match (record_vec3(c, "axis0"), record_vec3(c, "axis1"), record_vec3(c, "radii")) {
            (Some(a0), Some(a1), Some(r)) => (a0, a1, r),
            _ => {
                let b = box_of(c);
                (Vector3::x(), Vector3::y(), (b.max - b.min) / 2.0)
            }
        };
        // The box's centre is the object's position in a .house file.
        let centre = if record(c).is_some() { c.position } else { box_of(c).center() };
        let _ = writeln!(
            out,
            "O  {i} {region} {cat}  {}  {} {} {}  {} {} {}  {} {} {}  0 0 0 0 0 0 0 0 ",
            fmt3(&centre),
            a0.x,
            a0.y,
            a0.z,
            a1.x,
            a1.y,
            a1.z,
            r.x,
            r.y,
            r.z
        );
    }
    out
}
