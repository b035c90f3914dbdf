//! The procedural world: a building of stories (floor and ceiling slabs), rooms off a corridor,
//! a stair hall, walls with doors and windows, furniture in rooms, persons and a pet walking
//! along paths, and an outdoor apron with pavement, grass and trees. Deterministic from the
//! scenario and the seed (ChaCha8).
//!
//! The world frame is ENU (x east, y north, z up), metres. The building's footprint is
//! `[0, length] × [0, depth]`; story `k` has its floor at `z = k · story_height`.
//!
//! Geometry is a list of axis-aligned boxes ([`SceneBox`]), each with a class per face (a slab
//! is floor on top and ceiling below) and an instance id; moving agents ([`Agent`]) are boxes
//! in their own frame. [`SceneTruth`] is the plain serde description (stories, rooms,
//! constructions, entities with their rooms) written as JSON.

use std::io::Write;

use chiro_types::{LabelEntry, LabelMap, Role};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::Scenario;

/// The simulator's semantic classes; the discriminant is the label id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
#[allow(missing_docs)] // The names say it.
pub enum Class {
    Sky = 0,
    Pavement,
    Grass,
    Tree,
    Wall,
    Floor,
    Ceiling,
    Stairs,
    Door,
    Window,
    Roof,
    Table,
    Chair,
    Sofa,
    Bed,
    Shelf,
    Cabinet,
    Plant,
    Person,
    Pet,
}

impl Class {
    /// Every class in id order.
    pub const ALL: [Class; 20] = [
        Class::Sky,
        Class::Pavement,
        Class::Grass,
        Class::Tree,
        Class::Wall,
        Class::Floor,
        Class::Ceiling,
        Class::Stairs,
        Class::Door,
        Class::Window,
        Class::Roof,
        Class::Table,
        Class::Chair,
        Class::Sofa,
        Class::Bed,
        Class::Shelf,
        Class::Cabinet,
        Class::Plant,
        Class::Person,
        Class::Pet,
    ];

    /// The label id.
    pub fn id(self) -> u8 {
        self as u8
    }

    /// From a label id.
    pub fn from_id(id: u8) -> Option<Class> {
        Class::ALL.get(usize::from(id)).copied()
    }

    /// The class name in the label map.
    pub fn name(self) -> &'static str {
        match self {
            Class::Sky => "sky",
            Class::Pavement => "pavement",
            Class::Grass => "grass",
            Class::Tree => "tree",
            Class::Wall => "wall",
            Class::Floor => "floor",
            Class::Ceiling => "ceiling",
            Class::Stairs => "stairs",
            Class::Door => "door",
            Class::Window => "window",
            Class::Roof => "roof",
            Class::Table => "table",
            Class::Chair => "chair",
            Class::Sofa => "sofa",
            Class::Bed => "bed",
            Class::Shelf => "shelf",
            Class::Cabinet => "cabinet",
            Class::Plant => "plant",
            Class::Person => "person",
            Class::Pet => "pet",
        }
    }

    /// Display color (also the base albedo of the class's texture).
    pub fn color(self) -> [u8; 3] {
        match self {
            Class::Sky => [135, 180, 235],
            Class::Pavement => [150, 148, 140],
            Class::Grass => [80, 140, 60],
            Class::Tree => [40, 110, 45],
            Class::Wall => [215, 205, 185],
            Class::Floor => [170, 140, 110],
            Class::Ceiling => [235, 235, 230],
            Class::Stairs => [150, 100, 60],
            Class::Door => [120, 75, 40],
            Class::Window => [120, 170, 210],
            Class::Roof => [90, 85, 85],
            Class::Table => [160, 110, 60],
            Class::Chair => [60, 90, 150],
            Class::Sofa => [160, 50, 50],
            Class::Bed => [200, 190, 230],
            Class::Shelf => [130, 90, 50],
            Class::Cabinet => [200, 200, 205],
            Class::Plant => [30, 150, 40],
            Class::Person => [230, 160, 40],
            Class::Pet => [140, 90, 50],
        }
    }

    /// What the class is to the map and the scene graph.
    pub fn role(self) -> Role {
        match self {
            Class::Sky => Role::Sky,
            Class::Pavement => Role::Ground,
            Class::Grass | Class::Tree | Class::Plant => Role::Vegetation,
            Class::Wall => Role::Wall,
            Class::Floor => Role::Floor,
            Class::Ceiling => Role::Ceiling,
            Class::Stairs => Role::Stairs,
            Class::Door => Role::Door,
            Class::Window => Role::Window,
            Class::Roof => Role::Other,
            Class::Table | Class::Chair | Class::Sofa | Class::Bed | Class::Shelf | Class::Cabinet => Role::Furniture,
            Class::Person => Role::Person,
            Class::Pet => Role::Animal,
        }
    }
}

/// The simulator's label map: one class per [`Class`], ids in order, no ignore id.
pub fn label_map() -> LabelMap {
    LabelMap {
        classes: Class::ALL
            .iter()
            .map(|c| LabelEntry { id: c.id(), name: c.name().to_owned(), color: c.color(), role: c.role() })
            .collect(),
        ignore_id: None,
    }
}

/// Face order of a [`SceneBox`]: −x, +x, −y, +y, −z, +z.
pub const FACE_NORMALS: [[f64; 3]; 6] =
    [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]];

/// An axis-aligned box of static geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneBox {
    /// Lower corner, m.
    pub min: Vector3<f64>,
    /// Upper corner, m.
    pub max: Vector3<f64>,
    /// Class of each face, in [`FACE_NORMALS`] order.
    pub faces: [Class; 6],
    /// Instance id (1-based; 0 is "no instance", the sky).
    pub instance: u32,
}

/// A person or pet walking back and forth along a path at constant speed.
#[derive(Debug, Clone, PartialEq)]
pub struct Agent {
    /// Instance id.
    pub instance: u32,
    /// [`Class::Person`] or [`Class::Pet`].
    pub class: Class,
    /// The path's vertices (feet on the floor), m.
    pub path: Vec<Vector3<f64>>,
    /// Walking speed, m/s.
    pub speed_mps: f64,
    /// Body parts as (min, max) boxes in the agent frame (x forward, z up, origin at the feet).
    pub parts: Vec<(Vector3<f64>, Vector3<f64>)>,
}

impl Agent {
    fn length(&self) -> f64 {
        self.path.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
    }

    /// Position of the feet and heading (rad, from +x towards +y) at time `t_s` since the start.
    pub fn pose_at(&self, t_s: f64) -> (Vector3<f64>, f64) {
        let total = self.length();
        let Some(first) = self.path.first() else { return (Vector3::zeros(), 0.0) };
        if total <= 0.0 || !t_s.is_finite() {
            return (*first, 0.0);
        }
        let s = (self.speed_mps * t_s).rem_euclid(2.0 * total);
        let (mut s, backwards) = if s > total { (2.0 * total - s, true) } else { (s, false) };
        for w in self.path.windows(2) {
            let d = w[1] - w[0];
            let len = d.norm();
            if s <= len && len > 0.0 {
                let heading = if backwards { (-d.y).atan2(-d.x) } else { d.y.atan2(d.x) };
                return (w[0] + d * (s / len), heading);
            }
            s -= len;
        }
        let last = self.path.last().copied().unwrap_or(*first);
        (last, 0.0)
    }
}

