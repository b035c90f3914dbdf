//! The hierarchical scene graph (paper section 5.1): building → stories → rooms / corridors /
//! stairs → constructions (walls, floors, ceilings) → entities (furniture, agents, pets,
//! persons), built incrementally from the semantic TSDF.
//!
//! Built so far:
//! - [`SceneGraph`]: vertices and edges in generational arenas ([`arena::Arena`], typed
//!   `#[repr(transparent)]` handles), layers by [`LayerId`] insertable and removable at run
//!   time, stable ids readable as `R3` or `O12`, parent–child edges between layers apart from
//!   relation edges within a layer ([`EdgeKind`]), each with its last-seen time, per-layer
//!   attributes ([`Attributes`]), a [`ChangeSet`] drained by consumers, sorted iteration.
//!   A construction may have several rooms as parents (a slab that is the ceiling of one story
//!   and the floor of the next, a wall between two rooms: the paper's C3/C4/C6/C7 rule).
//! - Files ([`io`]): chiro's own JSON (schema in [`io::chiro`], exact round trip), Spark-DSG
//!   JSON in and out ([`io::spark`], the format Hydra writes and the `spark-dsg` package reads),
//!   Matterport3D `.house` in and out ([`io::mp3d`]: levels, regions, portals, categories,
//!   objects; an imported file writes back record for record, a chiro graph with the defaults
//!   [`io::mp3d::to_string`] documents); malformed input gives an error naming the file, line or
//!   record and field.
//! - Queries: room/story of a point or a vertex ([`SceneGraph::room_of_point`],
//!   [`SceneGraph::room_of`], [`SceneGraph::story_of`]), entities in a room at a time
//!   ([`SceneGraph::entities_in_room_at`]), a room's mesh blocks, the path of rooms between two
//!   vertices ([`SceneGraph::room_path`]), "what is on" a vertex, vertices in a radius, and
//!   discarding time-varying vertices with the mesh blocks they own
//!   ([`SceneGraph::discard_time_varying`], paper Figs. 14–15).
//! - The builder ([`Builder`]): stories from floor heights (a thin upper floor counts when the
//!   ceiling under its slab is seen), rooms from ESDF free space per story (doors separate
//!   them; regions sharing more than two door widths merge), staircases from stair voxels as
//!   [`RoomKind::Stairs`] rooms connected to the rooms of both stories, constructions keyed by
//!   the rooms they bound (slabs joining the rooms of two stories, walls the rooms they
//!   separate), entities as tracked clusters of object voxels with "on", "next to" and "in
//!   front of" relations (stamped when an end's geometry changes), persons/animals/agents with
//!   tracks from the time-varying layer; ids stable across updates, only real changes in the
//!   change set. It reads the small [`volume::SemanticVolume`] trait, implemented here by
//!   [`volume::DenseVolume`] (synthetic worlds: [`synthetic`]) and by [`volume::TsdfVolume`]
//!   over chiro-tsdf's `VolumetricMap` and `Esdf`. Incremental in part: occupied voxels and
//!   free space are re-read only from blocks whose generation moved, a story with unchanged
//!   free-space masks keeps its rooms, construction labels are recomputed only near changes,
//!   and an unchanged static map only re-tracks the time-varying layer; the result equals a
//!   fresh build on the same map up to ids (tested). A changed story is still re-segmented
//!   whole, and entities and staircases are re-clustered over the whole map. Tested on the synthetic two-story world and on a
//!   fused chiro-sim flight through the two-story office (`tests/sim_building.rs`).
//!   Corridors are split from the halls they open into over their full width by shape (thin
//!   strips of seed cells along the map's axes, at least `corridor_aspect` times as long as
//!   wide, as [`RoomKind::Corridor`]); on the simulated office every visited room, both
//!   corridors included, matches a true room one-to-one.
//!   Time-varying tracks: pieces of one agent within `agent_merge_m` are one cluster, gated by
//!   distance and time from the nearer of the last position and a constant-velocity
//!   prediction; they survive occlusions and are discarded with their meshes after
//!   `track_max_age_s` unseen (tested on the synthetic building and on the simulator's two
//!   walking persons and pet: one id each for the whole flight, through an 18 s occlusion).
//! - Not built: corridors not aligned with the map's axes (a diagonal corridor is not split
//!   from the hall it opens into).
//!
//! ```
//! use chiro_hsg::{Attributes, Common, LayerId, NodeId, RoomKind, SceneGraph};
//! use chiro_types::{Role, Stamp};
//! let mut g = SceneGraph::new();
//! let story = g.add_vertex(LayerId::STORIES, Attributes::story(Common::default(), 0.0, 3.0)).unwrap();
//! let room = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default().named("kitchen"), RoomKind::Room)).unwrap();
//! g.add_parent(story, room, Stamp::ZERO).unwrap();
//! assert_eq!(room.to_string(), "R0");
//! assert_eq!(g.parent(room), Some(story));
//! let id: NodeId = "R0".parse().unwrap();
//! assert_eq!(g.attributes(id).unwrap().common().name, "kitchen");
//! let changes = g.drain_changes();
//! assert_eq!(changes.vertices_added.len(), 2);
//! ```
#![warn(missing_docs)]

