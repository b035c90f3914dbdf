//! A synthetic two-story building as a voxel world with its ground truth, for the builder's
//! tests and benches.
//!
//! Footprint 10 m × 6 m, 0.1 m voxels, exterior walls 0.2 m thick. Story 0 (floor top at
//! z = 0, ceiling at 2.8 m): rooms A (x < 5) and B (x > 5.2) split by a wall at x = 5–5.2 with a
//! 0.9 m door. A 0.4 m slab (ceiling voxels 2.8–3.0, floor voxels 3.0–3.2). Story 1 (floor top
//! at 3.2 m, roof at 6.0 m): rooms C (x < 3) and D (x > 3.2) split by a wall at x = 3–3.2 with a
//! door. Objects: a table with a laptop on it in A, a chair in B, a bed in C, a sofa in D; a
//! person walking through B.

use chiro_types::{Role, Stamp};
use nalgebra::Point3;

use crate::volume::DenseVolume;

/// Voxel edge of the world, m.
pub const VOXEL_M: f64 = 0.1;

/// Ground truth of a room.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthRoom {
    /// Name (A, B, C, D).
    pub name: &'static str,
    /// Story index.
    pub story: usize,
    /// Free-space footprint: min corner (x, y), m.
    pub min_xy: [f64; 2],
    /// Free-space footprint: max corner (x, y), m.
    pub max_xy: [f64; 2],
}

/// Ground truth of an object.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthObject {
    /// Name.
    pub name: &'static str,
    /// Its class label in the voxels.
    pub label: u16,
    /// The room it is in.
    pub room: &'static str,
    /// Box min corner, m.
    pub min: [f64; 3],
    /// Box max corner, m.
    pub max: [f64; 3],
    /// What it rests on, if another object.
    pub on: Option<&'static str>,
}

/// The world's truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// Floor surface heights of the stories, m.
    pub story_floors_m: Vec<f64>,
    /// Rooms.
    pub rooms: Vec<TruthRoom>,
    /// Pairs of rooms joined by a door.
    pub doors: Vec<(&'static str, &'static str)>,
    /// Objects.
    pub objects: Vec<TruthObject>,
}

/// The truth of [`two_story_building`].
pub fn truth() -> Truth {
    let room = |name, story, min_xy, max_xy| TruthRoom { name, story, min_xy, max_xy };
    let obj = |name, label, room, min, max, on| TruthObject { name, label, room, min, max, on };
    Truth {
        story_floors_m: vec![0.0, 3.2],
        rooms: vec![
            room("A", 0, [0.2, 0.2], [5.0, 5.8]),
            room("B", 0, [5.2, 0.2], [9.8, 5.8]),
            room("C", 1, [0.2, 0.2], [3.0, 5.8]),
            room("D", 1, [3.2, 0.2], [9.8, 5.8]),
        ],
        doors: vec![("A", "B"), ("C", "D")],
        objects: vec![
            obj("table", 1, "A", [1.0, 1.0, 0.6], [2.2, 2.0, 0.8], None),
            obj("laptop", 2, "A", [1.4, 1.3, 0.8], [1.8, 1.6, 0.9], Some("table")),
            obj("chair", 3, "B", [8.0, 4.2, 0.0], [8.5, 4.7, 0.9], None),
            obj("bed", 5, "C", [0.6, 0.6, 3.2], [2.4, 2.6, 3.7], None),
            obj("sofa", 4, "D", [6.0, 4.5, 3.2], [8.0, 5.5, 4.0], None),
        ],
    }
}

fn p(x: f64, y: f64, z: f64) -> Point3<f64> {
    Point3::new(x, y, z)
}

/// The static world (no person) with its ESDF computed.
pub fn two_story_building() -> DenseVolume {
    let mut v = DenseVolume::new(VOXEL_M, [-2, -2, -4], [101, 61, 64]);
    // Slabs: ground floor, the slab between the stories (ceiling side, floor side), the roof.
    v.fill(p(0.0, 0.0, -0.2), p(10.0, 6.0, 0.0), Role::Floor, 10);
    v.fill(p(0.0, 0.0, 2.8), p(10.0, 6.0, 3.0), Role::Ceiling, 11);
    v.fill(p(0.0, 0.0, 3.0), p(10.0, 6.0, 3.2), Role::Floor, 10);
    v.fill(p(0.0, 0.0, 6.0), p(10.0, 6.0, 6.2), Role::Ceiling, 11);
    for (z0, z1) in [(0.0, 2.8), (3.2, 6.0)] {
        v.fill(p(0.0, 0.0, z0), p(0.2, 6.0, z1), Role::Wall, 12);
        v.fill(p(9.8, 0.0, z0), p(10.0, 6.0, z1), Role::Wall, 12);
        v.fill(p(0.2, 0.0, z0), p(9.8, 0.2, z1), Role::Wall, 12);
        v.fill(p(0.2, 5.8, z0), p(9.8, 6.0, z1), Role::Wall, 12);
    }
    // Interior walls with doors (0.9 m wide, 2.1 m high).
    v.fill(p(5.0, 0.2, 0.0), p(5.2, 5.8, 2.8), Role::Wall, 12);
    v.clear(p(5.0, 2.5, 0.0), p(5.2, 3.4, 2.1));
    v.fill(p(3.0, 0.2, 3.2), p(3.2, 5.8, 6.0), Role::Wall, 12);
    v.clear(p(3.0, 2.5, 3.2), p(3.2, 3.4, 5.3));
    for o in truth().objects {
        v.fill(p(o.min[0], o.min[1], o.min[2]), p(o.max[0], o.max[1], o.max[2]), Role::Furniture, o.label);
    }
    v.update_esdf(2.0);
    v
}

/// Puts the walking person (0.4 × 0.4 × 1.7 m) of step `k` into the time-varying layer: it
/// walks along y = 1.2 m from x = 6 m, 0.5 m a step, seen at k seconds.
pub fn person_at_step(v: &mut DenseVolume, k: u32) -> Point3<f64> {
    let x = 6.0 + 0.5 * f64::from(k);
    v.clear_dynamic();
    v.fill_dynamic(
        p(x - 0.2, 1.0, 0.0),
        p(x + 0.2, 1.4, 1.7),
        Role::Person,
        Stamp::from_nanos(i64::from(k) * 1_000_000_000),
    );
    p(x, 1.2, 0.85)
}