/// A light per room: position and intensity (indoor lighting variation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RoomLight {
    /// Position, m.
    pub position: [f64; 3],
    /// Relative intensity (1 = nominal).
    pub intensity: f64,
    /// RGB tint (warm or cool white).
    pub tint: [f64; 3],
}

/// A story of the building.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoryTruth {
    /// 0 = ground floor.
    pub index: u32,
    /// Height of the walking surface, m.
    pub floor_z_m: f64,
    /// Height of the ceiling surface, m.
    pub ceiling_z_m: f64,
    /// Rooms on this story (ids).
    pub rooms: Vec<u32>,
}

/// A room (an axis-aligned free space bounded by walls, floor and ceiling).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoomTruth {
    /// Room id (unique in the building).
    pub id: u32,
    /// A readable name, e.g. `office 1.2`.
    pub name: String,
    /// Kind: `office`, `meeting`, `corridor`, `stairwell`, `living`, `bedroom`, `kitchen`.
    pub kind: String,
    /// Story index.
    pub story: u32,
    /// Free-space lower corner, m.
    pub min: [f64; 3],
    /// Free-space upper corner, m.
    pub max: [f64; 3],
    /// Rooms reachable through a door or an opening (ids, sorted).
    pub adjacent: Vec<u32>,
    /// The room's light.
    pub light: RoomLight,
}

/// A construction element or an object, as the scene graph sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ElementTruth {
    /// Instance id (the value in instance images and the mesh).
    pub instance: u32,
    /// Class name.
    pub class: Class,
    /// Label id.
    pub label: u8,
    /// Role.
    pub role: Role,
    /// Story, when inside the building.
    pub story: Option<u32>,
    /// The room it stands in (objects) or bounds (a door connects two: see `connects`).
    pub room: Option<u32>,
    /// For doors: the two rooms it connects (`None` = outside).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub connects: Vec<Option<u32>>,
    /// Bounding box lower corner, m.
    pub min: [f64; 3],
    /// Bounding box upper corner, m.
    pub max: [f64; 3],
}

/// A moving agent's truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentTruth {
    /// Instance id.
    pub instance: u32,
    /// Class.
    pub class: Class,
    /// Label id.
    pub label: u8,
    /// Role.
    pub role: Role,
    /// Story.
    pub story: u32,
    /// Room it walks in.
    pub room: Option<u32>,
    /// Path vertices, m (walked back and forth).
    pub path: Vec<[f64; 3]>,
    /// Speed, m/s.
    pub speed_mps: f64,
}

/// The ground-truth scene description (the JSON export).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneTruth {
    /// Scenario name.
    pub scenario: String,
    /// Seed.
    pub seed: u64,
    /// Geodetic anchor of the world ENU frame: latitude, longitude (deg), ellipsoidal height (m).
    pub origin_lat_lon_deg_height_m: [f64; 3],
    /// Building footprint, lower corner (x, y), m.
    pub footprint_min: [f64; 2],
    /// Building footprint, upper corner (x, y), m.
    pub footprint_max: [f64; 2],
    /// Story height (floor to floor), m.
    pub story_height_m: f64,
    /// Stories.
    pub stories: Vec<StoryTruth>,
    /// Rooms.
    pub rooms: Vec<RoomTruth>,
    /// Walls, slabs, stairs, doors, windows, roof.
    pub constructions: Vec<ElementTruth>,
    /// Furniture and outdoor objects (trees).
    pub entities: Vec<ElementTruth>,
    /// Persons and pets.
    pub agents: Vec<AgentTruth>,
}

/// A waypoint of the flight plan; `pinned` waypoints (doors, stairs) are kept exactly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Position, m.
    pub position: Vector3<f64>,
    /// Kept exactly by the smoother.
    pub pinned: bool,
}

/// The generated world.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The serde description.
    pub truth: SceneTruth,
    /// Static geometry.
    pub boxes: Vec<SceneBox>,
    /// Moving agents.
    pub agents: Vec<Agent>,
    /// The flight plan through the scene.
    pub flight_plan: Vec<Waypoint>,
    /// Unit vector towards the sun (world frame).
    pub sun_direction: Vector3<f64>,
}

/// Story height (floor to floor), m.
pub const STORY_HEIGHT_M: f64 = 3.0;
/// Slab thickness, m.
pub const SLAB_M: f64 = 0.2;
/// Exterior wall thickness, m.
pub const EXTERIOR_WALL_M: f64 = 0.2;
/// Interior wall thickness, m.
pub const INTERIOR_WALL_M: f64 = 0.12;
/// Door opening width and height, m.
pub const DOOR_W_M: f64 = 1.0;
/// Door opening height, m.
pub const DOOR_H_M: f64 = 2.1;
/// Flight height above the floor, m.
pub const FLIGHT_HEIGHT_M: f64 = 1.35;
/// Stair rise per step and tread, m; steps per story.
const STEP_RISE_M: f64 = 0.2;
const STEP_TREAD_M: f64 = 0.3;
const STEPS: usize = 15;

#[derive(Debug, Clone, Copy)]
enum Opening {
    Door { lo: f64, hi: f64, leaf_side: f64 },
    Window { lo: f64, hi: f64 },
}

struct Builder {
    rng: ChaCha8Rng,
    boxes: Vec<SceneBox>,
    next_instance: u32,
    constructions: Vec<ElementTruth>,
    entities: Vec<ElementTruth>,
}

