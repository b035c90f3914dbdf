//! The hierarchical scene graph (paper section 5.1): building → stories → rooms / corridors /
//! stairs → constructions (walls, floors, ceilings) → entities (furniture, agents, pets,
//! persons), built incrementally from the semantic TSDF.
//!
//! Built so far: the layer vocabulary and typed vertex ids, readable as `R3` or `O12`.
//!
//! ```
//! use chiro_hsg::{LayerId, NodeId};
//! let id: NodeId = "R3".parse().unwrap();
//! assert_eq!(id.layer(), LayerId::ROOMS);
//! assert_eq!(id.to_string(), "R3");
//! ```
#![warn(missing_docs)]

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

/// A vertex id: its layer and its index within the layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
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

#[cfg(test)]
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
