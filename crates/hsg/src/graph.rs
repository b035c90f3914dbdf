//! The scene graph: layers by id, vertices and edges in generational arenas, a change set.

use std::collections::{BTreeMap, BTreeSet};

use crate::arena::{Arena, Handle};
use crate::attributes::{Attributes, Edge, EdgeKind};
use crate::{HsgError, LayerId, NodeId};

/// Handle of a vertex in the graph's arena (stale after the vertex is removed).
pub type VertexHandle = Handle<Vertex>;
/// Handle of an edge in the graph's arena.
pub type EdgeHandle = Handle<Edge>;

/// What a layer holds; decides which [`Attributes`] variant its vertices carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LayerKind {
    /// The building.
    Building,
    /// Stories.
    Stories,
    /// Rooms, corridors, stairs.
    Rooms,
    /// Walls, floors, ceilings.
    Constructions,
    /// Furniture, persons, animals, agents.
    Entities,
    /// Anything else (street, city, places, agent poses).
    Generic,
}

/// A layer's description.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayerInfo {
    /// Id.
    pub id: LayerId,
    /// Name ("rooms", "street").
    pub name: String,
    /// Kind.
    pub kind: LayerKind,
    /// Abstraction level: a parent's layer has a smaller level than its child's. The paper's
    /// layers are at 10 (building) … 50 (entities); a street would be at 0, a city at −20.
    pub level: i32,
    /// Whether each vertex of the layer may have at most one parent (rooms have one story;
    /// constructions may have several rooms: the C3/C4/C6/C7 rule).
    pub single_parent: bool,
}

impl LayerInfo {
    /// The five layers of the paper (Fig. 9).
    pub fn paper_layers() -> [LayerInfo; 5] {
        let l = |id, name: &str, kind, level, single_parent| LayerInfo {
            id,
            name: name.to_owned(),
            kind,
            level,
            single_parent,
        };
        [
            l(LayerId::BUILDING, "building", LayerKind::Building, 10, true),
            l(LayerId::STORIES, "stories", LayerKind::Stories, 20, true),
            l(LayerId::ROOMS, "rooms", LayerKind::Rooms, 30, true),
            l(LayerId::CONSTRUCTIONS, "constructions", LayerKind::Constructions, 40, false),
            l(LayerId::ENTITIES, "entities", LayerKind::Entities, 50, true),
        ]
    }
}

/// A vertex: its id, attributes and incident edges by neighbour.
#[derive(Debug, Clone, PartialEq)]
pub struct Vertex {
    id: NodeId,
    /// The attributes.
    pub attributes: Attributes,
    parents: BTreeSet<NodeId>,
    children: BTreeSet<NodeId>,
    siblings: BTreeSet<NodeId>,
}

impl Vertex {
    /// The id.
    pub fn id(&self) -> NodeId {
        self.id
    }
    /// Parents (vertices of more abstract layers), sorted.
    pub fn parents(&self) -> &BTreeSet<NodeId> {
        &self.parents
    }
    /// Children, sorted.
    pub fn children(&self) -> &BTreeSet<NodeId> {
        &self.children
    }
    /// Vertices of the same layer with a relation edge, sorted.
    pub fn siblings(&self) -> &BTreeSet<NodeId> {
        &self.siblings
    }
}

#[derive(Debug, Clone)]
struct Layer {
    info: LayerInfo,
    vertices: BTreeMap<u32, VertexHandle>,
    next_index: u32,
}

/// An unordered pair of vertices: the key of an edge (one edge per pair, as in Spark-DSG).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct EdgeKey(NodeId, NodeId);

impl EdgeKey {
    /// The key of the edge between a and b, in either order.
    pub fn new(a: NodeId, b: NodeId) -> Self {
        if a <= b { EdgeKey(a, b) } else { EdgeKey(b, a) }
    }
    /// The smaller id.
    pub fn first(&self) -> NodeId {
        self.0
    }
    /// The larger id.
    pub fn second(&self) -> NodeId {
        self.1
    }
}

/// What changed since the last [`SceneGraph::drain_changes`]. Something added and removed
/// within one window is in neither list; something added and updated is only "added".
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ChangeSet {
    /// Layers inserted.
    pub layers_added: BTreeSet<LayerId>,
    /// Layers removed.
    pub layers_removed: BTreeSet<LayerId>,
    /// Vertices inserted.
    pub vertices_added: BTreeSet<NodeId>,
    /// Vertices whose attributes changed.
    pub vertices_updated: BTreeSet<NodeId>,
    /// Vertices removed.
    pub vertices_removed: BTreeSet<NodeId>,
    /// Edges inserted.
    pub edges_added: BTreeSet<EdgeKey>,
    /// Edges whose kind, weight or time changed.
    pub edges_updated: BTreeSet<EdgeKey>,
    /// Edges removed.
    pub edges_removed: BTreeSet<EdgeKey>,
}

