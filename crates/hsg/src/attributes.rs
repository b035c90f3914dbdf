//! Vertex and edge attributes: one enum variant per kind of layer, no downcasts.

use std::collections::{BTreeMap, BTreeSet};

use chiro_tsdf::BlockIndex;
use chiro_types::{Role, Stamp};
use nalgebra::Point3;

use crate::HsgError;

/// An axis-aligned bounding box in the world frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Aabb {
    /// Minimum corner.
    pub min: Point3<f64>,
    /// Maximum corner.
    pub max: Point3<f64>,
}

impl Aabb {
    /// A box from two corners in any order.
    pub fn from_corners(a: Point3<f64>, b: Point3<f64>) -> Self {
        Aabb { min: a.inf(&b), max: a.sup(&b) }
    }
    /// Whether the point lies inside or on the boundary.
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
    /// Whether the point lies inside in x and y (the vertical extent ignored).
    pub fn contains_xy(&self, p: &Point3<f64>) -> bool {
        (0..2).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
    /// Volume, m³.
    pub fn volume_m3(&self) -> f64 {
        let d = self.max - self.min;
        d.x.max(0.0) * d.y.max(0.0) * d.z.max(0.0)
    }
    /// The centre.
    pub fn center(&self) -> Point3<f64> {
        nalgebra::center(&self.min, &self.max)
    }
    /// The smallest box holding both.
    pub fn union(&self, other: &Aabb) -> Aabb {
        Aabb { min: self.min.inf(&other.min), max: self.max.sup(&other.max) }
    }
    /// The smallest axis-aligned box holding this box moved by `yaw_rad` about z, then by
    /// `translation_m` (exact for the translation; a rotated box is enclosed, so it grows unless
    /// the yaw is a multiple of 90°).
    pub fn moved_by_yaw(&self, yaw_rad: f64, translation_m: &nalgebra::Vector3<f64>) -> Aabb {
        let m = yaw_mover(yaw_rad, translation_m);
        let corners = (0..8).map(|i| {
            Point3::new(
                if i & 1 == 0 { self.min.x } else { self.max.x },
                if i & 2 == 0 { self.min.y } else { self.max.y },
                if i & 4 == 0 { self.min.z } else { self.max.z },
            )
        });
        let (mut lo, mut hi) = (Point3::from([f64::INFINITY; 3]), Point3::from([f64::NEG_INFINITY; 3]));
        for c in corners {
            let q = m(&c);
            lo = lo.inf(&q);
            hi = hi.sup(&q);
        }
        Aabb { min: lo, max: hi }
    }
    /// Whether every coordinate is finite and min <= max.
    pub fn is_valid(&self) -> bool {
        (0..3).all(|i| self.min[i].is_finite() && self.max[i].is_finite() && self.min[i] <= self.max[i])
    }
}

/// `p ↦ Rz(yaw)·p + t`.
fn yaw_mover(yaw_rad: f64, t: &nalgebra::Vector3<f64>) -> impl Fn(&Point3<f64>) -> Point3<f64> + use<> {
    let (s, c) = yaw_rad.sin_cos();
    let t = *t;
    move |p| Point3::new(c * p.x - s * p.y + t.x, s * p.x + c * p.y + t.y, p.z + t.z)
}

/// A time-stamped position of a time-varying vertex.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackSample {
    /// When.
    pub stamp: Stamp,
    /// Where (world frame, m).
    pub position: Point3<f64>,
}

/// The trajectory of a time-varying vertex (person, animal, agent), strictly increasing in time.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Track {
    samples: Vec<TrackSample>,
}

