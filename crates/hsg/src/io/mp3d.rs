//! Matterport3D `.house` import (ASCII 1.1): building → levels (stories) → regions (rooms) →
//! objects (entities), with portals as `connected` relations between rooms.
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
    let mut categories: BTreeMap<i64, (String, String)> = BTreeMap::new();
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
                let name = l.str(3, "category_mapping_name")?.replace('#', " ");
                let cat40 = l.str(5, "mpcat40_name")?.replace('#', " ");
                if categories.insert(idx, (name, cat40)).is_some() {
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
    let mut b = Common::at(building_box.center()).with_bbox(building_box).named(h.str(1, "name")?.replace('-', ""));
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
        let (name, cat40) = match categories.get(&cat) {
            Some(c) => c.clone(),
            None if cat < 0 => ("unknown".to_owned(), "unlabeled".to_owned()),
            None => return Err(l.err("category_index", format!("category {cat} does not exist"))),
        };
        let mut c = Common::at(center)
            .with_bbox(Aabb { min: center - half, max: center + half })
            .named(name.clone())
            .with_role(role_of_category(&cat40));
        c.class = name;
        c.extra = extra(l, json!({"category_index": cat, "mpcat40": cat40}));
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