impl ChangeSet {
    /// Whether nothing changed.
    pub fn is_empty(&self) -> bool {
        self.layers_added.is_empty()
            && self.layers_removed.is_empty()
            && self.vertices_added.is_empty()
            && self.vertices_updated.is_empty()
            && self.vertices_removed.is_empty()
            && self.edges_added.is_empty()
            && self.edges_updated.is_empty()
            && self.edges_removed.is_empty()
    }

    fn vertex_added(&mut self, id: NodeId) {
        if !self.vertices_removed.remove(&id) {
            self.vertices_added.insert(id);
        } else {
            // Removed then re-inserted under the same id: the consumer sees an update.
            self.vertices_updated.insert(id);
        }
    }
    fn vertex_updated(&mut self, id: NodeId) {
        if !self.vertices_added.contains(&id) {
            self.vertices_updated.insert(id);
        }
    }
    fn vertex_removed(&mut self, id: NodeId) {
        self.vertices_updated.remove(&id);
        if !self.vertices_added.remove(&id) {
            self.vertices_removed.insert(id);
        }
    }
    fn edge_added(&mut self, k: EdgeKey) {
        if !self.edges_removed.remove(&k) {
            self.edges_added.insert(k);
        } else {
            self.edges_updated.insert(k);
        }
    }
    fn edge_updated(&mut self, k: EdgeKey) {
        if !self.edges_added.contains(&k) {
            self.edges_updated.insert(k);
        }
    }
    fn edge_removed(&mut self, k: EdgeKey) {
        self.edges_updated.remove(&k);
        if !self.edges_added.remove(&k) {
            self.edges_removed.insert(k);
        }
    }
}

/// The hierarchical scene graph.
///
/// Invariants: every edge's endpoints exist; a parent edge joins a layer to one of higher level;
/// a relation edge stays within one layer; a vertex of a `single_parent` layer has at most one
/// parent; vertex ids are never reused within a layer. Iteration is sorted by id.
#[derive(Debug, Clone)]
pub struct SceneGraph {
    layers: BTreeMap<LayerId, Layer>,
    vertices: Arena<Vertex>,
    edges: Arena<Edge>,
    edge_index: BTreeMap<EdgeKey, EdgeHandle>,
    changes: ChangeSet,
}

impl Default for SceneGraph {
    fn default() -> Self {
        Self::new()
    }
}

impl SceneGraph {
    /// A graph with the paper's five layers and no vertices.
    pub fn new() -> Self {
        let mut g = Self::without_layers();
        for info in LayerInfo::paper_layers() {
            g.layers.insert(info.id, Layer { info, vertices: BTreeMap::new(), next_index: 0 });
        }
        g
    }

    /// A graph with no layers at all.
    pub fn without_layers() -> Self {
        SceneGraph {
            layers: BTreeMap::new(),
            vertices: Arena::new(),
            edges: Arena::new(),
            edge_index: BTreeMap::new(),
            changes: ChangeSet::default(),
        }
    }

    // ---- layers ----

    /// Inserts a layer (a street above the building, say).
    pub fn insert_layer(&mut self, info: LayerInfo) -> Result<(), HsgError> {
        if self.layers.contains_key(&info.id) {
            return Err(HsgError::LayerExists(info.id));
        }
        self.changes.layers_removed.remove(&info.id);
        self.changes.layers_added.insert(info.id);
        self.layers.insert(info.id, Layer { info, vertices: BTreeMap::new(), next_index: 0 });
        Ok(())
    }

    /// Removes a layer with all its vertices and their edges; returns the removed vertices.
    pub fn remove_layer(&mut self, id: LayerId) -> Result<Vec<Vertex>, HsgError> {
        let ids: Vec<NodeId> = self.layer_vertex_ids(id)?.collect();
        let mut removed = Vec::with_capacity(ids.len());
        for v in ids {
            removed.push(self.remove_vertex(v)?);
        }
        self.layers.remove(&id);
        if !self.changes.layers_added.remove(&id) {
            self.changes.layers_removed.insert(id);
        }
        Ok(removed)
    }