impl Track {
    /// An empty track.
    pub fn new() -> Self {
        Self::default()
    }
    /// The samples, oldest first.
    pub fn samples(&self) -> &[TrackSample] {
        &self.samples
    }
    /// Appends a sample; time must go forward and the position must be finite.
    pub fn push(&mut self, stamp: Stamp, position: Point3<f64>) -> Result<(), HsgError> {
        if let Some(last) = self.samples.last()
            && stamp <= last.stamp
        {
            return Err(HsgError::TimeBackwards { last: last.stamp, got: stamp });
        }
        if !position.iter().all(|v| v.is_finite()) {
            return Err(HsgError::NonFinite { what: "track position" });
        }
        self.samples.push(TrackSample { stamp, position });
        Ok(())
    }
    /// The position at `t`: linear between samples, held before the first and after the last.
    pub fn position_at(&self, t: Stamp) -> Option<Point3<f64>> {
        let first = self.samples.first()?;
        let k = self.samples.partition_point(|s| s.stamp <= t);
        if k == 0 {
            return Some(first.position);
        }
        let a = self.samples.get(k - 1)?;
        let Some(b) = self.samples.get(k) else { return Some(a.position) };
        let span = b.stamp.secs_since(a.stamp);
        let w = if span > 0.0 { t.secs_since(a.stamp) / span } else { 0.0 };
        Some(a.position + (b.position - a.position) * w)
    }
    /// Whether the track was validated (for a track read from a file).
    pub fn validate(&self) -> Result<(), HsgError> {
        let mut copy = Track::new();
        for s in &self.samples {
            copy.push(s.stamp, s.position)?;
        }
        Ok(())
    }
}

/// Attributes every vertex has.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Common {
    /// A human-readable name ("kitchen", "R(0)").
    pub name: String,
    /// Representative position (world frame, m).
    pub position: Point3<f64>,
    /// Bounding box, where known.
    pub bbox: Option<Aabb>,
    /// Semantic role, where known.
    pub role: Option<Role>,
    /// Semantic class name below the role ("chair", "kitchen"); empty when unknown.
    pub class: String,
    /// Confidence of the class, in [0, 1].
    pub confidence: f32,
    /// TSDF mesh blocks this vertex owns (discarding it discards their mesh).
    #[serde(with = "block_set")]
    pub mesh_blocks: BTreeSet<BlockIndex>,
    /// First time observed.
    pub first_seen: Stamp,
    /// Last time observed.
    pub last_seen: Stamp,
    /// Foreign attributes kept verbatim so that an imported graph writes back unchanged
    /// (Spark-DSG attributes, Matterport3D indices).
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Default for Common {
    fn default() -> Self {
        Common {
            name: String::new(),
            position: Point3::origin(),
            bbox: None,
            role: None,
            class: String::new(),
            confidence: 1.0,
            mesh_blocks: BTreeSet::new(),
            first_seen: Stamp::ZERO,
            last_seen: Stamp::ZERO,
            extra: BTreeMap::new(),
        }
    }
}

impl Common {
    /// Common attributes at a position.
    pub fn at(position: Point3<f64>) -> Self {
        Common { position, ..Common::default() }
    }
    /// The same with a name.
    pub fn named(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }
    /// The same with a role.
    pub fn with_role(mut self, role: Role) -> Self {
        self.role = Some(role);
        self
    }
    /// The same with a bounding box.
    pub fn with_bbox(mut self, bbox: Aabb) -> Self {
        self.bbox = Some(bbox);
        self
    }
    /// The same, seen over [first, last].
    pub fn seen(mut self, first: Stamp, last: Stamp) -> Self {
        self.first_seen = first;
        self.last_seen = last;
        self
    }
    /// Checks finiteness and ranges of what a file or a sensor may have put here.
    pub fn validate(&self) -> Result<(), HsgError> {
        if !self.position.iter().all(|v| v.is_finite()) {
            return Err(HsgError::NonFinite { what: "position" });
        }
        if let Some(b) = &self.bbox
            && !b.is_valid()
        {
            return Err(HsgError::NonFinite { what: "bounding box (non-finite or min > max)" });
        }
        if !(self.confidence >= 0.0 && self.confidence <= 1.0) {
            return Err(HsgError::NonFinite { what: "confidence (must be in [0, 1])" });
        }
        if self.last_seen < self.first_seen {
            return Err(HsgError::TimeBackwards { last: self.first_seen, got: self.last_seen });
        }
        Ok(())
    }
}

/// What a room-layer vertex is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomKind {
    /// A room.
    #[default]
    Room,
    /// A corridor.
    Corridor,
    /// A staircase.
    Stairs,
}