pub mod arena;
mod attributes;
pub mod builder;
mod graph;
pub mod io;
mod query;
pub mod synthetic;
pub mod volume;

pub use attributes::{Aabb, Attributes, Common, Edge, EdgeKind, RoomKind, Track, TrackSample};
pub use builder::{Builder, BuilderConfig, UpdateStats, UpdateWork};
pub use graph::{ChangeSet, EdgeHandle, EdgeKey, LayerInfo, LayerKind, SceneGraph, Vertex, VertexHandle};
pub use query::Discarded;

use chiro_types::Stamp;

/// What can go wrong in the scene graph and its file formats.
#[derive(Debug, thiserror::Error)]
pub enum HsgError {
    /// No layer with this id.
    #[error("no layer {0:?}")]
    UnknownLayer(LayerId),
    /// A layer with this id already exists.
    #[error("layer {0:?} already exists")]
    LayerExists(LayerId),
    /// No vertex with this id.
    #[error("no vertex {0}")]
    UnknownVertex(NodeId),
    /// A vertex with this id already exists.
    #[error("vertex {0} already exists")]
    VertexExists(NodeId),
    /// Attributes of the wrong kind for the layer.
    #[error("vertex {id}: a {layer:?} layer cannot hold {got:?} attributes")]
    WrongAttributes {
        /// The vertex.
        id: NodeId,
        /// The layer's kind.
        layer: LayerKind,
        /// The attributes' kind.
        got: LayerKind,
    },
    /// A vertex's attributes are invalid.
    #[error("vertex {id}: {why}")]
    Vertex {
        /// The vertex.
        id: NodeId,
        /// What is wrong.
        why: Box<HsgError>,
    },
    /// An edge from a vertex to itself.
    #[error("edge from {0} to itself")]
    SelfEdge(NodeId),
    /// An edge whose endpoint does not exist.
    #[error("edge {from} - {to}: vertex {missing} does not exist")]
    MissingEndpoint {
        /// Source.
        from: NodeId,
        /// Target.
        to: NodeId,
        /// The missing one.
        missing: NodeId,
    },
    /// An edge breaking a layer rule.
    #[error("edge {from} - {to}: {why}")]
    Edge {
        /// Source.
        from: NodeId,
        /// Target.
        to: NodeId,
        /// The rule.
        why: String,
    },
    /// A second parent for a vertex of a single-parent layer.
    #[error("{child} already has parent {existing}; its layer allows one (refused {new})")]
    SecondParent {
        /// The child.
        child: NodeId,
        /// Its parent.
        existing: NodeId,
        /// The refused one.
        new: NodeId,
    },
    /// No edge between the two.
    #[error("no edge between {0} and {1}")]
    UnknownEdge(NodeId, NodeId),
    /// Time went backwards.
    #[error("time went backwards: {got:?} after {last:?}")]
    TimeBackwards {
        /// The later time seen first.
        last: Stamp,
        /// The earlier one seen after.
        got: Stamp,
    },
    /// A value that must be finite or in range is not.
    #[error("invalid {what}")]
    NonFinite {
        /// Which value.
        what: &'static str,
    },
    /// A broken internal invariant (a bug; reported by `check_invariants`).
    #[error("scene graph invariant broken: {0}")]
    Invariant(String),
    /// A file could not be read or written.
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file's content is malformed.
    #[error("{file}:{line}: {field}: {why}")]
    Parse {
        /// The file (or `<input>`).
        file: String,
        /// 1-based line (0 where unknown).
        line: usize,
        /// The field, record or id concerned.
        field: String,
        /// What is wrong.
        why: String,
    },
}