    /// A layer's description.
    pub fn layer(&self, id: LayerId) -> Option<&LayerInfo> {
        self.layers.get(&id).map(|l| &l.info)
    }

    /// Every layer, sorted by id.
    pub fn layers(&self) -> impl Iterator<Item = &LayerInfo> {
        self.layers.values().map(|l| &l.info)
    }

    /// The first layer of a kind (lowest id).
    pub fn layer_of_kind(&self, kind: LayerKind) -> Option<LayerId> {
        self.layers.values().find(|l| l.info.kind == kind).map(|l| l.info.id)
    }

    /// Ids of a layer's vertices, sorted.
    pub fn layer_vertex_ids(&self, id: LayerId) -> Result<impl Iterator<Item = NodeId> + '_, HsgError> {
        let layer = self.layers.get(&id).ok_or(HsgError::UnknownLayer(id))?;
        Ok(layer.vertices.keys().map(move |&i| NodeId::new(id, i)))
    }

    /// A layer's vertices, sorted by id (empty for an unknown layer).
    pub fn layer_vertices(&self, id: LayerId) -> impl Iterator<Item = &Vertex> + '_ {
        self.layers.get(&id).into_iter().flat_map(|l| l.vertices.values().filter_map(|&h| self.vertices.get(h)))
    }

    // ---- vertices ----

    /// Adds a vertex under the layer's next free index.
    pub fn add_vertex(&mut self, layer: LayerId, attributes: Attributes) -> Result<NodeId, HsgError> {
        let next = self.layers.get(&layer).ok_or(HsgError::UnknownLayer(layer))?.next_index;
        let id = NodeId::new(layer, next);
        self.insert_vertex(id, attributes)?;
        Ok(id)
    }

    /// Inserts a vertex under a given id (for importers); later `add_vertex` calls continue above it.
    pub fn insert_vertex(&mut self, id: NodeId, attributes: Attributes) -> Result<VertexHandle, HsgError> {
        attributes.validate().map_err(|e| HsgError::Vertex { id, why: Box::new(e) })?;
        let layer = self.layers.get_mut(&id.layer()).ok_or(HsgError::UnknownLayer(id.layer()))?;
        if attributes.layer_kind() != layer.info.kind {
            return Err(HsgError::WrongAttributes { id, layer: layer.info.kind, got: attributes.layer_kind() });
        }
        if layer.vertices.contains_key(&id.index()) {
            return Err(HsgError::VertexExists(id));
        }
        let h = self.vertices.insert(Vertex {
            id,
            attributes,
            parents: BTreeSet::new(),
            children: BTreeSet::new(),
            siblings: BTreeSet::new(),
        });
        layer.vertices.insert(id.index(), h);
        layer.next_index = layer.next_index.max(id.index().saturating_add(1));
        self.changes.vertex_added(id);
        Ok(h)
    }

    /// The arena handle of a vertex.
    pub fn handle(&self, id: NodeId) -> Option<VertexHandle> {
        self.layers.get(&id.layer())?.vertices.get(&id.index()).copied()
    }

    /// A vertex by id.
    pub fn vertex(&self, id: NodeId) -> Option<&Vertex> {
        self.vertices.get(self.handle(id)?)
    }

    /// A vertex by handle (`None` once it was removed).
    pub fn vertex_by_handle(&self, h: VertexHandle) -> Option<&Vertex> {
        self.vertices.get(h)
    }

    /// A vertex's attributes.
    pub fn attributes(&self, id: NodeId) -> Option<&Attributes> {
        self.vertex(id).map(|v| &v.attributes)
    }

    /// Mutable access to a vertex's attributes; the vertex is marked updated. The new attributes
    /// must stay of the layer's kind and valid (checked; on failure the old ones are kept).
    pub fn update_vertex(&mut self, id: NodeId, f: impl FnOnce(&mut Attributes)) -> Result<(), HsgError> {
        let h = self.handle(id).ok_or(HsgError::UnknownVertex(id))?;
        let v = self.vertices.get_mut(h).ok_or(HsgError::UnknownVertex(id))?;
        let mut attrs = v.attributes.clone();
        f(&mut attrs);
        if attrs.layer_kind() != v.attributes.layer_kind() {
            return Err(HsgError::WrongAttributes { id, layer: v.attributes.layer_kind(), got: attrs.layer_kind() });
        }
        attrs.validate().map_err(|e| HsgError::Vertex { id, why: Box::new(e) })?;
        if attrs != v.attributes {
            v.attributes = attrs;
            self.changes.vertex_updated(id);
        }
        Ok(())
    }

    /// Moves every vertex's geometry by `yaw_rad` about z, then `translation_m`
    /// ([`Attributes::move_by_yaw`]): a graph built in an odometry frame, taken into the world
    /// frame by the estimator's `world_from_odom`. Each vertex is marked updated.
    pub fn move_by_yaw(&mut self, yaw_rad: f64, translation_m: &nalgebra::Vector3<f64>) -> Result<(), HsgError> {
        let ids: Vec<NodeId> = self.vertices().map(|v| v.id).collect();
        for id in ids {
            self.update_vertex(id, |a| a.move_by_yaw(yaw_rad, translation_m))?;
        }
        Ok(())
    }

    /// Removes a vertex and every edge touching it (no dangling edges).
    pub fn remove_vertex(&mut self, id: NodeId) -> Result<Vertex, HsgError> {
        let h = self.handle(id).ok_or(HsgError::UnknownVertex(id))?;
        let neighbours: Vec<NodeId> = match self.vertices.get(h) {
            Some(v) => v.parents.iter().chain(&v.children).chain(&v.siblings).copied().collect(),
            None => return Err(HsgError::UnknownVertex(id)),
        };
        for n in neighbours {
            self.remove_edge(id, n)?;
        }
        if let Some(layer) = self.layers.get_mut(&id.layer()) {
            layer.vertices.remove(&id.index());
        }
        let v = self.vertices.remove(h).ok_or(HsgError::UnknownVertex(id))?;
        self.changes.vertex_removed(id);
        Ok(v)
    }

    /// Number of vertices.
    pub fn num_vertices(&self) -> usize {
        self.vertices.len()
    }

    /// Every vertex, sorted by id (layer, then index).
    pub fn vertices(&self) -> impl Iterator<Item = &Vertex> + '_ {
        self.layers.keys().flat_map(|&l| self.layer_vertices(l))
    }

    // ---- edges ----

    /// Adds a parent → child edge (or refreshes its time).
    pub fn add_parent(&mut self, parent: NodeId, child: NodeId, last_seen: chiro_types::Stamp) -> Result<(), HsgError> {
        self.insert_edge(Edge { source: parent, target: child, kind: EdgeKind::Parent, weight: None, last_seen })
            .map(|_| ())
    }

    /// Adds a relation within a layer (or updates it).
    pub fn add_relation(
        &mut self,
        source: NodeId,
        target: NodeId,
        kind: EdgeKind,
        weight: Option<f64>,
        last_seen: chiro_types::Stamp,
    ) -> Result<(), HsgError> {
        self.insert_edge(Edge { source, target, kind, weight, last_seen }).map(|_| ())
    }

    /// Inserts an edge, checking the layer rules; an edge already between the pair is replaced
    /// (and reported updated) when it differs.
    pub fn insert_edge(&mut self, edge: Edge) -> Result<EdgeHandle, HsgError> {
        let (s, t) = (edge.source, edge.target);
        if s == t {
            return Err(HsgError::SelfEdge(s));
        }
        if let Some(w) = edge.weight
            && !w.is_finite()
        {
            return Err(HsgError::Edge { from: s, to: t, why: "weight is not finite".into() });
        }
        self.vertex(s).ok_or(HsgError::MissingEndpoint { from: s, to: t, missing: s })?;
        let tv = self.vertex(t).ok_or(HsgError::MissingEndpoint { from: s, to: t, missing: t })?;
        let key = EdgeKey::new(s, t);
        let existing = self.edge_index.get(&key).copied();
        let sl = self.layer(s.layer()).ok_or(HsgError::UnknownLayer(s.layer()))?;
        let tl = self.layer(t.layer()).ok_or(HsgError::UnknownLayer(t.layer()))?;
        if edge.kind == EdgeKind::Parent {
            if sl.level >= tl.level {
                return Err(HsgError::Edge {
                    from: s,
                    to: t,
                    why: format!(
                        "a parent's layer must be more abstract (level {} of `{}` is not below level {} of `{}`)",
                        sl.level, sl.name, tl.level, tl.name
                    ),
                });
            }
            let already_parent = tv.parents.contains(&s);
            if tl.single_parent
                && !already_parent
                && let Some(&other) = tv.parents.iter().next()
            {
                return Err(HsgError::SecondParent { child: t, existing: other, new: s });
            }
        } else if s.layer() != t.layer() {
            return Err(HsgError::Edge {
                from: s,
                to: t,
                why: format!("a {:?} relation must stay within one layer", edge.kind),
            });
        }
        if let Some(h) = existing {
            let old = self.edges.get(h).cloned();
            if let Some(old) = old {
                if old == edge {
                    return Ok(h);
                }
                if old.kind.is_inter_layer() != edge.kind.is_inter_layer() || old.source != edge.source {
                    // Re-orient or re-kind: drop and re-add so the adjacency stays right.
                    self.remove_edge(s, t)?;
                } else {
                    if let Some(e) = self.edges.get_mut(h) {
                        *e = edge;
                    }
                    self.changes.edge_updated(key);
                    return Ok(h);
                }
            }
        }
        let kind = edge.kind;
        let h = self.edges.insert(edge);
        self.edge_index.insert(key, h);
        if kind == EdgeKind::Parent {
            self.link(s, |v| &mut v.children, t);
            self.link(t, |v| &mut v.parents, s);
        } else {
            self.link(s, |v| &mut v.siblings, t);
            self.link(t, |v| &mut v.siblings, s);
        }
        self.changes.edge_added(key);
        Ok(h)
    }

    fn link(&mut self, at: NodeId, set: impl FnOnce(&mut Vertex) -> &mut BTreeSet<NodeId>, other: NodeId) {
        if let Some(h) = self.handle(at)
            && let Some(v) = self.vertices.get_mut(h)
        {
            set(v).insert(other);
        }
    }

    /// Removes the edge between a and b (either order); returns it.
    pub fn remove_edge(&mut self, a: NodeId, b: NodeId) -> Result<Edge, HsgError> {
        let key = EdgeKey::new(a, b);
        let h = self.edge_index.remove(&key).ok_or(HsgError::UnknownEdge(a, b))?;
        let e = self.edges.remove(h).ok_or(HsgError::UnknownEdge(a, b))?;
        for (at, other) in [(a, b), (b, a)] {
            if let Some(vh) = self.handle(at)
                && let Some(v) = self.vertices.get_mut(vh)
            {
                v.parents.remove(&other);
                v.children.remove(&other);
                v.siblings.remove(&other);
            }
        }
        self.changes.edge_removed(key);
        Ok(e)
    }

    /// The edge between a and b, in either order.
    pub fn edge(&self, a: NodeId, b: NodeId) -> Option<&Edge> {
        self.edges.get(*self.edge_index.get(&EdgeKey::new(a, b))?)
    }

    /// Every edge, sorted by its (unordered) key.
    pub fn edges(&self) -> impl Iterator<Item = &Edge> + '_ {
        self.edge_index.values().filter_map(|&h| self.edges.get(h))
    }

    /// Number of edges.
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// The parent of a vertex (the smallest id where there are several).
    pub fn parent(&self, id: NodeId) -> Option<NodeId> {
        self.vertex(id)?.parents.iter().next().copied()
    }

    /// Walks up parent edges to the first ancestor in `layer` (itself if it is there).
    pub fn ancestor_in(&self, id: NodeId, layer: LayerId) -> Option<NodeId> {
        let mut cur = id;
        // A chain is at most as long as there are layers (levels strictly decrease upward).
        for _ in 0..=self.layers.len() {
            if cur.layer() == layer {
                return Some(cur);
            }
            cur = self.parent(cur)?;
        }
        None
    }

    /// Every descendant through parent → child edges, sorted (each once).
    pub fn descendants(&self, id: NodeId) -> BTreeSet<NodeId> {
        let mut out = BTreeSet::new();
        let mut stack = vec![id];
        while let Some(v) = stack.pop() {
            if let Some(vx) = self.vertex(v) {
                for &c in &vx.children {
                    if out.insert(c) {
                        stack.push(c);
                    }
                }
            }
        }
        out
    }

    // ---- changes ----

    /// Takes what changed since the last call.
    pub fn drain_changes(&mut self) -> ChangeSet {
        std::mem::take(&mut self.changes)
    }

    /// What changed since the last drain, without taking it.
    pub fn pending_changes(&self) -> &ChangeSet {
        &self.changes
    }

    /// Checks every invariant (for tests and after imports).
    pub fn check_invariants(&self) -> Result<(), HsgError> {
        let broken = |why: String| Err(HsgError::Invariant(why));
        let mut n = 0;
        for layer in self.layers.values() {
            for (&i, &h) in &layer.vertices {
                let Some(v) = self.vertices.get(h) else { return broken(format!("layer slot {i} is stale")) };
                if v.id != NodeId::new(layer.info.id, i) {
                    return broken(format!("vertex {} filed under {}", v.id, NodeId::new(layer.info.id, i)));
                }
                if i >= layer.next_index {
                    return broken(format!("{} is at or above the next index", v.id));
                }
                if layer.info.single_parent && v.parents.len() > 1 {
                    return broken(format!("{} has {} parents", v.id, v.parents.len()));
                }
                for &o in v.parents.iter().chain(&v.children).chain(&v.siblings) {
                    if self.edge(v.id, o).is_none() || self.vertex(o).is_none() {
                        return broken(format!("dangling adjacency {} - {}", v.id, o));
                    }
                }
                n += 1;
            }
        }
        if n != self.vertices.len() {
            return broken(format!("{} vertices in layers, {} in the arena", n, self.vertices.len()));
        }
        for (k, &h) in &self.edge_index {
            let Some(e) = self.edges.get(h) else { return broken(format!("stale edge {}-{}", k.0, k.1)) };
            if EdgeKey::new(e.source, e.target) != *k
                || self.vertex(e.source).is_none()
                || self.vertex(e.target).is_none()
            {
                return broken(format!("dangling edge {}-{}", e.source, e.target));
            }
        }
        if self.edge_index.len() != self.edges.len() {
            return broken("edge index and arena disagree".into());
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::attributes::{Common, RoomKind};
    use chiro_types::{Role, Stamp};
    use nalgebra::Point3;

    fn t(s: i64) -> Stamp {
        Stamp::from_nanos(s * 1_000_000_000)
    }

    /// Fig. 9 in small: two stories, a room on each, the shared slab (ceiling of the lower room,
    /// floor of the upper) connected to both rooms, a wall between two rooms of story 1.
    fn two_story() -> (SceneGraph, [NodeId; 8]) {
        let mut g = SceneGraph::new();
        let b = g.add_vertex(LayerId::BUILDING, Attributes::building(Common::default())).unwrap();
        let s1 = g.add_vertex(LayerId::STORIES, Attributes::story(Common::default(), 0.0, 3.0)).unwrap();
        let s2 = g.add_vertex(LayerId::STORIES, Attributes::story(Common::default(), 3.0, 6.0)).unwrap();
        let r1 = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Room)).unwrap();
        let r2 = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Corridor)).unwrap();
        let r3 = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Room)).unwrap();
        let slab = g
            .add_vertex(LayerId::CONSTRUCTIONS, Attributes::construction(Common::default().with_role(Role::Ceiling)))
            .unwrap();
        let wall = g
            .add_vertex(LayerId::CONSTRUCTIONS, Attributes::construction(Common::default().with_role(Role::Wall)))
            .unwrap();
        for (p, c) in [(b, s1), (b, s2), (s1, r1), (s1, r2), (s2, r3), (r1, slab), (r3, slab), (r1, wall), (r2, wall)] {
            g.add_parent(p, c, t(1)).unwrap();
        }
        (g, [b, s1, s2, r1, r2, r3, slab, wall])
    }

    /// A graph moved by 90° about z and (10, -2, 1.5) m: positions, boxes, story heights and
    /// tracks move; the structure does not.
    #[test]
    fn move_by_yaw_moves_geometry_only() {
        use crate::attributes::Aabb;
        let (mut g, [_, s1, _, r1, ..]) = two_story();
        g.update_vertex(r1, |a| {
            let c = a.common_mut();
            c.position = Point3::new(1.0, 2.0, 0.5);
            c.bbox = Some(Aabb::from_corners(Point3::new(0.0, 0.0, 0.0), Point3::new(2.0, 4.0, 3.0)));
        })
        .unwrap();
        let person = g
            .add_vertex(
                LayerId::ENTITIES,
                Attributes::entity(Common::at(Point3::new(1.0, 0.0, 0.0)).with_role(Role::Person)),
            )
            .unwrap();
        g.update_vertex(person, |a| {
            if let Attributes::Entity { track: Some(tr), .. } = a {
                tr.push(t(1), Point3::new(1.0, 0.0, 0.0)).unwrap();
            }
        })
        .unwrap();
        let edges = g.num_edges();
        let d = nalgebra::Vector3::new(10.0, -2.0, 1.5);
        g.move_by_yaw(std::f64::consts::FRAC_PI_2, &d).unwrap();
        let close = |a: Point3<f64>, b: Point3<f64>| (a - b).norm() < 1e-12;
        let room = g.attributes(r1).unwrap().common();
        assert!(close(room.position, Point3::new(8.0, -1.0, 2.0)), "{:?}", room.position);
        let b = room.bbox.unwrap();
        assert!(close(b.min, Point3::new(6.0, -2.0, 1.5)) && close(b.max, Point3::new(10.0, 0.0, 4.5)), "{b:?}");
        assert!(
            matches!(g.attributes(s1), Some(Attributes::Story { floor_z_m, ceiling_z_m, .. }) if *floor_z_m == 1.5 && *ceiling_z_m == 4.5)
        );
        let Some(Attributes::Entity { track: Some(tr), .. }) = g.attributes(person) else { panic!("no track") };
        assert!(close(tr.samples()[0].position, Point3::new(10.0, -1.0, 1.5)));
        assert_eq!(g.num_edges(), edges);
        g.check_invariants().unwrap();
    }

    #[test]
    fn shared_slab_and_wall_connect_to_both_rooms() {
        let (g, [_, _, _, r1, r2, r3, slab, wall]) = two_story();
        assert_eq!(g.vertex(slab).unwrap().parents().iter().copied().collect::<Vec<_>>(), [r1, r3]);
        assert_eq!(g.vertex(wall).unwrap().parents().iter().copied().collect::<Vec<_>>(), [r1, r2]);
        g.check_invariants().unwrap();
    }

    #[test]
    fn one_parent_where_the_layer_demands_it() {
        let (mut g, [_, s1, s2, r1, ..]) = two_story();
        assert_eq!(g.parent(r1), Some(s1));
        let e = g.add_parent(s2, r1, t(2)).unwrap_err();
        assert!(
            matches!(e, HsgError::SecondParent { child, existing, new } if child == r1 && existing == s1 && new == s2)
        );
        // Refreshing the existing parent is fine and is an update.
        g.drain_changes();
        g.add_parent(s1, r1, t(5)).unwrap();
        assert_eq!(g.edge(s1, r1).unwrap().last_seen, t(5));
        assert_eq!(g.drain_changes().edges_updated.len(), 1);
    }

    #[test]
    fn layer_rules_for_edges() {
        let (mut g, [b, s1, _, r1, r2, ..]) = two_story();
        assert!(matches!(g.add_parent(r1, s1, t(1)), Err(HsgError::Edge { .. })), "upside-down parent edge");
        assert!(g.add_relation(b, r1, EdgeKind::NextTo, None, t(1)).is_err(), "relation across layers");
        assert!(matches!(g.add_relation(r1, r1, EdgeKind::NextTo, None, t(1)), Err(HsgError::SelfEdge(_))));
        let ghost = NodeId::new(LayerId::ROOMS, 99);
        assert!(
            matches!(g.add_relation(r1, ghost, EdgeKind::NextTo, None, t(1)), Err(HsgError::MissingEndpoint { missing, .. }) if missing == ghost)
        );
        assert!(g.add_relation(r1, r2, EdgeKind::Distance, Some(f64::NAN), t(1)).is_err());
        g.add_relation(r1, r2, EdgeKind::Connected, Some(2.0), t(1)).unwrap();
        assert_eq!(g.vertex(r2).unwrap().siblings().iter().next(), Some(&r1));
        let wrong = g.add_vertex(LayerId::ROOMS, Attributes::building(Common::default()));
        assert!(matches!(wrong, Err(HsgError::WrongAttributes { .. })));
        g.check_invariants().unwrap();
    }

    #[test]
    fn removing_vertices_and_layers_leaves_no_dangling_edges() {
        let (mut g, [b, s1, _, r1, r2, _, slab, wall]) = two_story();
        g.add_relation(r1, r2, EdgeKind::Connected, None, t(1)).unwrap();
        let edges_before = g.num_edges();
        let h_r1 = g.handle(r1).unwrap();
        g.remove_vertex(r1).unwrap();
        assert!(g.vertex_by_handle(h_r1).is_none(), "stale handle");
        assert_eq!(g.num_edges(), edges_before - 4, "story, slab, wall, r2 edges go with r1");
        assert!(g.edge(s1, r1).is_none() && g.edge(r1, slab).is_none() && g.edge(r1, wall).is_none());
        g.check_invariants().unwrap();
        // Ids are never reused, even after a removal.
        let r4 = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Room)).unwrap();
        assert_eq!(r4.to_string(), "R3");
        // Discarding a whole layer.
        let removed = g.remove_layer(LayerId::CONSTRUCTIONS).unwrap();
        assert_eq!(removed.len(), 2);
        assert!(g.layer(LayerId::CONSTRUCTIONS).is_none());
        g.check_invariants().unwrap();
        assert!(g.vertex(b).is_some());
    }

    #[test]
    fn layers_can_be_inserted_above_the_building() {
        let (mut g, [b, ..]) = two_story();
        let street = LayerId(6);
        g.insert_layer(LayerInfo {
            id: street,
            name: "street".into(),
            kind: LayerKind::Generic,
            level: 0,
            single_parent: true,
        })
        .unwrap();
        assert!(matches!(g.insert_layer(g.layer(street).unwrap().clone()), Err(HsgError::LayerExists(_))));
        let st = g.add_vertex(street, Attributes::generic(Common::default().named("Main St"))).unwrap();
        g.add_parent(st, b, t(1)).unwrap();
        assert_eq!(st.to_string(), "L6:0");
        assert_eq!(g.ancestor_in(NodeId::new(LayerId::ROOMS, 0), street), Some(st));
        g.check_invariants().unwrap();
    }

    #[test]
    fn change_set_is_drained_and_coalesced() {
        let mut g = SceneGraph::new();
        let r = g.add_vertex(LayerId::ROOMS, Attributes::room(Common::default(), RoomKind::Room)).unwrap();
        let c = g.drain_changes();
        assert_eq!(c.vertices_added.iter().copied().collect::<Vec<_>>(), [r]);
        assert!(g.drain_changes().is_empty());
        g.update_vertex(r, |a| a.common_mut().name = "kitchen".into()).unwrap();
        g.update_vertex(r, |a| a.common_mut().name = "kitchen".into()).unwrap();
        let o = g.add_vertex(LayerId::ENTITIES, Attributes::entity(Common::default())).unwrap();
        g.add_parent(r, o, t(1)).unwrap();
        g.remove_vertex(o).unwrap();
        let c = g.drain_changes();
        assert_eq!(c.vertices_updated.iter().copied().collect::<Vec<_>>(), [r]);
        assert!(c.vertices_added.is_empty() && c.vertices_removed.is_empty(), "added and removed in one window");
        assert!(c.edges_added.is_empty() && c.edges_removed.is_empty());
        // A bad update is refused and changes nothing.
        assert!(g.update_vertex(r, |a| a.common_mut().position.x = f64::NAN).is_err());
        assert!(g.update_vertex(r, |a| *a = Attributes::building(Common::default())).is_err());
        assert!(g.drain_changes().is_empty());
        g.remove_vertex(r).unwrap();
        assert_eq!(g.drain_changes().vertices_removed.len(), 1);
    }

    #[test]
    fn vertex_footprint() {
        let (v, a, e) = (size_of::<Vertex>(), size_of::<Attributes>(), size_of::<Edge>());
        eprintln!("size_of: Vertex {v} B, Attributes {a} B, Edge {e} B, handle {} B", size_of::<VertexHandle>());
        assert!(v < 512 && e <= 64, "a vertex or edge grew: {v} B / {e} B");
    }

    #[test]
    fn iteration_is_sorted_and_deterministic() {
        use rand::SeedableRng;
        use rand::seq::SliceRandom;
        let mut orders = Vec::new();
        for seed in 0..3u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut g = SceneGraph::new();
            let mut ids: Vec<u32> = (0..50).collect();
            ids.shuffle(&mut rng);
            for &i in &ids {
                let a = Attributes::entity(Common::at(Point3::new(f64::from(i), 0.0, 0.0)));
                g.insert_vertex(NodeId::new(LayerId::ENTITIES, i), a).unwrap();
            }
            for &i in &ids {
                if i > 0 {
                    let (a, b) = (NodeId::new(LayerId::ENTITIES, i), NodeId::new(LayerId::ENTITIES, i - 1));
                    g.add_relation(a, b, EdgeKind::NextTo, None, t(1)).unwrap();
                }
            }
            let vs: Vec<NodeId> = g.vertices().map(Vertex::id).collect();
            let es: Vec<(NodeId, NodeId)> = g.edges().map(|e| (e.source, e.target)).collect();
            assert!(vs.windows(2).all(|w| w[0] < w[1]));
            assert_eq!(vs.len(), 50);
            orders.push((vs, es));
        }
        assert!(orders.windows(2).all(|w| w[0] == w[1]));
    }
}
