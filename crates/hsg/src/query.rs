//! Queries: where a point or a vertex is, what is in a room at a time, paths through the room
//! graph, relations, discarding time-varying vertices with their mesh blocks (Figs. 14–15).

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use chiro_tsdf::BlockIndex;
use chiro_types::{Role, Stamp};
use nalgebra::Point3;

use crate::{Attributes, EdgeKind, HsgError, LayerId, LayerKind, NodeId, SceneGraph, Vertex};

/// What [`SceneGraph::discard_where`] took out.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Discarded {
    /// The removed vertices, sorted.
    pub vertices: Vec<NodeId>,
    /// The mesh blocks they owned: the mesher drops these so that their surfaces disappear.
    pub mesh_blocks: BTreeSet<BlockIndex>,
}

impl SceneGraph {
    fn rooms_layer(&self) -> Option<LayerId> {
        self.layer_of_kind(LayerKind::Rooms)
    }

    /// The room whose bounding box holds the point; where boxes overlap, the smallest box
    /// (then the smallest id). Rooms without a box are not candidates.
    pub fn room_of_point(&self, p: &Point3<f64>) -> Option<NodeId> {
        let rooms = self.rooms_layer()?;
        let mut best: Option<(f64, NodeId)> = None;
        for v in self.layer_vertices(rooms) {
            if let Some(b) = &v.attributes.common().bbox
                && b.contains(p)
            {
                let vol = b.volume_m3();
                if best.is_none_or(|(bv, _)| vol < bv) {
                    best = Some((vol, v.id()));
                }
            }
        }
        best.map(|(_, id)| id)
    }

    /// The story of a point: that of its room, else the story whose floor–ceiling span holds
    /// its height (and whose box, if any, holds it in x and y).
    pub fn story_of_point(&self, p: &Point3<f64>) -> Option<NodeId> {
        let stories = self.layer_of_kind(LayerKind::Stories)?;
        if let Some(room) = self.room_of_point(p)
            && let Some(s) = self.ancestor_in(room, stories)
        {
            return Some(s);
        }
        self.layer_vertices(stories).find_map(|v| match &v.attributes {
            Attributes::Story { common, floor_z_m, ceiling_z_m } => {
                let in_xy = common.bbox.is_none_or(|b| b.contains_xy(p));
                (p.z >= *floor_z_m && p.z < *ceiling_z_m && in_xy).then_some(v.id())
            }
            _ => None,
        })
    }

    /// The room a vertex is in: its ancestor in the room layer, else (a vertex with no room
    /// ancestor, or a time-varying one, which moves) the room of its position.
    pub fn room_of(&self, id: NodeId) -> Option<NodeId> {
        let rooms = self.rooms_layer()?;
        let attrs = self.attributes(id)?;
        if !attrs.is_time_varying()
            && let Some(r) = self.ancestor_in(id, rooms)
        {
            return Some(r);
        }
        let p = attrs.track().and_then(|t| t.samples().last()).map(|s| s.position).unwrap_or(attrs.common().position);
        self.room_of_point(&p)
    }

    /// The story a vertex is on (through its room where it has one).
    pub fn story_of(&self, id: NodeId) -> Option<NodeId> {
        let stories = self.layer_of_kind(LayerKind::Stories)?;
        if let Some(s) = self.ancestor_in(id, stories) {
            return Some(s);
        }
        if let Some(r) = self.room_of(id)
            && let Some(s) = self.ancestor_in(r, stories)
        {
            return Some(s);
        }
        self.story_of_point(&self.attributes(id)?.common().position)
    }

    /// Where a vertex was at `t`: its track for a time-varying vertex, its position otherwise.
    pub fn position_at(&self, id: NodeId, t: Stamp) -> Option<Point3<f64>> {
        let a = self.attributes(id)?;
        a.track().and_then(|tr| tr.position_at(t)).or(Some(a.common().position))
    }

    /// Entities in a room at time `t`, sorted: static ones seen by `t` whose room is this one,
    /// time-varying ones seen over an interval holding `t` whose tracked position then is in it.
    pub fn entities_in_room_at(&self, room: NodeId, t: Stamp) -> Vec<NodeId> {
        let Some(entities) = self.layer_of_kind(LayerKind::Entities) else { return Vec::new() };
        self.layer_vertices(entities)
            .filter(|v| {
                let a = &v.attributes;
                let c = a.common();
                if a.is_time_varying() {
                    c.first_seen <= t
                        && t <= c.last_seen
                        && self.position_at(v.id(), t).is_some_and(|p| self.room_of_point(&p) == Some(room))
                } else {
                    c.first_seen <= t && self.room_of(v.id()) == Some(room)
                }
            })
            .map(Vertex::id)
            .collect()
    }