use std::fmt;
use std::str::FromStr;

/// A layer of the graph. The five of the paper have fixed ids; more (street, community, city
/// above the building) can be added with other ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct LayerId(pub u8);

impl LayerId {
    /// Layer 1: the building.
    pub const BUILDING: LayerId = LayerId(1);
    /// Layer 2: stories.
    pub const STORIES: LayerId = LayerId(2);
    /// Layer 3: rooms, corridors, stairs.
    pub const ROOMS: LayerId = LayerId(3);
    /// Layer 4: constructions (walls, floors, ceilings).
    pub const CONSTRUCTIONS: LayerId = LayerId(4);
    /// Layer 5: entities (furniture, agents, pets, persons).
    pub const ENTITIES: LayerId = LayerId(5);

    /// The letter that prefixes vertex ids of this layer.
    pub fn letter(self) -> char {
        match self.0 {
            1 => 'B',
            2 => 'S',
            3 => 'R',
            4 => 'C',
            5 => 'O',
            _ => 'L',
        }
    }
}

/// Why a vertex id does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a vertex id (expected a layer letter B, S, R, C or O and a number, like R3)")]
pub struct NodeIdParseError(pub String);

/// A vertex id: its layer and its index within the layer. Serialized as its text form (`R3`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId {
    layer: LayerId,
    index: u32,
}

impl NodeId {
    /// A vertex id.
    pub const fn new(layer: LayerId, index: u32) -> Self {
        NodeId { layer, index }
    }
    /// The layer.
    pub fn layer(&self) -> LayerId {
        self.layer
    }
    /// The index within the layer.
    pub fn index(&self) -> u32 {
        self.index
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.layer.letter() == 'L' {
            write!(f, "L{}:{}", self.layer.0, self.index)
        } else {
            write!(f, "{}{}", self.layer.letter(), self.index)
        }
    }
}

impl FromStr for NodeId {
    type Err = NodeIdParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || NodeIdParseError(s.to_owned());
        let mut chars = s.chars();
        let layer = match chars.next().ok_or_else(err)? {
            'B' => LayerId::BUILDING,
            'S' => LayerId::STORIES,
            'R' => LayerId::ROOMS,
            'C' => LayerId::CONSTRUCTIONS,
            'O' => LayerId::ENTITIES,
            'L' => {
                let (l, i) = chars.as_str().split_once(':').ok_or_else(err)?;
                let layer = LayerId(l.parse().map_err(|_| err())?);
                return Ok(NodeId::new(layer, i.parse().map_err(|_| err())?));
            }
            _ => return Err(err()),
        };
        Ok(NodeId::new(layer, chars.as_str().parse().map_err(|_| err())?))
    }
}

impl serde::Serialize for NodeId {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for NodeId {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip() {
        let mut n = 0;
        for layer in
            [LayerId::BUILDING, LayerId::STORIES, LayerId::ROOMS, LayerId::CONSTRUCTIONS, LayerId::ENTITIES, LayerId(9)]
        {
            for index in [0, 7, 12_345] {
                let id = NodeId::new(layer, index);
                assert_eq!(id.to_string().parse::<NodeId>().unwrap(), id);
                n += 1;
            }
        }
        assert_eq!(n, 18);
        assert_eq!(NodeId::new(LayerId::ENTITIES, 12).to_string(), "O12");
        assert_eq!(NodeId::new(LayerId(7), 1).to_string(), "L7:1");
        for bad in ["", "X1", "R", "R-1", "Rx", "L7", "L:1"] {
            assert!(bad.parse::<NodeId>().is_err(), "{bad}");
        }
    }
}