fn arr(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

fn v3(x: f64, y: f64, z: f64) -> Vector3<f64> {
    Vector3::new(x, y, z)
}

impl Builder {
    fn instance(&mut self) -> u32 {
        self.next_instance += 1;
        self.next_instance
    }

    fn push(&mut self, min: Vector3<f64>, max: Vector3<f64>, faces: [Class; 6], instance: u32) {
        if (0..3).all(|i| max[i] > min[i]) {
            self.boxes.push(SceneBox { min, max, faces, instance });
        }
    }

    fn element(
        &mut self,
        instance: u32,
        class: Class,
        story: Option<u32>,
        room: Option<u32>,
        connects: Vec<Option<u32>>,
    ) {
        let (mut min, mut max) = (Vector3::repeat(f64::INFINITY), Vector3::repeat(f64::NEG_INFINITY));
        for b in self.boxes.iter().filter(|b| b.instance == instance) {
            min = min.inf(&b.min);
            max = max.sup(&b.max);
        }
        let e = ElementTruth {
            instance,
            class,
            label: class.id(),
            role: class.role(),
            story,
            room,
            connects,
            min: arr(&min),
            max: arr(&max),
        };
        if class.role().is_structure() || class == Class::Roof {
            self.constructions.push(e);
        } else {
            self.entities.push(e);
        }
    }

    /// A wall along `axis` (0: runs along x at fixed y-span `fixed`; 1: runs along y at fixed
    /// x-span) from `run.0` to `run.1`, between heights `z`, with openings.
    #[allow(clippy::too_many_arguments)]
    fn wall(
        &mut self,
        axis: usize,
        fixed: (f64, f64),
        run: (f64, f64),
        z: (f64, f64),
        openings: &[Opening],
        story: u32,
        room: Option<u32>,
        door_rooms: (Option<u32>, Option<u32>),
    ) {
        let wall_id = self.instance();
        let mk = |a0: f64, a1: f64, z0: f64, z1: f64| -> (Vector3<f64>, Vector3<f64>) {
            if axis == 0 {
                (v3(a0, fixed.0, z0), v3(a1, fixed.1, z1))
            } else {
                (v3(fixed.0, a0, z0), v3(fixed.1, a1, z1))
            }
        };
        let mut sorted: Vec<Opening> = openings.to_vec();
        let lo_of = |o: &Opening| match o {
            Opening::Door { lo, .. } | Opening::Window { lo, .. } => *lo,
        };
        sorted.sort_by(|a, b| lo_of(a).total_cmp(&lo_of(b)));
        let mut cursor = run.0;
        let mut fillers = Vec::new();
        for o in &sorted {
            let (lo, hi, bottom, top) = match *o {
                Opening::Door { lo, hi, .. } => (lo, hi, z.0, z.0 + DOOR_H_M),
                Opening::Window { lo, hi } => (lo, hi, z.0 + 0.9, z.0 + 2.1),
            };
            let (a, b) = mk(cursor, lo, z.0, z.1);
            self.push(a, b, [Class::Wall; 6], wall_id);
            let (a, b) = mk(lo, hi, top, z.1);
            self.push(a, b, [Class::Wall; 6], wall_id);
            let (a, b) = mk(lo, hi, z.0, bottom);
            self.push(a, b, [Class::Wall; 6], wall_id);
            fillers.push((*o, lo, hi, bottom, top));
            cursor = hi;
        }
        let (a, b) = mk(cursor, run.1, z.0, z.1);
        self.push(a, b, [Class::Wall; 6], wall_id);
        self.element(wall_id, Class::Wall, Some(story), room, Vec::new());
        let mid = 0.5 * (fixed.0 + fixed.1);
        for (o, lo, hi, bottom, top) in fillers {
            let id = self.instance();
            match o {
                Opening::Window { .. } => {
                    let (a, b) = if axis == 0 {
                        (v3(lo, mid - 0.015, bottom), v3(hi, mid + 0.015, top))
                    } else {
                        (v3(mid - 0.015, lo, bottom), v3(mid + 0.015, hi, top))
                    };
                    self.push(a, b, [Class::Window; 6], id);
                    self.element(id, Class::Window, Some(story), room, Vec::new());
                }
                Opening::Door { leaf_side, .. } => {
                    // The leaf stands open at 90°, hinged at the opening's low edge, on the
                    // `leaf_side` (±1) of the wall.
                    let face = if leaf_side > 0.0 { fixed.1 } else { fixed.0 };
                    let reach = face + leaf_side * (hi - lo - 0.05);
                    let (f0, f1) = (face.min(reach), face.max(reach));
                    let (a, b) = if axis == 0 {
                        (v3(lo, f0, z.0), v3(lo + 0.04, f1, top))
                    } else {
                        (v3(f0, lo, z.0), v3(f1, lo + 0.04, top))
                    };
                    self.push(a, b, [Class::Door; 6], id);
                    self.element(id, Class::Door, Some(story), None, vec![door_rooms.0, door_rooms.1]);
                }
            }
        }
    }

    /// A slab over `rect` minus `hole`, from `z0` to `z1`, split into a lower (ceiling) and an
    /// upper (floor or roof) half with their own instances.
    #[allow(clippy::too_many_arguments)]
    fn slab(
        &mut self,
        rect: (f64, f64, f64, f64),
        hole: Option<(f64, f64, f64, f64)>,
        z0: f64,
        z1: f64,
        top: Class,
        story_below: Option<u32>,
        story_above: Option<u32>,
    ) {
        let (x0, x1, y0, y1) = rect;
        let pieces = match hole {
            None => vec![rect],
            Some((hx0, hx1, hy0, hy1)) => {
                vec![(x0, hx0, y0, y1), (hx1, x1, y0, y1), (hx0, hx1, y0, hy0), (hx0, hx1, hy1, y1)]
            }
        };
        let zm = 0.5 * (z0 + z1);
        if let Some(below) = story_below {
            let id = self.instance();
            for &(a0, a1, b0, b1) in &pieces {
                let mut faces = [Class::Wall; 6];
                faces[4] = Class::Ceiling;
                faces[5] = Class::Ceiling;
                self.push(v3(a0, b0, z0), v3(a1, b1, zm), faces, id);
            }
            self.element(id, Class::Ceiling, Some(below), None, Vec::new());
        }
        let id = self.instance();
        for &(a0, a1, b0, b1) in &pieces {
            let mut faces = [Class::Wall; 6];
            faces[4] = top;
            faces[5] = top;
            let lower = if story_below.is_some() { zm } else { z0 };
            self.push(v3(a0, b0, lower), v3(a1, b1, z1), faces, id);
        }
        self.element(id, top, story_above.or(story_below), None, Vec::new());
    }
}

/// Furniture kinds and their footprint (w, d, h) ranges.
fn furniture_dims(class: Class, rng: &mut ChaCha8Rng) -> (f64, f64, f64) {
    match class {
        Class::Table => (rng.random_range(1.0..1.6), rng.random_range(0.6..0.9), 0.75),
        Class::Chair => (0.45, 0.45, 0.9),
        Class::Sofa => (rng.random_range(1.6..2.2), 0.85, 0.85),
        Class::Bed => (1.4, 2.0, 0.55),
        Class::Shelf => (rng.random_range(0.8..1.2), 0.35, rng.random_range(1.6..2.0)),
        Class::Cabinet => (rng.random_range(0.6..1.0), 0.5, rng.random_range(0.8..1.1)),
        Class::Plant => (0.4, 0.4, rng.random_range(0.9..1.3)),
        _ => (0.5, 0.5, 0.5),
    }
}

/// Parts of a piece of furniture in its own frame, footprint `[0, w] × [0, d]`.
fn furniture_parts(class: Class, w: f64, d: f64, h: f64) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    let leg = 0.05;
    let legs = |top: f64| {
        vec![
            (v3(0.0, 0.0, 0.0), v3(leg, leg, top)),
            (v3(w - leg, 0.0, 0.0), v3(w, leg, top)),
            (v3(0.0, d - leg, 0.0), v3(leg, d, top)),
            (v3(w - leg, d - leg, 0.0), v3(w, d, top)),
        ]
    };
    match class {
        Class::Table => {
            let mut p = legs(h - 0.04);
            p.push((v3(0.0, 0.0, h - 0.04), v3(w, d, h)));
            p
        }
        Class::Chair => {
            let mut p = legs(0.42);
            p.push((v3(0.0, 0.0, 0.42), v3(w, d, 0.46)));
            p.push((v3(0.0, d - 0.05, 0.46), v3(w, d, h)));
            p
        }
        Class::Sofa => vec![
            (v3(0.0, 0.0, 0.0), v3(w, d, 0.42)),
            (v3(0.0, d - 0.22, 0.42), v3(w, d, h)),
            (v3(0.0, 0.0, 0.42), v3(0.18, d - 0.22, 0.62)),
            (v3(w - 0.18, 0.0, 0.42), v3(w, d - 0.22, 0.62)),
        ],
        Class::Bed => vec![(v3(0.0, 0.0, 0.0), v3(w, d, h)), (v3(0.0, d - 0.08, h), v3(w, d, 1.05))],
        Class::Plant => vec![(v3(0.08, 0.08, 0.0), v3(w - 0.08, d - 0.08, 0.35)), (v3(0.0, 0.0, 0.35), v3(w, d, h))],
        _ => vec![(v3(0.0, 0.0, 0.0), v3(w, d, h))],
    }
}