    /// The mesh blocks of a room: its own and those of every vertex below it (constructions,
    /// entities).
    pub fn room_mesh_blocks(&self, room: NodeId) -> BTreeSet<BlockIndex> {
        let mut out = BTreeSet::new();
        for id in std::iter::once(room).chain(self.descendants(room)) {
            if let Some(a) = self.attributes(id) {
                out.extend(a.common().mesh_blocks.iter().copied());
            }
        }
        out
    }

    /// The shortest path of rooms (fewest hops over relation edges between rooms) from the room
    /// of `from` to the room of `to`, both ends included; `None` where either has no room or
    /// no path exists. Ties are broken by id, so the answer is deterministic.
    pub fn room_path(&self, from: NodeId, to: NodeId) -> Option<Vec<NodeId>> {
        let rooms = self.rooms_layer()?;
        let room = |id: NodeId| if id.layer() == rooms { self.vertex(id).map(Vertex::id) } else { self.room_of(id) };
        let (a, b) = (room(from)?, room(to)?);
        let mut prev: BTreeMap<NodeId, NodeId> = BTreeMap::new();
        let mut queue = VecDeque::from([a]);
        prev.insert(a, a);
        while let Some(r) = queue.pop_front() {
            if r == b {
                let mut path = vec![b];
                let mut cur = b;
                while cur != a {
                    cur = *prev.get(&cur)?;
                    path.push(cur);
                }
                path.reverse();
                return Some(path);
            }
            for &n in self.vertex(r)?.siblings() {
                if let std::collections::btree_map::Entry::Vacant(e) = prev.entry(n) {
                    e.insert(r);
                    queue.push_back(n);
                }
            }
        }
        None
    }

    /// What is on a vertex ("what is on the table"): sources of `on` edges targeting it, sorted.
    pub fn on(&self, id: NodeId) -> Vec<NodeId> {
        let Some(v) = self.vertex(id) else { return Vec::new() };
        v.siblings()
            .iter()
            .copied()
            .filter(|&s| self.edge(s, id).is_some_and(|e| e.kind == EdgeKind::On && e.target == id))
            .collect()
    }

    /// Vertices within `radius_m` of a point, optionally of one role, nearest first (then by id).
    pub fn within_radius(&self, center: &Point3<f64>, radius_m: f64, role: Option<Role>) -> Vec<(NodeId, f64)> {
        let mut out: Vec<(NodeId, f64)> = self
            .vertices()
            .filter(|v| role.is_none_or(|r| v.attributes.common().role == Some(r)))
            .map(|v| (v.id(), (v.attributes.common().position - center).norm()))
            .filter(|(_, d)| *d <= radius_m)
            .collect();
        out.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        out
    }

    /// Vertices of a layer whose name or class is `name` (case-insensitive), sorted.
    pub fn find_named(&self, layer: LayerId, name: &str) -> Vec<NodeId> {
        self.layer_vertices(layer)
            .filter(|v| {
                let c = v.attributes.common();
                c.name.eq_ignore_ascii_case(name) || c.class.eq_ignore_ascii_case(name)
            })
            .map(Vertex::id)
            .collect()
    }

    /// Removes every vertex the predicate selects, with its edges; returns them and the mesh
    /// blocks they owned.
    pub fn discard_where(&mut self, mut pred: impl FnMut(&Vertex) -> bool) -> Result<Discarded, HsgError> {
        let ids: Vec<NodeId> = self.vertices().filter(|v| pred(v)).map(Vertex::id).collect();
        let mut out = Discarded::default();
        for id in ids {
            let v = self.remove_vertex(id)?;
            out.mesh_blocks.extend(v.attributes.common().mesh_blocks.iter().copied());
            out.vertices.push(id);
        }
        Ok(out)
    }

    /// Discards the time-varying vertices (persons, animals, agents) with their mesh blocks:
    /// the paper's "discarding the person vertices from layer 5" (Figs. 14–15).
    pub fn discard_time_varying(&mut self) -> Result<Discarded, HsgError> {
        self.discard_where(|v| v.attributes.is_time_varying())
    }