/// Vertex attributes, one variant per kind of layer ([`crate::LayerKind`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Attributes {
    /// Layer 1: the building.
    Building {
        /// Common attributes.
        common: Common,
    },
    /// Layer 2: a story.
    Story {
        /// Common attributes.
        common: Common,
        /// Height of its floor surface, m (world z).
        floor_z_m: f64,
        /// Height of its ceiling, m (world z).
        ceiling_z_m: f64,
    },
    /// Layer 3: a room, corridor or staircase.
    Room {
        /// Common attributes.
        common: Common,
        /// Which.
        room_kind: RoomKind,
    },
    /// Layer 4: a wall, floor, ceiling, door, window or stairs construction (its role says which).
    Construction {
        /// Common attributes.
        common: Common,
    },
    /// Layer 5: furniture (static) or a person, animal or agent (time-varying, with a track).
    Entity {
        /// Common attributes.
        common: Common,
        /// Trajectory, for time-varying entities.
        track: Option<Track>,
    },
    /// Any other layer (street, city, places, agent poses).
    Generic {
        /// Common attributes.
        common: Common,
    },
}

impl Attributes {
    /// A building.
    pub fn building(common: Common) -> Self {
        Attributes::Building { common }
    }
    /// A story between two heights.
    pub fn story(common: Common, floor_z_m: f64, ceiling_z_m: f64) -> Self {
        Attributes::Story { common, floor_z_m, ceiling_z_m }
    }
    /// A room.
    pub fn room(common: Common, room_kind: RoomKind) -> Self {
        Attributes::Room { common, room_kind }
    }
    /// A construction.
    pub fn construction(common: Common) -> Self {
        Attributes::Construction { common }
    }
    /// An entity; time-varying roles get an empty track.
    pub fn entity(common: Common) -> Self {
        let track = common.role.filter(|r| r.is_time_varying()).map(|_| Track::new());
        Attributes::Entity { common, track }
    }
    /// A vertex of another layer.
    pub fn generic(common: Common) -> Self {
        Attributes::Generic { common }
    }

    /// The attributes every vertex has.
    pub fn common(&self) -> &Common {
        match self {
            Attributes::Building { common }
            | Attributes::Story { common, .. }
            | Attributes::Room { common, .. }
            | Attributes::Construction { common }
            | Attributes::Entity { common, .. }
            | Attributes::Generic { common } => common,
        }
    }

    /// The attributes every vertex has, mutably.
    pub fn common_mut(&mut self) -> &mut Common {
        match self {
            Attributes::Building { common }
            | Attributes::Story { common, .. }
            | Attributes::Room { common, .. }
            | Attributes::Construction { common }
            | Attributes::Entity { common, .. }
            | Attributes::Generic { common } => common,
        }
    }

    /// Moves the geometry by a gravity-preserving rigid motion: `yaw_rad` about z, then
    /// `translation_m` (e.g. a map built in an odometry frame into the world ENU frame). The
    /// position, the bounding box (re-enclosed), a story's floor and ceiling heights (shifted by
    /// `translation_m.z`) and a track's samples move; `mesh_blocks` keep naming the blocks of the
    /// map the vertex was built from.
    pub fn move_by_yaw(&mut self, yaw_rad: f64, translation_m: &nalgebra::Vector3<f64>) {
        let m = yaw_mover(yaw_rad, translation_m);
        let common = self.common_mut();
        common.position = m(&common.position);
        common.bbox = common.bbox.map(|b| b.moved_by_yaw(yaw_rad, translation_m));
        match self {
            Attributes::Story { floor_z_m, ceiling_z_m, .. } => {
                *floor_z_m += translation_m.z;
                *ceiling_z_m += translation_m.z;
            }
            Attributes::Entity { track: Some(track), .. } => {
                for s in &mut track.samples {
                    s.position = m(&s.position);
                }
            }
            _ => {}
        }
    }

    /// The kind of layer these attributes belong in.
    pub fn layer_kind(&self) -> crate::LayerKind {
        use crate::LayerKind as K;
        match self {
            Attributes::Building { .. } => K::Building,
            Attributes::Story { .. } => K::Stories,
            Attributes::Room { .. } => K::Rooms,
            Attributes::Construction { .. } => K::Constructions,
            Attributes::Entity { .. } => K::Entities,
            Attributes::Generic { .. } => K::Generic,
        }
    }