/// A room's free space and which of its walls holds doors (for placement rules).
#[derive(Debug, Clone)]
struct RoomPlan {
    id: u32,
    story: u32,
    min: Vector3<f64>,
    max: Vector3<f64>,
    kind: &'static str,
    /// Door centres on the room's boundary (x, y).
    doors: Vec<(f64, f64)>,
}

fn rect_segment_distance(r: (f64, f64, f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    // Sample the segment: rooms are a few metres, 5 cm steps are plenty.
    let n = 100;
    (0..=n)
        .map(|i| {
            let t = f64::from(i) / f64::from(n);
            let p = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            let dx = (r.0 - p.0).max(p.0 - r.1).max(0.0);
            let dy = (r.2 - p.1).max(p.1 - r.3).max(0.0);
            (dx * dx + dy * dy).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

impl Scene {
    /// Generates the world of `scenario` from `seed`.
    pub fn generate(scenario: Scenario, seed: u64, origin_lat_lon_deg_height_m: [f64; 3]) -> Scene {
        let mut b = Builder {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5CE9_E000),
            boxes: Vec::new(),
            next_instance: 0,
            constructions: Vec::new(),
            entities: Vec::new(),
        };
        let stories: u32 = if scenario == Scenario::Apartment { 1 } else { 2 };
        let has_stairs = stories > 1;
        let length = (b.rng.random_range(20.0..26.0f64) * 10.0).round() / 10.0;
        let depth = (b.rng.random_range(12.0..14.0f64) * 10.0).round() / 10.0;
        let (yc0, yc1) = (depth / 2.0 - 1.0, depth / 2.0 + 1.0);
        let yc = depth / 2.0;
        let hall_x0 = length - 4.6;
        let ew = EXTERIOR_WALL_M;
        let iw = INTERIOR_WALL_M;
        // Stairs: x span, rising towards −y from the corridor's south edge.
        let (sx0, sx1) = (length - 3.2, length - 1.4);
        let stairs_y_bottom = yc0 - 0.1;
        let stairs_y_top = stairs_y_bottom - STEP_TREAD_M * STEPS as f64;
        let hole = (sx0 - 0.2, sx1 + 0.2, stairs_y_top - 0.2, stairs_y_bottom + 0.3);

        let mut rooms: Vec<RoomPlan> = Vec::new();
        let mut room_truth: Vec<RoomTruth> = Vec::new();
        let mut story_truth = Vec::new();
        let mut next_room = 0u32;
        // Per story: corridor, hall, south rooms, north rooms.
        let mut story_rooms: Vec<(u32, u32, Vec<u32>, Vec<u32>)> = Vec::new();
        for k in 0..stories {
            let z0 = f64::from(k) * STORY_HEIGHT_M;
            let z1 = z0 + STORY_HEIGHT_M - SLAB_M;
            let splits = |rng: &mut ChaCha8Rng| {
                let n = rng.random_range(2..=3);
                let mut xs = vec![ew];
                for i in 1..n {
                    let nominal = ew + (hall_x0 - ew) * f64::from(i) / f64::from(n);
                    xs.push(nominal + rng.random_range(-0.8..0.8));
                }
                xs.push(hall_x0);
                xs
            };
            let south = splits(&mut b.rng);
            let north = splits(&mut b.rng);
            let mut add_room = |rooms: &mut Vec<RoomPlan>, kind: &'static str, min: Vector3<f64>, max: Vector3<f64>| {
                let id = next_room;
                next_room += 1;
                rooms.push(RoomPlan { id, story: k, min, max, kind, doors: Vec::new() });
                id
            };
            let corridor =
                add_room(&mut rooms, "corridor", v3(ew, yc0 + iw / 2.0, z0), v3(hall_x0, yc1 - iw / 2.0, z1));
            let hall_kind = if has_stairs { "stairwell" } else { "living" };
            let hall = add_room(&mut rooms, hall_kind, v3(hall_x0 + iw / 2.0, ew, z0), v3(length - ew, depth - ew, z1));
            let kinds: &[&'static str] = match scenario {
                Scenario::Apartment => &["bedroom", "kitchen", "living", "bedroom", "office", "bedroom"],
                _ => &["office", "meeting", "office", "office", "meeting", "office"],
            };
            let mut s_ids = Vec::new();
            for (i, w) in south.windows(2).enumerate() {
                let kind = kinds.get(i).copied().unwrap_or("office");
                let lo = if i == 0 { w[0] } else { w[0] + iw / 2.0 };
                s_ids.push(add_room(&mut rooms, kind, v3(lo, ew, z0), v3(w[1] - iw / 2.0, yc0 - iw / 2.0, z1)));
            }
            let mut n_ids = Vec::new();
            for (i, w) in north.windows(2).enumerate() {
                let kind = kinds.get(i + 3).copied().unwrap_or("office");
                let lo = if i == 0 { w[0] } else { w[0] + iw / 2.0 };
                n_ids.push(add_room(&mut rooms, kind, v3(lo, yc1 + iw / 2.0, z0), v3(w[1] - iw / 2.0, depth - ew, z1)));
            }
            story_rooms.push((corridor, hall, s_ids, n_ids));
            story_truth.push(StoryTruth {
                index: k,
                floor_z_m: z0,
                ceiling_z_m: z1,
                rooms: (next_room - rooms.iter().filter(|r| r.story == k).count() as u32..next_room).collect(),
            });
            let _ = (south, north);
        }

        // Slabs: ground floor, intermediate floors (with the stair hole), roof.
        for k in 0..=stories {
            let z = f64::from(k) * STORY_HEIGHT_M;
            let below = k.checked_sub(1);
            let above = (k < stories).then_some(k);
            let top = if k == stories { Class::Roof } else { Class::Floor };
            let h = (has_stairs && k >= 1 && k < stories).then_some(hole);
            b.slab((0.0, length, 0.0, depth), h, z - SLAB_M, z, top, below, above);
        }

        // Walls per story.
        let mut adjacency: Vec<(u32, u32)> = Vec::new();
        for k in 0..stories {
            let z0 = f64::from(k) * STORY_HEIGHT_M;
            let z = (z0, z0 + STORY_HEIGHT_M - SLAB_M);
            let (corridor, hall, s_ids, n_ids) = story_rooms[k as usize].clone();
            adjacency.push((corridor, hall));
            // Exterior walls with windows (one per room and side) and the main door.
            let mut south_open = Vec::new();
            let mut north_open = Vec::new();
            for &id in s_ids.iter().chain(std::iter::once(&hall)) {
                let r = &rooms[id as usize];
                let c = 0.5 * (r.min.x + r.max.x) + b.rng.random_range(-0.5..0.5);
                south_open.push(Opening::Window { lo: c - 0.6, hi: c + 0.6 });
            }
            for &id in n_ids.iter().chain(std::iter::once(&hall)) {
                let r = &rooms[id as usize];
                let c = 0.5 * (r.min.x + r.max.x) + b.rng.random_range(-0.5..0.5);
                north_open.push(Opening::Window { lo: c - 0.6, hi: c + 0.6 });
            }
            b.wall(0, (0.0, ew), (0.0, length), z, &south_open, k, None, (None, None));
            b.wall(0, (depth - ew, depth), (0.0, length), z, &north_open, k, None, (None, None));
            let west_open: Vec<Opening> = if k == 0 {
                vec![Opening::Door { lo: yc - 0.7, hi: yc + 0.7, leaf_side: 1.0 }]
            } else {
                vec![Opening::Window { lo: yc - 0.6, hi: yc + 0.6 }]
            };
            b.wall(1, (0.0, ew), (ew, depth - ew), z, &west_open, k, Some(corridor), (None, Some(corridor)));
            if k == 0 {
                rooms[corridor as usize].doors.push((0.0, yc));
            }
            let east_open = [Opening::Window { lo: depth * 0.7 - 0.6, hi: depth * 0.7 + 0.6 }];
            b.wall(1, (length - ew, length), (ew, depth - ew), z, &east_open, k, Some(hall), (None, None));
            // Corridor walls with one door per room; partitions between rooms.
            for (side, ids, wall_y, into) in [(0, &s_ids, yc0, -1.0), (1, &n_ids, yc1, 1.0)] {
                let mut doors = Vec::new();
                for &id in ids.iter() {
                    let r = &rooms[id as usize];
                    let c = b.rng.random_range(r.min.x + 0.8..r.max.x - 0.8);
                    doors.push(Opening::Door { lo: c - DOOR_W_M / 2.0, hi: c + DOOR_W_M / 2.0, leaf_side: into });
                    rooms[id as usize].doors.push((c, wall_y));
                    rooms[corridor as usize].doors.push((c, wall_y));
                    adjacency.push((corridor, id));
                }
                let _ = side;
                b.wall(
                    0,
                    (wall_y - iw / 2.0, wall_y + iw / 2.0),
                    (ew, hall_x0),
                    z,
                    &doors,
                    k,
                    Some(corridor),
                    (Some(corridor), None),
                );
                // Fix the doors' `connects` (the wall call does not know which room each door is for).
                let n = ids.len();
                let start = b.constructions.len() - n;
                for (e, &id) in b.constructions[start..].iter_mut().zip(ids.iter()) {
                    e.connects = vec![Some(corridor), Some(id)];
                    e.room = Some(id);
                }
                let (y0, y1) = if into < 0.0 { (ew, wall_y - iw / 2.0) } else { (wall_y + iw / 2.0, depth - ew) };
                for w in ids.windows(2) {
                    let x = rooms[w[0] as usize].max.x + iw / 2.0;
                    b.wall(1, (x - iw / 2.0, x + iw / 2.0), (y0, y1), z, &[], k, Some(w[0]), (None, None));
                }
                // The hall's partition towards the last room.
                b.wall(1, (hall_x0 - iw / 2.0, hall_x0 + iw / 2.0), (y0, y1), z, &[], k, Some(hall), (None, None));
            }
        }
        // Stairs from story 0 to 1.
        if has_stairs {
            let id = b.instance();
            for i in 0..STEPS {
                let y_hi = stairs_y_bottom - STEP_TREAD_M * i as f64;
                b.push(
                    v3(sx0, y_hi - STEP_TREAD_M, 0.0),
                    v3(sx1, y_hi, STEP_RISE_M * (i + 1) as f64),
                    [Class::Stairs; 6],
                    id,
                );
            }
            let hall = story_rooms[0].1;
            b.element(id, Class::Stairs, Some(0), Some(hall), Vec::new());
            adjacency.push((story_rooms[0].1, story_rooms.get(1).map_or(hall, |s| s.1)));
        }

        // Furniture.
        for r in rooms.clone() {
            let classes: Vec<Class> = match r.kind {
                "office" => vec![Class::Table, Class::Chair, Class::Chair, Class::Shelf, Class::Cabinet, Class::Plant],
                "meeting" => vec![Class::Table, Class::Chair, Class::Chair, Class::Chair, Class::Chair, Class::Plant],
                "living" => vec![Class::Sofa, Class::Table, Class::Chair, Class::Shelf, Class::Plant],
                "bedroom" => vec![Class::Bed, Class::Cabinet, Class::Shelf, Class::Plant],
                "kitchen" => vec![Class::Table, Class::Chair, Class::Chair, Class::Cabinet, Class::Cabinet],
                "corridor" => vec![Class::Plant, Class::Cabinet],
                "stairwell" => vec![Class::Plant],
                _ => Vec::new(),
            };
            let mut placed: Vec<(f64, f64, f64, f64)> = Vec::new();
            let centre = (0.5 * (r.min.x + r.max.x), 0.5 * (r.min.y + r.max.y));
            for class in classes {
                let (w, d, h) = furniture_dims(class, &mut b.rng);
                let tall = h > 1.0;
                for _ in 0..40 {
                    let rotated = b.rng.random_bool(0.5);
                    let (fw, fd) = if rotated { (d, w) } else { (w, d) };
                    let margin = 0.05;
                    let (lx, hx) = (r.min.x + margin, r.max.x - margin - fw);
                    let (ly, hy) = (r.min.y + margin, r.max.y - margin - fd);
                    if lx >= hx || ly >= hy {
                        break;
                    }
                    let x = b.rng.random_range(lx..hx);
                    let y = b.rng.random_range(ly..hy);
                    let rect = (x, x + fw, y, y + fd);
                    let overlaps = placed
                        .iter()
                        .any(|p| rect.0 < p.1 + 0.3 && p.0 < rect.1 + 0.3 && rect.2 < p.3 + 0.3 && p.2 < rect.3 + 0.3);
                    let near_door = r.doors.iter().any(|&dc| rect_segment_distance(rect, dc, dc) < 1.3);
                    // Tall things stay off the flight lines (door → centre) and out of the corridor's middle.
                    let in_flight = r
                        .doors
                        .iter()
                        .any(|&dc| rect_segment_distance(rect, dc, centre) < if tall { 0.9 } else { 0.3 });
                    let blocks_corridor =
                        matches!(r.kind, "corridor" | "stairwell") && (rect.3 > yc0 + 0.1 && rect.2 < yc1 - 0.1);
                    let on_stairs = r.kind == "stairwell" && rect.0 < hole.1 + 0.3 && rect.1 > hole.0 - 0.3;
                    let hall_path = r.kind == "stairwell" && rect.0 < hall_x0 + 1.3;
                    if overlaps || near_door || in_flight || blocks_corridor || on_stairs || hall_path {
                        continue;
                    }
                    let id = b.instance();
                    for (pmin, pmax) in furniture_parts(class, w, d, h) {
                        let (pmin, pmax) = if rotated {
                            (v3(d - pmax.y, pmin.x, pmin.z), v3(d - pmin.y, pmax.x, pmax.z))
                        } else {
                            (pmin, pmax)
                        };
                        b.push(pmin + v3(x, y, r.min.z), pmax + v3(x, y, r.min.z), [class; 6], id);
                    }
                    b.element(id, class, Some(r.story), Some(r.id), Vec::new());
                    placed.push(rect);
                    break;
                }
            }
        }

        // The apron: pavement ring, grass beyond, trees.
        let pave = 12.0;
        let grass = 80.0;
        let ring = |b: &mut Builder, inner: (f64, f64, f64, f64), outer: (f64, f64, f64, f64), class: Class| {
            let id = b.instance();
            let mut faces = [class; 6];
            faces[4] = class;
            let z = (-0.3, 0.0);
            let (ix0, ix1, iy0, iy1) = inner;
            let (ox0, ox1, oy0, oy1) = outer;
            b.push(v3(ox0, oy0, z.0), v3(ox1, iy0, z.1), faces, id);
            b.push(v3(ox0, iy1, z.0), v3(ox1, oy1, z.1), faces, id);
            b.push(v3(ox0, iy0, z.0), v3(ix0, iy1, z.1), faces, id);
            b.push(v3(ix1, iy0, z.0), v3(ox1, iy1, z.1), faces, id);
            b.element(id, class, None, None, Vec::new());
        };
        let footprint = (0.0, length, 0.0, depth);
        let paved = (-pave, length + pave, -pave, depth + pave);
        ring(&mut b, footprint, paved, Class::Pavement);
        ring(&mut b, paved, (-grass, length + grass, -grass, depth + grass), Class::Grass);
        let n_trees = b.rng.random_range(10..16);
        let mut trees = 0;
        for _ in 0..200 {
            if trees >= n_trees {
                break;
            }
            let x = b.rng.random_range(-35.0..length + 35.0);
            let y = b.rng.random_range(-35.0..depth + 35.0);
            let on_pavement = x > paved.0 - 1.5 && x < paved.1 + 1.5 && y > paved.2 - 1.5 && y < paved.3 + 1.5;
            // Keep the outdoor approach (from the west towards the door) clear.
            let on_approach = x < 2.0 && (y - yc).abs() < 10.0;
            if on_pavement || on_approach {
                continue;
            }
            let id = b.instance();
            let crown = b.rng.random_range(2.0..3.2);
            let height = b.rng.random_range(4.0..6.0);
            b.push(v3(x - 0.15, y - 0.15, 0.0), v3(x + 0.15, y + 0.15, 2.2), [Class::Tree; 6], id);
            b.push(
                v3(x - crown / 2.0, y - crown / 2.0, 2.0),
                v3(x + crown / 2.0, y + crown / 2.0, height),
                [Class::Tree; 6],
                id,
            );
            b.element(id, Class::Tree, None, None, Vec::new());
            trees += 1;
        }

        // Agents: a person in the ground-floor corridor, one in a room upstairs (or the
        // apartment's living hall), and a pet.
        let person_parts = vec![
            (v3(-0.12, -0.2, 0.0), v3(0.12, 0.2, 0.85)),
            (v3(-0.14, -0.25, 0.85), v3(0.14, 0.25, 1.45)),
            (v3(-0.05, -0.05, 1.45), v3(0.05, 0.05, 1.52)),
            (v3(-0.1, -0.1, 1.52), v3(0.1, 0.1, 1.75)),
        ];
        let pet_parts = vec![
            (v3(-0.3, -0.12, 0.2), v3(0.3, 0.12, 0.45)),
            (v3(0.3, -0.08, 0.35), v3(0.48, 0.08, 0.55)),
            (v3(-0.25, -0.1, 0.0), v3(0.25, 0.1, 0.2)),
        ];
        let mut agents = Vec::new();
        let mut agent_truth = Vec::new();
        let mut add_agent =
            |b: &mut Builder, class: Class, story: u32, room: u32, path: Vec<Vector3<f64>>, speed: f64| {
                let instance = b.instance();
                let parts = if class == Class::Pet { pet_parts.clone() } else { person_parts.clone() };
                agent_truth.push(AgentTruth {
                    instance,
                    class,
                    label: class.id(),
                    role: class.role(),
                    story,
                    room: Some(room),
                    path: path.iter().map(arr).collect(),
                    speed_mps: speed,
                });
                agents.push(Agent { instance, class, path, speed_mps: speed, parts });
            };
        let (c0, hall0, _, _) = story_rooms[0].clone();
        let walk_y = yc + 0.65 * if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let speed = b.rng.random_range(0.8..1.3);
        add_agent(&mut b, Class::Person, 0, c0, vec![v3(1.5, walk_y, 0.0), v3(hall_x0 - 1.0, walk_y, 0.0)], speed);
        let top = stories - 1;
        let (_, hall_top, s_top, _) = story_rooms[top as usize].clone();
        let room_for_person =
            if scenario == Scenario::Apartment { hall_top } else { s_top.first().copied().unwrap_or(hall_top) };
        let r = rooms[room_for_person as usize].clone();
        let zf = r.min.z;
        let speed = b.rng.random_range(0.5..1.0);
        add_agent(
            &mut b,
            Class::Person,
            top,
            r.id,
            vec![
                v3(r.min.x + 0.6, r.min.y + 0.6, zf),
                v3(r.max.x - 0.6, r.min.y + 0.6, zf),
                v3(r.max.x - 0.6, r.max.y - 0.6, zf),
            ],
            speed,
        );
        let pet_room =
            if scenario == Scenario::Apartment { hall0 } else { story_rooms[0].2.first().copied().unwrap_or(hall0) };
        let r = rooms[pet_room as usize].clone();
        let speed = b.rng.random_range(0.4..0.9);
        add_agent(
            &mut b,
            Class::Pet,
            0,
            r.id,
            vec![v3(r.max.x - 0.6, r.max.y - 0.5, 0.0), v3(r.min.x + 0.6, r.min.y + 0.5, 0.0)],
            speed,
        );

        // Lights and room truth.
        for r in &rooms {
            let warm = b.rng.random_bool(0.5);
            let light = RoomLight {
                position: [0.5 * (r.min.x + r.max.x), 0.5 * (r.min.y + r.max.y), r.max.z - 0.1],
                intensity: b.rng.random_range(0.6..1.25),
                tint: if warm { [1.0, 0.93, 0.82] } else { [0.9, 0.95, 1.0] },
            };
            let mut adjacent: Vec<u32> = adjacency
                .iter()
                .filter_map(|&(a, c)| {
                    if a == r.id {
                        Some(c)
                    } else if c == r.id {
                        Some(a)
                    } else {
                        None
                    }
                })
                .filter(|&x| x != r.id)
                .collect();
            adjacent.sort_unstable();
            adjacent.dedup();
            let index = room_truth.iter().filter(|t: &&RoomTruth| t.story == r.story).count();
            room_truth.push(RoomTruth {
                id: r.id,
                name: format!("{} {}.{}", r.kind, r.story, index),
                kind: r.kind.to_owned(),
                story: r.story,
                min: arr(&r.min),
                max: arr(&r.max),
                adjacent,
                light,
            });
        }
        for s in &mut story_truth {
            s.rooms = room_truth.iter().filter(|r| r.story == s.index).map(|r| r.id).collect();
        }

        // The flight plan.
        let h = FLIGHT_HEIGHT_M;
        let mut plan: Vec<Waypoint> = Vec::new();
        let mut go = |p: Vector3<f64>, pinned: bool| plan.push(Waypoint { position: p, pinned });
        let visit = |go: &mut dyn FnMut(Vector3<f64>, bool), r: &RoomPlan, door: (f64, f64), z: f64| {
            let inward = if door.1 > 0.5 * (r.min.y + r.max.y) { -1.0 } else { 1.0 };
            let centre = v3(0.5 * (r.min.x + r.max.x), 0.5 * (r.min.y + r.max.y), z);
            go(v3(door.0, yc, z), true);
            go(v3(door.0, door.1, z), true);
            go(v3(door.0, door.1 + inward * 1.0, z), true);
            go(centre, false);
            go(v3(door.0, door.1 + inward * 1.0, z), true);
            go(v3(door.0, door.1, z), true);
            go(v3(door.0, yc, z), true);
        };
        let (c0, _, s0, n0) = story_rooms[0].clone();
        let _ = c0;
        if scenario == Scenario::OutdoorToIndoor {
            go(v3(-16.0, yc - 6.0, 1.6), false);
            go(v3(-11.0, yc - 2.0, 2.2), false);
            go(v3(-6.0, yc, 1.6), true);
            go(v3(-2.0, yc, h), true);
            go(v3(0.1, yc, h), true);
            go(v3(1.5, yc, h), true);
        } else {
            go(v3(1.2, yc, h), true);
            go(v3(2.5, yc, h), true);
        }
        let first_room = if scenario == Scenario::OutdoorToIndoor { None } else { n0.first().or(s0.first()).copied() };
        if let Some(id) = first_room {
            let r = rooms[id as usize].clone();
            if let Some(&door) = r.doors.first() {
                visit(&mut go, &r, door, h);
            }
        }
        if has_stairs {
            let sx = 0.5 * (sx0 + sx1);
            go(v3(hall_x0 + 0.3, yc, h), true);
            go(v3(sx, yc, h), true);
            go(v3(sx, stairs_y_bottom + 0.2, h), true);
            go(v3(sx, stairs_y_top, STORY_HEIGHT_M + h), true);
            go(v3(hall_x0 + 0.7, stairs_y_top + 0.3, STORY_HEIGHT_M + h), true);
            go(v3(hall_x0 + 0.7, yc, STORY_HEIGHT_M + h), true);
            let (_, _, s1, n1) = story_rooms[1].clone();
            go(v3(hall_x0 - 1.0, yc, STORY_HEIGHT_M + h), false);
            for id in [n1.last(), s1.first()].into_iter().flatten() {
                let r = rooms[*id as usize].clone();
                if let Some(&door) = r.doors.first() {
                    visit(&mut go, &r, door, STORY_HEIGHT_M + h);
                }
            }
        } else {
            for id in s0.iter().chain(n0.iter().skip(1)) {
                let r = rooms[*id as usize].clone();
                if let Some(&door) = r.doors.first() {
                    visit(&mut go, &r, door, h);
                }
            }
            go(v3(hall_x0 + 1.5, yc, h), false);
        }

        let sun_az = b.rng.random_range(0.0..std::f64::consts::TAU);
        let sun_el = b.rng.random_range(0.5..1.1f64);
        let sun_direction = v3(sun_el.cos() * sun_az.sin(), sun_el.cos() * sun_az.cos(), sun_el.sin());
        let truth = SceneTruth {
            scenario: scenario.name().to_owned(),
            seed,
            origin_lat_lon_deg_height_m,
            footprint_min: [0.0, 0.0],
            footprint_max: [length, depth],
            story_height_m: STORY_HEIGHT_M,
            stories: story_truth,
            rooms: room_truth,
            constructions: b.constructions,
            entities: b.entities,
            agents: agent_truth,
        };
        Scene { truth, boxes: b.boxes, agents, flight_plan: plan, sun_direction }
    }

    /// The room (id) whose free space contains `p`, if any.
    pub fn room_at(&self, p: &Vector3<f64>) -> Option<&RoomTruth> {
        self.truth.rooms.iter().find(|r| (0..3).all(|i| p[i] >= r.min[i] - 0.07 && p[i] <= r.max[i] + 0.07))
    }

    /// `true` inside the building's envelope (footprint, below the roof).
    pub fn is_inside(&self, p: &Vector3<f64>) -> bool {
        let t = &self.truth;
        let top = t.story_height_m * t.stories.len() as f64;
        p.x > t.footprint_min[0]
            && p.x < t.footprint_max[0]
            && p.y > t.footprint_min[1]
            && p.y < t.footprint_max[1]
            && p.z < top
            && p.z > -SLAB_M
    }

    /// The scene description as pretty JSON.
    pub fn to_json(&self) -> String {
        // Plain numbers, strings and enums: serialisation cannot fail.
        serde_json::to_string_pretty(&self.truth).unwrap_or_default()
    }

    /// Writes the labelled static surface mesh as binary PLY ([`SurfaceMesh::write_ply`]).
    pub fn write_ply<W: Write>(&self, w: W) -> std::io::Result<()> {
        self.mesh().write_ply(w)
    }

    /// The static surface mesh: vertices, triangles (outward normals, counter-clockwise), and
    /// per triangle its class and instance. Two triangles per box face, in box order.
    pub fn mesh(&self) -> SurfaceMesh {
        let mut m = SurfaceMesh::default();
        for b in &self.boxes {
            let c = |i: usize| -> [f64; 3] {
                [
                    if i & 1 == 0 { b.min.x } else { b.max.x },
                    if i & 2 == 0 { b.min.y } else { b.max.y },
                    if i & 4 == 0 { b.min.z } else { b.max.z },
                ]
            };
            // Corner indices per face, counter-clockwise seen from outside.
            const QUADS: [[usize; 4]; 6] =
                [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]];
            for (face, q) in QUADS.iter().enumerate() {
                let base = m.vertices.len() as u32;
                for &i in q {
                    m.vertices.push(c(i));
                }
                m.triangles.push([base, base + 1, base + 2]);
                m.triangles.push([base, base + 2, base + 3]);
                for _ in 0..2 {
                    m.classes.push(b.faces[face]);
                    m.instances.push(b.instance);
                    m.faces.push(face as u8);
                }
            }
        }
        m
    }
}

/// A labelled triangle mesh.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SurfaceMesh {
    /// Vertex positions, m.
    pub vertices: Vec<[f64; 3]>,
    /// Vertex indices per triangle.
    pub triangles: Vec<[u32; 3]>,
    /// Class per triangle.
    pub classes: Vec<Class>,
    /// Instance per triangle.
    pub instances: Vec<u32>,
    /// Box face (0..6 in [`FACE_NORMALS`] order) per triangle.
    pub faces: Vec<u8>,
}