    /// Discards the vertices of one role with their mesh blocks.
    pub fn discard_role(&mut self, role: Role) -> Result<Discarded, HsgError> {
        self.discard_where(|v| v.attributes.common().role == Some(role))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{Aabb, Common, RoomKind};

    fn s(sec: i64) -> Stamp {
        Stamp::from_nanos(sec * 1_000_000_000)
    }
    fn bx(x0: f64, y0: f64, z0: f64, x1: f64, y1: f64, z1: f64) -> Aabb {
        Aabb::from_corners(Point3::new(x0, y0, z0), Point3::new(x1, y1, z1))
    }

    /// Story 1 (z 0–3): kitchen [0,4]×[0,4], hall [4,6]×[0,4], office [6,10]×[0,4];
    /// story 2 (z 3–6): bedroom [0,10]×[0,4]. Kitchen–hall–office connected; a table with a
    /// laptop on it in the kitchen; a person walking from the kitchen to the office over 10 s.
    fn house() -> (SceneGraph, BTreeMap<&'static str, NodeId>) {
        let mut g = SceneGraph::new();
        let mut n = BTreeMap::new();
        let b = g.add_vertex(LayerId::BUILDING, Attributes::building(Common::default())).unwrap();
        let s1 = g.add_vertex(LayerId::STORIES, Attributes::story(Common::default(), 0.0, 3.0)).unwrap();
        let s2 = g.add_vertex(LayerId::STORIES, Attributes::story(Common::default(), 3.0, 6.0)).unwrap();
        g.add_parent(b, s1, s(0)).unwrap();
        g.add_parent(b, s2, s(0)).unwrap();
        for (name, story, bbox, blocks) in [
            ("kitchen", s1, bx(0.0, 0.0, 0.0, 4.0, 4.0, 3.0), [0, 1]),
            ("hall", s1, bx(4.0, 0.0, 0.0, 6.0, 4.0, 3.0), [2, 3]),
            ("office", s1, bx(6.0, 0.0, 0.0, 10.0, 4.0, 3.0), [4, 5]),
            ("bedroom", s2, bx(0.0, 0.0, 3.0, 10.0, 4.0, 6.0), [6, 7]),
        ] {
            let mut c = Common::at(bbox.center()).with_bbox(bbox).named(name);
            c.mesh_blocks.extend(blocks.map(|i| BlockIndex::new(i, 0, 0)));
            let r = g.add_vertex(LayerId::ROOMS, Attributes::room(c, RoomKind::Room)).unwrap();
            g.add_parent(story, r, s(0)).unwrap();
            n.insert(name, r);
        }
        g.add_relation(n["kitchen"], n["hall"], EdgeKind::Connected, None, s(0)).unwrap();
        g.add_relation(n["hall"], n["office"], EdgeKind::Connected, None, s(0)).unwrap();
        let mut tc = Common::at(Point3::new(2.0, 2.0, 0.4)).named("table").with_role(Role::Furniture).seen(s(1), s(1));
        tc.mesh_blocks.insert(BlockIndex::new(0, 0, 1));
        let table = g.add_vertex(LayerId::ENTITIES, Attributes::entity(tc)).unwrap();
        let lc = Common::at(Point3::new(2.0, 2.0, 0.8)).named("laptop").with_role(Role::Furniture).seen(s(5), s(5));
        let laptop = g.add_vertex(LayerId::ENTITIES, Attributes::entity(lc)).unwrap();
        g.add_parent(n["kitchen"], table, s(1)).unwrap();
        g.add_parent(n["kitchen"], laptop, s(5)).unwrap();
        g.add_relation(laptop, table, EdgeKind::On, None, s(5)).unwrap();
        let mut pc = Common::at(Point3::new(1.0, 2.0, 1.0)).with_role(Role::Person).seen(s(0), s(10));
        pc.mesh_blocks.insert(BlockIndex::new(9, 9, 9));
        pc.mesh_blocks.insert(BlockIndex::new(0, 1, 0));
        let mut a = Attributes::entity(pc);
        if let Attributes::Entity { track: Some(t), .. } = &mut a {
            for k in 0..=10 {
                t.push(s(k), Point3::new(1.0 + 0.8 * k as f64, 2.0, 1.0)).unwrap();
            }
        }
        let person = g.add_vertex(LayerId::ENTITIES, a).unwrap();
        n.insert("table", table);
        n.insert("laptop", laptop);
        n.insert("person", person);
        n.insert("s1", s1);
        n.insert("s2", s2);
        (g, n)
    }

    #[test]
    fn where_is_a_point_or_a_vertex() {
        let (g, n) = house();
        assert_eq!(g.room_of_point(&Point3::new(1.0, 1.0, 1.0)), Some(n["kitchen"]));
        assert_eq!(g.room_of_point(&Point3::new(8.0, 1.0, 4.0)), Some(n["bedroom"]));
        assert_eq!(g.room_of_point(&Point3::new(20.0, 1.0, 1.0)), None);
        assert_eq!(g.story_of_point(&Point3::new(5.0, 1.0, 1.0)), Some(n["s1"]));
        assert_eq!(g.story_of_point(&Point3::new(20.0, 1.0, 4.0)), Some(n["s2"]), "outside every room, by height");
        assert_eq!(g.room_of(n["laptop"]), Some(n["kitchen"]));
        assert_eq!(g.story_of(n["laptop"]), Some(n["s1"]));
        assert_eq!(g.room_of(n["person"]), Some(n["office"]), "last tracked position (9, 2, 1)");
    }

    #[test]
    fn entities_in_a_room_over_time() {
        let (g, n) = house();
        let k = n["kitchen"];
        assert_eq!(g.entities_in_room_at(k, s(0)), vec![n["person"]]);
        assert_eq!(g.entities_in_room_at(k, s(2)), vec![n["table"], n["person"]]);
        // t = 4: person at x = 4.2 (hall); laptop not seen yet.
        assert_eq!(g.entities_in_room_at(k, s(4)), vec![n["table"]]);
        assert_eq!(g.entities_in_room_at(n["hall"], s(4)), vec![n["person"]]);
        assert_eq!(g.entities_in_room_at(k, s(6)), vec![n["table"], n["laptop"]]);
        assert_eq!(g.entities_in_room_at(n["office"], s(9)), vec![n["person"]]);
        assert!(g.entities_in_room_at(n["office"], s(11)).is_empty(), "person no longer seen");
    }

    #[test]
    fn paths_relations_radius() {
        let (g, n) = house();
        assert_eq!(g.room_path(n["laptop"], n["office"]), Some(vec![n["kitchen"], n["hall"], n["office"]]));
        assert_eq!(g.room_path(n["kitchen"], n["kitchen"]), Some(vec![n["kitchen"]]));
        assert_eq!(g.room_path(n["kitchen"], n["bedroom"]), None, "no stairs modelled");
        assert_eq!(g.on(n["table"]), vec![n["laptop"]]);
        assert!(g.on(n["laptop"]).is_empty());
        let near = g.within_radius(&Point3::new(2.0, 2.0, 0.5), 0.5, Some(Role::Furniture));
        assert_eq!(near.iter().map(|x| x.0).collect::<Vec<_>>(), vec![n["table"], n["laptop"]]);
        assert_eq!(g.find_named(LayerId::ROOMS, "Kitchen"), vec![n["kitchen"]]);
        let blocks = g.room_mesh_blocks(n["kitchen"]);
        let want: BTreeSet<_> = [(0, 0, 0), (1, 0, 0), (0, 0, 1)].map(|(x, y, z)| BlockIndex::new(x, y, z)).into();
        assert_eq!(blocks, want);
    }

    #[test]
    fn discarding_persons_takes_their_mesh_blocks() {
        let (mut g, n) = house();
        let before = g.num_vertices();
        g.drain_changes();
        let d = g.discard_time_varying().unwrap();
        assert_eq!(d.vertices, vec![n["person"]]);
        let want: BTreeSet<_> = [BlockIndex::new(0, 1, 0), BlockIndex::new(9, 9, 9)].into();
        assert_eq!(d.mesh_blocks, want);
        assert_eq!(g.num_vertices(), before - 1);
        assert!(g.vertices().all(|v| !v.attributes.is_time_varying()));
        assert_eq!(g.drain_changes().vertices_removed.iter().copied().collect::<Vec<_>>(), vec![n["person"]]);
        g.check_invariants().unwrap();
        assert!(g.discard_time_varying().unwrap().vertices.is_empty());
    }
}