    /// The track of a time-varying entity.
    pub fn track(&self) -> Option<&Track> {
        match self {
            Attributes::Entity { track, .. } => track.as_ref(),
            _ => None,
        }
    }

    /// Whether this is a time-varying vertex (role person, animal or agent).
    pub fn is_time_varying(&self) -> bool {
        self.common().role.is_some_and(Role::is_time_varying)
    }

    /// Range and finiteness checks.
    pub fn validate(&self) -> Result<(), HsgError> {
        self.common().validate()?;
        match self {
            Attributes::Story { floor_z_m, ceiling_z_m, .. }
                if !(floor_z_m.is_finite() && ceiling_z_m.is_finite() && ceiling_z_m >= floor_z_m) =>
            {
                return Err(HsgError::NonFinite { what: "story heights (finite, ceiling >= floor)" });
            }
            Attributes::Entity { track: Some(t), .. } => t.validate()?,
            _ => {}
        }
        Ok(())
    }
}

/// The kind of an edge. Parent–child edges join layers; the others relate vertices of one layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeKind {
    /// Source is the parent (more abstract layer), target the child.
    Parent,
    /// Source rests on target ("the laptop is on the table").
    On,
    /// Next to each other.
    NextTo,
    /// Source is in front of target.
    InFrontOf,
    /// A metric relation; the weight is the distance, m.
    Distance,
    /// Connected / traversable (rooms through a door, places, agent poses); weight optional.
    Connected,
}

impl EdgeKind {
    /// Whether this kind joins different layers.
    pub fn is_inter_layer(self) -> bool {
        self == EdgeKind::Parent
    }
}

/// An edge: between layers (parent → child) or within a layer (a relation).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Edge {
    /// Source vertex (the parent for [`EdgeKind::Parent`]).
    pub source: crate::NodeId,
    /// Target vertex (the child for [`EdgeKind::Parent`]).
    pub target: crate::NodeId,
    /// What it means.
    pub kind: EdgeKind,
    /// Weight (distance for [`EdgeKind::Distance`]).
    #[serde(default)]
    pub weight: Option<f64>,
    /// When the relation was last observed.
    #[serde(default)]
    pub last_seen: Stamp,
}

/// Serializes a set of block indices as `[[x, y, z], ...]`.
mod block_set {
    use super::*;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(set: &BTreeSet<BlockIndex>, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(set.iter().map(|b| [b.x, b.y, b.z]))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeSet<BlockIndex>, D::Error> {
        let v: Vec<[i32; 3]> = Vec::deserialize(d)?;
        Ok(v.into_iter().map(|[x, y, z]| BlockIndex::new(x, y, z)).collect())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn track_interpolates_and_rejects_backwards_time() {
        let mut t = Track::new();
        t.push(Stamp::from_nanos(1_000_000_000), Point3::new(0.0, 0.0, 0.0)).unwrap();
        t.push(Stamp::from_nanos(3_000_000_000), Point3::new(2.0, 0.0, 0.0)).unwrap();
        assert!(matches!(
            t.push(Stamp::from_nanos(2_000_000_000), Point3::origin()),
            Err(HsgError::TimeBackwards { .. })
        ));
        assert!(t.push(Stamp::from_nanos(4_000_000_000), Point3::new(f64::NAN, 0.0, 0.0)).is_err());
        assert_eq!(t.samples().len(), 2);
        let p = t.position_at(Stamp::from_nanos(2_000_000_000)).unwrap();
        assert!((p.x - 1.0).abs() < 1e-12);
        assert_eq!(t.position_at(Stamp::ZERO).unwrap().x, 0.0);
        assert_eq!(t.position_at(Stamp::from_nanos(9_000_000_000)).unwrap().x, 2.0);
    }

    #[test]
    fn common_validation() {
        assert!(Common::default().validate().is_ok());
        assert!(Common::at(Point3::new(f64::INFINITY, 0.0, 0.0)).validate().is_err());
        let bad_box = Common::default().with_bbox(Aabb { min: Point3::new(1.0, 0.0, 0.0), max: Point3::origin() });
        assert!(bad_box.validate().is_err());
        let c = Common { confidence: f32::NAN, ..Common::default() };
        assert!(c.validate().is_err());
    }
}