impl SurfaceMesh {
    /// Writes binary little-endian PLY: vertices (x, y, z as float), faces (vertex indices,
    /// `label` uchar, `instance` uint, and the class color as red/green/blue).
    pub fn write_ply<W: Write>(&self, mut w: W) -> std::io::Result<()> {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment chiro-sim labelled surface mesh\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar uint vertex_indices\nproperty uchar label\nproperty uint instance\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
            self.vertices.len(),
            self.triangles.len()
        )?;
        let mut buf = Vec::with_capacity(self.vertices.len() * 12 + self.triangles.len() * 21);
        for v in &self.vertices {
            for c in v {
                buf.extend_from_slice(&(*c as f32).to_le_bytes());
            }
        }
        for ((t, class), instance) in self.triangles.iter().zip(&self.classes).zip(&self.instances) {
            buf.push(3);
            for i in t {
                buf.extend_from_slice(&i.to_le_bytes());
            }
            buf.push(class.id());
            buf.extend_from_slice(&instance.to_le_bytes());
            buf.extend_from_slice(&class.color());
        }
        w.write_all(&buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn origin() -> [f64; 3] {
        [35.7, 139.5, 50.0]
    }

    #[test]
    fn label_map_is_valid_with_roles() {
        let m = label_map();
        let text = m.to_json_string();
        let back = LabelMap::from_json_str(&text, "sim").unwrap();
        assert_eq!(back.len(), Class::ALL.len());
        for c in Class::ALL {
            assert_eq!(Class::from_id(c.id()), Some(c));
            assert_eq!(back.role(chiro_types::Label(c.id())), Some(c.role()));
        }
        assert_eq!(back.id_of("pet").map(|l| l.0), Some(Class::Pet.id()));
        assert_eq!(Class::from_id(200), None);
    }

    #[test]
    fn scenes_are_deterministic_and_complete() {
        for s in Scenario::ALL {
            let a = Scene::generate(s, 7, origin());
            let b = Scene::generate(s, 7, origin());
            assert_eq!(a.to_json(), b.to_json());
            assert_eq!(a.boxes, b.boxes);
            let c = Scene::generate(s, 8, origin());
            assert_ne!(a.to_json(), c.to_json(), "{s:?}: seeds must differ");
            let t = &a.truth;
            let stories = if s == Scenario::Apartment { 1 } else { 2 };
            assert_eq!(t.stories.len(), stories);
            assert!(t.rooms.len() >= 6 * stories, "{}", t.rooms.len());
            let classes: std::collections::BTreeSet<Class> = t.entities.iter().map(|e| e.class).collect();
            assert!(classes.len() >= 5, "{s:?}: furniture classes {classes:?}");
            let doors = t.constructions.iter().filter(|e| e.class == Class::Door).count();
            let windows = t.constructions.iter().filter(|e| e.class == Class::Window).count();
            assert!(doors >= 4 && windows >= 4, "{doors} doors {windows} windows");
            assert_eq!(t.constructions.iter().any(|e| e.class == Class::Stairs), stories > 1);
            assert!(
                t.agents.iter().any(|a| a.class == Class::Person) && t.agents.iter().any(|a| a.class == Class::Pet)
            );
            // Every furniture entity sits inside the room it names.
            for e in t.entities.iter().filter(|e| e.role == Role::Furniture) {
                let r = t.rooms.iter().find(|r| Some(r.id) == e.room).unwrap();
                for i in 0..3 {
                    assert!(e.min[i] >= r.min[i] - 1e-9 && e.max[i] <= r.max[i] + 1e-9, "{e:?} outside {r:?}");
                }
            }
            // Instance ids are unique across elements.
            let mut ids: Vec<u32> = t
                .constructions
                .iter()
                .chain(&t.entities)
                .map(|e| e.instance)
                .chain(t.agents.iter().map(|a| a.instance))
                .collect();
            let n = ids.len();
            ids.sort_unstable();
            ids.dedup();
            assert_eq!(ids.len(), n);
        }
    }

    #[test]
    fn agents_walk_their_paths() {
        let s = Scene::generate(Scenario::Apartment, 1, origin());
        let a = &s.agents[0];
        let (p0, _) = a.pose_at(0.0);
        assert!((p0 - a.path[0]).norm() < 1e-12);
        let (p1, _) = a.pose_at(1.0);
        assert!(((p1 - p0).norm() - a.speed_mps).abs() < 1e-9);
        let l = a.length();
        let (back, _) = a.pose_at(2.0 * l / a.speed_mps);
        assert!((back - a.path[0]).norm() < 1e-9);
    }

    #[test]
    fn mesh_and_ply() {
        let s = Scene::generate(Scenario::TwoStoryOffice, 3, origin());
        let m = s.mesh();
        assert_eq!(m.triangles.len(), s.boxes.len() * 12);
        assert_eq!(m.classes.len(), m.triangles.len());
        // Outward normals: the cross product of each triangle agrees with its face normal.
        for (t, f) in m.triangles.iter().zip(&m.faces).take(600) {
            let p = |i: u32| Vector3::from(m.vertices[i as usize]);
            let n = (p(t[1]) - p(t[0])).cross(&(p(t[2]) - p(t[0])));
            let expect = Vector3::from(FACE_NORMALS[usize::from(*f)]);
            assert!(n.dot(&expect) > 0.0, "{t:?} face {f}");
        }
        let mut bytes = Vec::new();
        m.write_ply(&mut bytes).unwrap();
        let header_end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        assert_eq!(bytes.len() - header_end, m.vertices.len() * 12 + m.triangles.len() * 21);
    }
}
