//! The scene-graph builder: from a semantic volume (occupied voxels with roles, a time-varying
//! layer, an ESDF) to building → stories → rooms → constructions → entities, with stable ids
//! across updates.
//!
//! One [`Builder::update`] re-derives the layers from the volume and reconciles them with what
//! it built before, so ids persist and the graph's change set holds only what really changed:
//!
//! 1. **Stories** from the heights of floor surfaces: a histogram of floor-voxel heights,
//!    neighbouring levels merged, surfaces of at least `min_floor_area_m2` (or of at least
//!    `min_slab_floor_area_m2` when a ceiling of `min_floor_area_m2` lies under them within
//!    `max_slab_m`: a camera looking ahead sees the ceiling below an upper story far better
//!    than its floor); a story spans from its floor to the next story's floor. Matched to
//!    earlier stories by floor height.
//! 2. **Rooms** per story from free space (as Hydra does from its places): over the height band
//!    `band_*_m` above the floor each (x, y) cell takes the largest ESDF value of its column;
//!    cells of at least `room_clearance_m` are seeds, and 4-connected seed components (a door
//!    narrower than twice the clearance separates them) are grown over the remaining free cells
//!    breadth-first; grown regions sharing a boundary of at least `room_merge_contact_m` (no
//!    wall between them: seeds split by furniture) merge. **Corridors** are split from the
//!    halls they open into by shape: seed cells whose run of seed cells across x (or y) is at
//!    most `corridor_max_width_m` less twice the seed clearance, and shorter than their run
//!    along the other axis, form strips (door-sized gaps along a strip closed); a strip at
//!    least `corridor_aspect` times as long as it is wide seeds a [`RoomKind::Corridor`] of its
//!    own, which the contact merge never joins to a non-corridor region (strips along the map's
//!    axes only). Rooms whose grown cells touch are `connected`; a room elongated by
//!    `corridor_aspect` is a corridor too. Matched to earlier rooms by cell overlap.
//!    **Staircases**: stair voxels clustered across step gaps; a cluster climbing from one
//!    story's floor to the next is a [`RoomKind::Stairs`] room (child of the lower story)
//!    `connected` to the rooms of both stories around its footprint.
//! 3. **Constructions**: each wall / door / window voxel takes the rooms found within
//!    `wall_reach_m` along ±x and ±y in its story; voxels with the same role and room set form
//!    one construction, whose parents are those rooms (a wall connects to the rooms it
//!    separates). Each floor / ceiling voxel takes the room below it (story below for a ceiling)
//!    and above it (story above for the slab's floor side), so a slab that is the ceiling of one
//!    room and the floor of the room above is one construction with both rooms as parents (the
//!    paper's C3/C4/C6/C7 rule). Ids are keyed by role and room set.
//! 4. **Entities**: object voxels clustered by 26-connectivity and class label, matched to the
//!    earlier entities by voxel overlap (the largest overlap keeps the id: a split gives the
//!    smaller part a new id, a merge keeps one id and removes the other), else by centroid
//!    distance; parent = the room under the centroid. "on" edges where one rests on another.
//! 5. **Persons, animals, agents** from the time-varying layer (voxels seen within
//!    `dynamic_window_s` of the update): clusters tracked by nearest centroid within
//!    `track_match_m` + `max_speed_mps` × the time since the track's last sample; each match
//!    appends a track sample; parent = the room they are in now. The distance is to the nearer
//!    of the last position and a constant-velocity prediction (velocity from the last two
//!    samples, at most `max_speed_mps`), so a track survives an occlusion; a track unseen for
//!    longer than `track_max_age_s` is discarded, its vertex and mesh blocks with it.
//!
//! Incremental: occupied voxels are cached per TSDF block and re-read only where the block's
//! generation moved ([`SemanticVolume::block_generations`]); free space is cached per ESDF block
//! and story band as column maxima, re-read only where the ESDF block's generation moved
//! ([`SemanticVolume::free_block_generations`]); a story whose free-space masks (free / seed per
//! cell) are what they were keeps its rooms and their cell labelling without segmenting again
//! (the segmentation is a function of the masks alone); construction labels are cached per TSDF
//! block and recomputed only for blocks that changed or lie within `wall_reach_m` of a cell
//! whose room changed; a change of the stories drops the construction cache (a full
//! re-labelling). When the volume's [`SemanticVolume::static_change_stamp`] has not moved,
//! steps 1–4 are skipped. Every cache holds exactly what a full recomputation would give, so
//! the graph after any sequence of updates equals a fresh build on the same map up to ids and
//! time stamps ([`Builder::last_work`] says what an update re-derived). Still global per
//! update: the story histogram, a changed story's room segmentation (its seeds and growth are
//! global over the story), staircase and entity clustering.
//!
//! Every vertex owns the mesh blocks of its voxels, so that discarding the persons discards
//! their meshes. The building vertex `B0` is the root.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::hash::{BuildHasherDefault, Hasher};

use chiro_tsdf::{BlockIndex, VOXELS_PER_SIDE};
use chiro_types::{Role, Stamp};
use nalgebra::Point3;

use crate::volume::{SemanticVolume, Voxel, block_of, voxel_center};
use crate::{Aabb, Attributes, Common, EdgeKey, EdgeKind, HsgError, LayerId, NodeId, RoomKind, SceneGraph};

/// A fast hasher for small integer keys (voxel and cell indices, ids): the builder's maps are
/// keyed by data it computed, not by input an adversary chooses.
#[derive(Debug, Default, Clone, Copy)]
struct FxHasher(u64);

impl Hasher for FxHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            if let Some(d) = b.get_mut(..chunk.len()) {
                d.copy_from_slice(chunk);
            }
            self.write_u64(u64::from_le_bytes(b));
        }
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_u32(&mut self, i: u32) {
        self.write_u64(u64::from(i));
    }
    fn write_i32(&mut self, i: i32) {
        self.write_u64(u64::from(i as u32));
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type FastMap<K, V> = HashMap<K, V, BuildHasherDefault<FxHasher>>;

/// Builder parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BuilderConfig {
    /// A floor surface needs at least this area of floor voxels, m² (2).
    pub min_floor_area_m2: f64,
    /// A floor surface with less area still counts, down to this, m², when it tops a slab whose
    /// underside is seen as a ceiling of `min_floor_area_m2` just below it (0.25).
    pub min_slab_floor_area_m2: f64,
    /// The thickest slab between a ceiling and the floor above it, m (0.6).
    pub max_slab_m: f64,
    /// Floor peaks closer than this merge into one surface, m (0.35).
    pub floor_merge_m: f64,
    /// Stories are at least this tall; a floor peak closer to the one below is ignored, m (1.8).
    pub min_story_height_m: f64,
    /// Bottom of the free-space band above a story's floor, m (0.3).
    pub band_low_m: f64,
    /// Top of the free-space band above a story's floor, m (1.8).
    pub band_high_m: f64,
    /// ESDF value a cell needs to seed a room, m (0.6: doors up to 1.2 m wide separate rooms).
    pub room_clearance_m: f64,
    /// Free-space regions sharing a boundary at least this long merge into one room, m (2:
    /// twice a door).
    pub room_merge_contact_m: f64,
    /// Rooms smaller than this are dropped, m² (1).
    pub min_room_area_m2: f64,
    /// A room longer than this times its width is a corridor (3).
    pub corridor_aspect: f64,
    /// The widest corridor, m (3). A strip of free space at most this wide and at least
    /// `corridor_aspect` times as long is a corridor of its own, split from the hall or room it
    /// opens into.
    pub corridor_max_width_m: f64,
    /// How far a wall voxel looks for the rooms it bounds, m (0.45).
    pub wall_reach_m: f64,
    /// Constructions with fewer voxels are dropped (10).
    pub min_construction_voxels: usize,
    /// Entities with fewer voxels are dropped (8).
    pub min_entity_voxels: usize,
    /// An entity with no voxel overlap keeps its id if its centroid moved less than this, m (0.5).
    pub entity_match_m: f64,
    /// Time-varying clusters with fewer voxels are ignored (5).
    pub min_dynamic_voxels: usize,
    /// A time-varying cluster continues a track whose last position is this close, m (1.5),
    /// plus `max_speed_mps` times the time since the track's last sample.
    pub track_match_m: f64,
    /// Fastest a person, animal or agent moves, m/s (2).
    pub max_speed_mps: f64,
    /// Time-varying voxels last seen longer than this before the update are where a person was,
    /// not where it is: they are ignored, s (1).
    pub dynamic_window_s: f64,
    /// A track not seen for longer than this before an update is discarded, its vertex and
    /// mesh blocks with it, s (30).
    pub track_max_age_s: f64,
    /// Two static entities of one room whose boxes overlap in height and are at most this far
    /// apart in x and y are "next to" each other, m (0.5).
    pub next_to_m: f64,
    /// An entity whose box comes this close to a side of its room's box stands against that
    /// wall; an entity next to it on the side away from the wall is "in front of" it, m (0.4).
    pub against_wall_m: f64,
    /// Time-varying clusters of one role whose boxes come this close in x and y are one agent
    /// (a person seen in pieces, or in two frames of the window), m (0.4).
    pub agent_merge_m: f64,
}

impl Default for BuilderConfig {
    fn default() -> Self {
        BuilderConfig {
            min_floor_area_m2: 2.0,
            min_slab_floor_area_m2: 0.25,
            max_slab_m: 0.6,
            floor_merge_m: 0.35,
            min_story_height_m: 1.8,
            band_low_m: 0.3,
            band_high_m: 1.8,
            room_clearance_m: 0.6,
            room_merge_contact_m: 2.0,
            min_room_area_m2: 1.0,
            corridor_aspect: 3.0,
            corridor_max_width_m: 3.0,
            wall_reach_m: 0.45,
            min_construction_voxels: 10,
            min_entity_voxels: 8,
            entity_match_m: 0.5,
            min_dynamic_voxels: 5,
            track_match_m: 1.5,
            max_speed_mps: 2.0,
            dynamic_window_s: 1.0,
            track_max_age_s: 30.0,
            next_to_m: 0.5,
            against_wall_m: 0.4,
            agent_merge_m: 0.4,
        }
    }
}

impl BuilderConfig {
    /// Positive range checks (NaN fails).
    pub fn validate(&self) -> Result<(), HsgError> {
        let pos = [
            ("min_floor_area_m2", self.min_floor_area_m2),
            ("min_slab_floor_area_m2", self.min_slab_floor_area_m2),
            ("max_slab_m", self.max_slab_m),
            ("floor_merge_m", self.floor_merge_m),
            ("min_story_height_m", self.min_story_height_m),
            ("band_high_m", self.band_high_m),
            ("room_clearance_m", self.room_clearance_m),
            ("room_merge_contact_m", self.room_merge_contact_m),
            ("min_room_area_m2", self.min_room_area_m2),
            ("corridor_aspect", self.corridor_aspect),
            ("corridor_max_width_m", self.corridor_max_width_m),
            ("wall_reach_m", self.wall_reach_m),
            ("entity_match_m", self.entity_match_m),
            ("track_match_m", self.track_match_m),
            ("max_speed_mps", self.max_speed_mps),
            ("dynamic_window_s", self.dynamic_window_s),
            ("track_max_age_s", self.track_max_age_s),
            ("next_to_m", self.next_to_m),
            ("against_wall_m", self.against_wall_m),
            ("agent_merge_m", self.agent_merge_m),
        ];
        for (field, v) in pos {
            if !(v > 0.0 && v.is_finite()) {
                return Err(HsgError::Parse {
                    file: "builder config".into(),
                    line: 0,
                    field: field.into(),
                    why: format!("{v} must be positive and finite"),
                });
            }
        }
        if !(self.band_low_m >= 0.0 && self.band_low_m < self.band_high_m) {
            return Err(HsgError::Parse {
                file: "builder config".into(),
                line: 0,
                field: "band_low_m".into(),
                why: format!("{} must be in [0, band_high_m)", self.band_low_m),
            });
        }
        Ok(())
    }
}

/// What one update found and changed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct UpdateStats {
    /// Stories in the graph after the update.
    pub stories: usize,
    /// Rooms.
    pub rooms: usize,
    /// Constructions.
    pub constructions: usize,
    /// Static entities.
    pub entities: usize,
    /// Time-varying entities (persons, animals, agents) tracked so far.
    pub tracked: usize,
    /// Vertices added, updated and removed by this update.
    pub vertices_changed: usize,
}

#[derive(Debug, Clone)]
struct StoryState {
    id: NodeId,
    floor_z_m: f64,
}

/// One story's room labelling of the (x, y) cells.
#[derive(Debug, Clone, Default)]
struct StoryRooms {
    cells: FastMap<[i32; 2], NodeId>,
}

/// The incremental builder. Holds what it needs to keep ids stable between updates.
#[derive(Debug, Clone)]
pub struct Builder {
    cfg: BuilderConfig,
    building: Option<NodeId>,
    stories: Vec<StoryState>,
    room_cells: BTreeMap<NodeId, (NodeId, Vec<[i32; 2]>)>,
    constructions: BTreeMap<(Role, Vec<NodeId>), NodeId>,
    entity_voxels: FastMap<Voxel, NodeId>,
    entity_meta: BTreeMap<NodeId, (Role, u16, Point3<f64>)>,
    tracked: BTreeMap<NodeId, Role>,
    stairs: BTreeMap<NodeId, Aabb>,
    last_rooms: Vec<(FoundStory, StoryRooms)>,
    voxel_size_m: f64,
    /// The volume's change stamp at the last update that derived the static layers.
    static_stamp: Option<u64>,
    /// Per block: its generation when read, and its occupied voxels.
    block_cache: FastMap<BlockIndex, (u64, Vec<crate::volume::OccupiedVoxel>)>,
    /// Per ESDF block and free-space band `(z_lo, z_hi)`: the block generation when read and the
    /// largest free distance of each of its columns in the band.
    free_cache: FreeCache,
    /// Per story index: its last segmentation.
    segmentations: Vec<Segmentation>,
    /// Construction voxels per block, valid for `construction_stories`.
    construction_cache: ConstructionCache,
    /// The stories the construction cache was computed for (a change of a story invalidates it).
    construction_stories: Vec<FoundStory>,
    /// Interned room sets of the construction cache.
    room_sets: Vec<Vec<NodeId>>,
    room_set_index: FastMap<Vec<NodeId>, u32>,
    /// What the last static update re-derived (for tests and benches).
    last_work: UpdateWork,
}

/// What one update of the static layers re-derived, as counts: the incremental update's
/// locality, exposed so that tests and benches can see it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct UpdateWork {
    /// TSDF blocks whose occupied voxels were read again (generation moved).
    pub occupied_blocks_read: usize,
    /// ESDF blocks whose free space was read again, summed over stories.
    pub free_blocks_read: usize,
    /// Stories whose rooms were segmented again (their free-space masks changed).
    pub stories_resegmented: usize,
    /// TSDF blocks whose construction voxels were re-labelled.
    pub construction_blocks_relabelled: usize,
    /// Whether a change of the stories invalidated the construction cache (a full re-labelling).
    pub stories_changed: bool,
}

/// The inputs and result of one story's free-space segmentation, to skip it when its inputs
/// have not changed.
#[derive(Debug, Clone, Default, PartialEq)]
struct Segmentation {
    /// The free-space band `z_lo..=z_hi` and the grid bounds `(min x, min y, max x, max y)`.
    key: (i32, i32, [i32; 4]),
    /// Per cell of the grid: bit 0 free (some free voxel in the column), bit 1 a seed.
    masks: Vec<u8>,
    /// The rooms found from them.
    rooms: Vec<FoundRoom>,
}

/// A room of one segmentation: its (x, y) cells, and whether it grew from a corridor seed.
#[derive(Debug, Clone, Default, PartialEq)]
struct FoundRoom {
    cells: Vec<[i32; 2]>,
    corridor: bool,
}

/// Per ESDF block and band `(z_lo, z_hi)`: the block generation when read, and the largest free
/// distance of each of its columns in the band.
type FreeCache = FastMap<(BlockIndex, i32, i32), (u64, Vec<([i32; 2], f32)>)>;

/// Per TSDF block: the block generation it was computed at, and its construction voxels with
/// their role and interned room set.
type ConstructionCache = FastMap<BlockIndex, (u64, Vec<(Role, u32, Voxel)>)>;

/// A story as found in one update.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FoundStory {
    floor_z_m: f64,
    ceiling_z_m: f64,
    /// Floor voxels of the surface have z in `floor_vz.0..=floor_vz.1`.
    floor_vz: (i32, i32),
}

impl Builder {
    /// A builder (the config is validated).
    pub fn new(cfg: BuilderConfig) -> Result<Self, HsgError> {
        cfg.validate()?;
        Ok(Builder {
            cfg,
            building: None,
            stories: Vec::new(),
            room_cells: BTreeMap::new(),
            constructions: BTreeMap::new(),
            entity_voxels: FastMap::default(),
            entity_meta: BTreeMap::new(),
            tracked: BTreeMap::new(),
            stairs: BTreeMap::new(),
            last_rooms: Vec::new(),
            voxel_size_m: 0.0,
            static_stamp: None,
            block_cache: FastMap::default(),
            free_cache: FastMap::default(),
            segmentations: Vec::new(),
            construction_cache: FastMap::default(),
            construction_stories: Vec::new(),
            room_sets: Vec::new(),
            room_set_index: FastMap::default(),
            last_work: UpdateWork::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &BuilderConfig {
        &self.cfg
    }

    /// What the last update that re-derived the static layers did again (the rest came from
    /// the caches).
    pub fn last_work(&self) -> &UpdateWork {
        &self.last_work
    }

    /// The room whose free-space cells hold a point, as labelled by the last update (finer
    /// than [`SceneGraph::room_of_point`], which only knows the rooms' bounding boxes).
    pub fn room_containing(&self, p: &Point3<f64>) -> Option<NodeId> {
        let s = self.voxel_size_m;
        let v = crate::volume::voxel_containing(p, s)?;
        let k = self.last_rooms.iter().rposition(|(st, _)| v[2] >= st.floor_vz.0)?;
        self.last_rooms.get(k)?.1.cells.get(&[v[0], v[1]]).copied()
    }

    /// A room's free-space cells `(x, y)` (voxel columns at the last update's voxel size).
    pub fn room_cells(&self, room: NodeId) -> Option<&[[i32; 2]]> {
        self.room_cells.get(&room).map(|(_, c)| c.as_slice())
    }

    /// Brings the graph up to date with the volume, as seen at `now`.
    pub fn update(
        &mut self,
        graph: &mut SceneGraph,
        volume: &dyn SemanticVolume,
        now: Stamp,
    ) -> Result<UpdateStats, HsgError> {
        let before = graph.pending_changes().clone();
        let s = volume.voxel_size_m();
        if !(s > 0.0 && s.is_finite()) {
            return Err(HsgError::NonFinite { what: "voxel size" });
        }
        let stamp = volume.static_change_stamp();
        if stamp.is_some() && stamp == self.static_stamp && self.voxel_size_m == s {
            // The static map is as it was: only the time-varying layer can have changed.
            self.last_work = UpdateWork::default();
            let (found, story_rooms): (Vec<FoundStory>, Vec<StoryRooms>) =
                std::mem::take(&mut self.last_rooms).into_iter().unzip();
            let tracked = self.track_dynamic(graph, volume, &found, &story_rooms, s, now);
            self.last_rooms = found.into_iter().zip(story_rooms).collect();
            tracked?;
            return Ok(self.stats(graph, &before, self.stories.len()));
        }
        self.static_stamp = None;
        if self.voxel_size_m != s {
            self.block_cache.clear();
            self.free_cache.clear();
            self.segmentations.clear();
            self.construction_cache.clear();
            self.construction_stories.clear();
        }
        self.last_work = UpdateWork::default();
        self.voxel_size_m = s;
        let occupied = self.read_occupied(volume);

        // ---- building ----
        let building = match self.building.filter(|&b| graph.vertex(b).is_some()) {
            Some(b) => b,
            None => {
                let b =
                    graph.add_vertex(LayerId::BUILDING, Attributes::building(Common::default().named("building")))?;
                self.building = Some(b);
                b
            }
        };
        if let Some(first) = occupied.first() {
            let mut bb = Aabb { min: voxel_center(first.voxel, s), max: voxel_center(first.voxel, s) };
            for o in &occupied {
                let c = voxel_center(o.voxel, s);
                bb.min = bb.min.inf(&c);
                bb.max = bb.max.sup(&c);
            }
            let half = nalgebra::Vector3::repeat(s / 2.0);
            let bb = Aabb { min: bb.min - half, max: bb.max + half };
            // Static vertices are stamped when their geometry changes, so that an unchanged
            // map leaves the change set empty.
            graph.update_vertex(building, |a| {
                let c = a.common_mut();
                if c.bbox != Some(bb) {
                    c.bbox = Some(bb);
                    c.position = bb.center();
                    c.last_seen = c.last_seen.max(now);
                }
            })?;
        }

        // ---- stories ----
        let found = self.find_stories(&occupied, s, volume);
        let story_ids = self.reconcile_stories(graph, building, &found, now)?;

        // ---- rooms ----
        let mut story_rooms: Vec<StoryRooms> = Vec::with_capacity(found.len());
        let mut all_rooms = BTreeSet::new();
        let previous: Vec<(FoundStory, StoryRooms)> = std::mem::take(&mut self.last_rooms);
        let mut changed_cells: Vec<[i32; 2]> = Vec::new();
        for (k, st) in found.iter().enumerate() {
            let (rooms, same) = self.find_rooms(volume, st, s, k);
            // The same story with the same free-space masks segments into the same rooms: keep
            // the labelling (and the room vertices) as they are.
            let reuse = previous.get(k).filter(|(pst, sr)| {
                same && pst == st && sr.cells.values().all(|r| graph.parent(*r) == Some(story_ids[k]))
            });
            let labelled = match reuse {
                Some((_, sr)) => sr.clone(),
                None => {
                    self.last_work.stories_resegmented += 1;
                    let labelled = self.reconcile_rooms(graph, story_ids[k], st, rooms, s, now)?;
                    // Cells whose room changed: constructions within reach of them are re-labelled.
                    let old = previous.get(k).map(|(_, sr)| &sr.cells);
                    for (c, r) in &labelled.cells {
                        if old.and_then(|o| o.get(c)) != Some(r) {
                            changed_cells.push(*c);
                        }
                    }
                    if let Some(o) = old {
                        changed_cells.extend(o.keys().filter(|c| !labelled.cells.contains_key(*c)).copied());
                    }
                    labelled
                }
            };
            all_rooms.extend(labelled.cells.values().copied());
            story_rooms.push(labelled);
        }
        self.segmentations.truncate(found.len());
        let bands: BTreeSet<(i32, i32)> = found.iter().map(|st| self.band(st, s)).collect();
        self.free_cache.retain(|key, _| bands.contains(&(key.1, key.2)));
        let stale: Vec<NodeId> = self.room_cells.keys().filter(|r| !all_rooms.contains(r)).copied().collect();
        for r in stale {
            self.room_cells.remove(&r);
            if graph.vertex(r).is_some() {
                graph.remove_vertex(r)?;
            }
        }

        // ---- stairs ----
        self.build_stairs(graph, &occupied, &found, &story_ids, &story_rooms, s, now)?;

        // ---- constructions ----
        self.build_constructions(graph, &occupied, &found, &story_rooms, &changed_cells, s, now)?;

        // ---- entities ----
        self.build_entities(graph, &occupied, &found, &story_rooms, s, now)?;

        // ---- persons, animals, agents ----
        self.track_dynamic(graph, volume, &found, &story_rooms, s, now)?;
        self.last_rooms = found.into_iter().zip(story_rooms).collect();

        self.static_stamp = stamp;
        Ok(self.stats(graph, &before, story_ids.len()))
    }

    fn stats(&self, graph: &SceneGraph, before: &crate::ChangeSet, stories: usize) -> UpdateStats {
        let after = graph.pending_changes();
        let changed = |a: &BTreeSet<NodeId>, b: &BTreeSet<NodeId>| a.difference(b).count();
        UpdateStats {
            stories,
            rooms: self.room_cells.len() + self.stairs.len(),
            constructions: self.constructions.len(),
            entities: self.entity_meta.len(),
            tracked: self.tracked.len(),
            vertices_changed: changed(&after.vertices_added, &before.vertices_added)
                + changed(&after.vertices_updated, &before.vertices_updated)
                + changed(&after.vertices_removed, &before.vertices_removed),
        }
    }

    /// The occupied voxels (block by block; no step depends on their order). Where the volume tracks block generations only the blocks
    /// changed since the last update are read again; the others come from the cache.
    fn read_occupied(&mut self, volume: &dyn SemanticVolume) -> Vec<crate::volume::OccupiedVoxel> {
        let mut generations: Vec<(BlockIndex, u64)> = Vec::new();
        let mut occupied = Vec::new();
        if volume.block_generations(&mut |b, g| generations.push((b, g))) {
            let live: std::collections::HashSet<BlockIndex> = generations.iter().map(|x| x.0).collect();
            self.block_cache.retain(|b, _| live.contains(b));
            for (b, g) in generations {
                let fresh = self.block_cache.get(&b).is_some_and(|c| c.0 == g);
                if !fresh {
                    let mut voxels = Vec::new();
                    volume.occupied_in_block(b, &mut |o| voxels.push(o));
                    self.block_cache.insert(b, (g, voxels));
                }
                if let Some((_, v)) = self.block_cache.get(&b) {
                    occupied.extend_from_slice(v);
                }
            }
        } else {
            self.block_cache.clear();
            volume.occupied(&mut |o| occupied.push(o));
        }
        occupied
    }

    fn find_stories(
        &self,
        occupied: &[crate::volume::OccupiedVoxel],
        s: f64,
        volume: &dyn SemanticVolume,
    ) -> Vec<FoundStory> {
        let hist_of = |role: Role| {
            let mut hist: BTreeMap<i32, usize> = BTreeMap::new();
            for o in occupied.iter().filter(|o| o.role == role) {
                *hist.entry(o.voxel[2]).or_default() += 1;
            }
            hist
        };
        let min_count = (self.cfg.min_floor_area_m2 / (s * s)).ceil() as usize;
        let weak_count = (self.cfg.min_slab_floor_area_m2 / (s * s)).ceil().max(1.0) as usize;
        let merge = (self.cfg.floor_merge_m / s).round().max(1.0) as i32;
        // Surfaces: runs of heights with at least `weak_count` voxels each, merged across gaps of
        // up to `merge` voxels, with their total voxel count.
        let surfaces = |hist: &BTreeMap<i32, usize>| {
            let mut out: Vec<(i32, i32, usize)> = Vec::new();
            for (&z, &n) in hist.iter().filter(|(_, n)| **n >= weak_count) {
                match out.last_mut() {
                    Some(g) if z - g.1 <= merge => {
                        g.1 = z;
                        g.2 += n;
                    }
                    _ => out.push((z, z, n)),
                }
            }
            out
        };
        let ceilings = surfaces(&hist_of(Role::Ceiling));
        let slab = (self.cfg.max_slab_m / s).ceil() as i32 + 1;
        // A floor surface counts with `min_floor_area_m2` of floor voxels, or with less (down to
        // `min_slab_floor_area_m2`) when it is the top of a slab whose underside is seen as a
        // ceiling of that area just below it: a flight looking ahead sees the ceiling below an
        // upper story far better than the floor it flies over.
        let groups: Vec<(i32, i32)> = surfaces(&hist_of(Role::Floor))
            .into_iter()
            .filter(|&(lo, _, n)| {
                n >= min_count || ceilings.iter().any(|c| c.2 >= min_count && c.1 < lo && lo - c.1 <= slab)
            })
            .map(|(lo, hi, _)| (lo, hi))
            .collect();
        let mut floors: Vec<(i32, i32)> = Vec::new();
        for g in groups {
            let top = f64::from(g.1 + 1) * s;
            if floors.last().is_none_or(|f| top - f64::from(f.1 + 1) * s >= self.cfg.min_story_height_m) {
                floors.push(g);
            }
        }
        let top_z = volume.bounds().map(|(_, max)| f64::from(max[2] + 1) * s).unwrap_or(0.0);
        let mut out = Vec::with_capacity(floors.len());
        for (k, f) in floors.iter().enumerate() {
            let floor_z_m = f64::from(f.1 + 1) * s;
            let next_floor_bottom = floors.get(k + 1).map(|n| f64::from(n.0) * s).unwrap_or(top_z);
            // The ceiling: the lowest ceiling voxel above the floor (below the next floor).
            let ceiling_z_m = occupied
                .iter()
                .filter(|o| o.role == Role::Ceiling)
                .map(|o| f64::from(o.voxel[2]) * s)
                .filter(|&z| z > floor_z_m && z <= next_floor_bottom + 1e-9)
                .fold(None, |m: Option<f64>, z| Some(m.map_or(z, |m| m.min(z))))
                .unwrap_or(next_floor_bottom)
                .max(floor_z_m);
            out.push(FoundStory { floor_z_m, ceiling_z_m, floor_vz: *f });
        }
        out
    }

    fn reconcile_stories(
        &mut self,
        graph: &mut SceneGraph,
        building: NodeId,
        found: &[FoundStory],
        now: Stamp,
    ) -> Result<Vec<NodeId>, HsgError> {
        let mut ids = Vec::with_capacity(found.len());
        let mut used = BTreeSet::new();
        for (k, st) in found.iter().enumerate() {
            let existing = self
                .stories
                .iter()
                .filter(|o| !used.contains(&o.id) && graph.vertex(o.id).is_some())
                .filter(|o| (o.floor_z_m - st.floor_z_m).abs() < self.cfg.min_story_height_m / 2.0)
                .min_by(|a, b| (a.floor_z_m - st.floor_z_m).abs().total_cmp(&(b.floor_z_m - st.floor_z_m).abs()))
                .map(|o| o.id);
            let name = format!("story {k}");
            let (f, c) = (st.floor_z_m, st.ceiling_z_m);
            let id = match existing {
                Some(id) => {
                    graph.update_vertex(id, |a| {
                        if let Attributes::Story { common, floor_z_m, ceiling_z_m } = a {
                            *floor_z_m = f;
                            *ceiling_z_m = c;
                            common.name = name.clone();
                            common.position.z = f;
                        }
                    })?;
                    id
                }
                None => {
                    let common = Common::at(Point3::new(0.0, 0.0, f)).named(name).seen(now, now).with_role(Role::Floor);
                    let id = graph.add_vertex(LayerId::STORIES, Attributes::story(common, f, c))?;
                    graph.add_parent(building, id, now)?;
                    id
                }
            };
            used.insert(id);
            ids.push(id);
        }
        for old in std::mem::take(&mut self.stories) {
            if !used.contains(&old.id) && graph.vertex(old.id).is_some() {
                graph.remove_vertex(old.id)?;
            }
        }
        self.stories = ids.iter().zip(found).map(|(&id, f)| StoryState { id, floor_z_m: f.floor_z_m }).collect();
        Ok(ids)
    }

    /// Rooms of a story as lists of (x, y) cells, sorted by their first cell, and whether they
    /// are the last segmentation of story `k` again (same band, grid and free-space masks: the
    /// segmentation is a function of these alone, so it is not run again).
    fn find_rooms(&mut self, volume: &dyn SemanticVolume, st: &FoundStory, s: f64, k: usize) -> (Vec<FoundRoom>, bool) {
        let Some((min, max)) = volume.bounds() else { return (Vec::new(), false) };
        let (z_lo, z_hi) = self.band(st, s);
        let (nx, ny) = ((max[0] - min[0] + 1) as usize, (max[1] - min[1] + 1) as usize);
        let idx = |x: i32, y: i32| (y - min[1]) as usize * nx + (x - min[0]) as usize;
        // Largest free distance of each column within the band (NaN: no free voxel).
        let mut clear = vec![f32::NAN; nx * ny];
        let mut put = |v: [i32; 2], d: f32| {
            if v[0] < min[0] || v[0] > max[0] || v[1] < min[1] || v[1] > max[1] {
                return;
            }
            if let Some(c) = clear.get_mut(idx(v[0], v[1]))
                && (c.is_nan() || d > *c)
            {
                *c = d;
            }
        };
        let mut generations: Vec<(BlockIndex, u64)> = Vec::new();
        if volume.free_block_generations(&mut |b, g| generations.push((b, g))) {
            // Per block, the column maxima in the band, re-read where the block's generation moved.
            let n = VOXELS_PER_SIDE as i32;
            let mut live: FastMap<(BlockIndex, i32, i32), ()> = FastMap::default();
            for (b, g) in generations {
                if b.z * n + n - 1 < z_lo || b.z * n > z_hi {
                    continue;
                }
                let key = (b, z_lo, z_hi);
                live.insert(key, ());
                if self.free_cache.get(&key).is_none_or(|c| c.0 != g) {
                    self.last_work.free_blocks_read += 1;
                    const SIDE: usize = VOXELS_PER_SIDE;
                    let mut cols = [f32::NAN; SIDE * SIDE];
                    let (x0, y0) = (b.x * n, b.y * n);
                    volume.free_voxels_in_block(b, z_lo, z_hi, &mut |v, d| {
                        let (lx, ly) = ((v[0] - x0) as usize, (v[1] - y0) as usize);
                        if let Some(c) = cols.get_mut(ly * SIDE + lx)
                            && (c.is_nan() || d > *c)
                        {
                            *c = d;
                        }
                    });
                    let cols: Vec<([i32; 2], f32)> = cols
                        .iter()
                        .enumerate()
                        .filter(|(_, d)| !d.is_nan())
                        .map(|(i, &d)| ([x0 + (i % SIDE) as i32, y0 + (i / SIDE) as i32], d))
                        .collect();
                    self.free_cache.insert(key, (g, cols));
                }
                if let Some((_, cols)) = self.free_cache.get(&key) {
                    for &(c, d) in cols {
                        put(c, d);
                    }
                }
            }
            // Entries of this band for blocks that are gone.
            self.free_cache.retain(|key, _| key.1 != z_lo || key.2 != z_hi || live.contains_key(key));
        } else {
            volume.free_voxels_in_band(z_lo, z_hi, &mut |v, d| put([v[0], v[1]], d));
        }
        let seed_d = self.cfg.room_clearance_m as f32;
        let masks: Vec<u8> = clear
            .iter()
            .map(|&d| if d.is_nan() { 0 } else { u8::from(d > 0.0) | (u8::from(d >= seed_d) << 1) })
            .collect();
        let key = (z_lo, z_hi, [min[0], min[1], max[0], max[1]]);
        if let Some(seg) = self.segmentations.get(k)
            && seg.key == key
            && seg.masks == masks
        {
            return (seg.rooms.clone(), true);
        }
        let rooms = self.segment(&clear, min, max, nx, ny);
        let seg = Segmentation { key, masks, rooms: rooms.clone() };
        if let Some(slot) = self.segmentations.get_mut(k) {
            *slot = seg;
        } else {
            self.segmentations.resize(k, Segmentation::default());
            self.segmentations.push(seg);
        }
        (rooms, false)
    }

    /// The voxel heights `z_lo..=z_hi` of a story's free-space band.
    fn band(&self, st: &FoundStory, s: f64) -> (i32, i32) {
        let z_lo = ((st.floor_z_m + self.cfg.band_low_m) / s).floor() as i32;
        let z_hi = (((st.floor_z_m + self.cfg.band_high_m).min(st.ceiling_z_m)) / s).ceil() as i32 - 1;
        (z_lo, z_hi)
    }

    /// The segmentation proper: corridors, seeds, growth, merges, over the column maxima
    /// `clear`. A function of the masks of [`Segmentation`] alone (free, seed, core per cell).
    fn segment(&self, clear: &[f32], min: Voxel, max: Voxel, nx: usize, ny: usize) -> Vec<FoundRoom> {
        let s = self.voxel_size_m;
        let idx = |x: i32, y: i32| (y - min[1]) as usize * nx + (x - min[0]) as usize;
        let seed_d = self.cfg.room_clearance_m as f32;
        let mut label = vec![u32::MAX; nx * ny];
        let mut n_labels = 0u32;
        let n4 = [[1, 0], [-1, 0], [0, 1], [0, -1]];
        let inside = |x: i32, y: i32| x >= min[0] && x <= max[0] && y >= min[1] && y <= max[1];
        let is_seed = |i: usize| clear.get(i).is_some_and(|&d| d >= seed_d);
        // ---- corridors: thin, elongated strips of seed cells ----
        // Per seed cell, the length of its run of seed cells along x and along y. A cell whose
        // run across one axis is at most `corridor_max_width_m` less twice the seed clearance
        // (the distance seeds keep from the walls) and shorter than its run along the other axis
        // lies in a strip along that other axis. A 4-connected set of such cells along the same
        // axis at least `corridor_aspect` times as long as it is wide (its mean run across in
        // cells plus twice the seed clearance) is a corridor: it seeds a room of its own, which
        // no contact merge joins to a room that is not a corridor. A corridor opening over its
        // full width into a hall ends where the free space widens. (Strips along x or y: the
        // test assumes corridors aligned with the map's axes.)
        let mut run = [vec![0u32; nx * ny], vec![0u32; nx * ny]];
        for (axis, runs) in run.iter_mut().enumerate() {
            let (outer, inner) =
                if axis == 0 { (min[1]..=max[1], (min[0], max[0])) } else { (min[0]..=max[0], (min[1], max[1])) };
            for o in outer {
                let at = |t: i32| if axis == 0 { idx(t, o) } else { idx(o, t) };
                let mut t = inner.0;
                while t <= inner.1 {
                    if !is_seed(at(t)) {
                        t += 1;
                        continue;
                    }
                    let start = t;
                    while t <= inner.1 && is_seed(at(t)) {
                        t += 1;
                    }
                    for u in start..t {
                        if let Some(r) = runs.get_mut(at(u)) {
                            *r = (t - start) as u32;
                        }
                    }
                }
            }
        }
        let max_across =
            ((self.cfg.corridor_max_width_m - 2.0 * self.cfg.room_clearance_m) / s).floor().max(0.0) as u32;
        // Per cell: 1 a strip along x, 2 a strip along y, 0 neither.
        let mut strip: Vec<u8> = (0..nx * ny)
            .map(|i| {
                let (rx, ry) = (run[0][i], run[1][i]);
                if rx == 0 {
                    0
                } else if ry <= max_across && rx > ry {
                    1
                } else if rx <= max_across && ry > rx {
                    2
                } else {
                    0
                }
            })
            .collect();
        // A door widens a corridor's free space locally: seed cells between two cells of a strip,
        // on the strip's axis and at most `max_across` apart, belong to the strip.
        for (axis, dir) in [(0usize, 1u8), (1, 2)] {
            let (outer, inner) =
                if axis == 0 { (min[1]..=max[1], (min[0], max[0])) } else { (min[0]..=max[0], (min[1], max[1])) };
            for o in outer {
                let at = |t: i32| if axis == 0 { idx(t, o) } else { idx(o, t) };
                let mut last_strip: Option<i32> = None;
                for t in inner.0..=inner.1 {
                    let i = at(t);
                    if !is_seed(i) {
                        last_strip = None;
                    } else if strip[i] == dir {
                        if let Some(l) = last_strip
                            && t - l > 1
                            && (t - l - 1) as u32 <= max_across
                        {
                            for u in l + 1..t {
                                if let Some(c) = strip.get_mut(at(u))
                                    && *c == 0
                                {
                                    *c = dir;
                                }
                            }
                        }
                        last_strip = Some(t);
                    }
                }
            }
        }
        let mut corridor = vec![u32::MAX; nx * ny];
        let mut n_corridors = 0u32;
        let mut seen = vec![false; nx * ny];
        for y in min[1]..=max[1] {
            for x in min[0]..=max[0] {
                let i = idx(x, y);
                let dir = strip[i];
                if seen[i] || dir == 0 {
                    continue;
                }
                seen[i] = true;
                let mut part = vec![[x, y]];
                let mut k = 0;
                while let Some(&[cx, cy]) = part.get(k) {
                    k += 1;
                    for [dx, dy] in n4 {
                        let (ax, ay) = (cx + dx, cy + dy);
                        if !inside(ax, ay) {
                            continue;
                        }
                        let j = idx(ax, ay);
                        if !seen[j] && strip[j] == dir {
                            seen[j] = true;
                            part.push([ax, ay]);
                        }
                    }
                }
                let along = usize::from(dir - 1);
                let (lo, hi) =
                    part.iter().fold((i32::MAX, i32::MIN), |(lo, hi), c| (lo.min(c[along]), hi.max(c[along])));
                let across: u64 = part.iter().map(|c| u64::from(run[1 - along][idx(c[0], c[1])].min(max_across))).sum();
                let width_m = across as f64 / part.len() as f64 * s + 2.0 * self.cfg.room_clearance_m;
                if f64::from(hi - lo + 1) * s >= self.cfg.corridor_aspect * width_m {
                    for c in &part {
                        corridor[idx(c[0], c[1])] = n_corridors;
                    }
                    n_corridors += 1;
                }
            }
        }
        // ---- seeds: 4-connected components of seed cells, a corridor's cells on their own ----
        let mut is_corridor: Vec<bool> = Vec::new();
        for y in min[1]..=max[1] {
            for x in min[0]..=max[0] {
                let i = idx(x, y);
                if label.get(i) != Some(&u32::MAX) || !is_seed(i) {
                    continue;
                }
                let part = corridor[i];
                let mut q = VecDeque::from([[x, y]]);
                label[i] = n_labels;
                while let Some([cx, cy]) = q.pop_front() {
                    for [dx, dy] in n4 {
                        let (ax, ay) = (cx + dx, cy + dy);
                        if !inside(ax, ay) {
                            continue;
                        }
                        let j = idx(ax, ay);
                        if label.get(j) == Some(&u32::MAX) && is_seed(j) && corridor[j] == part {
                            label[j] = n_labels;
                            q.push_back([ax, ay]);
                        }
                    }
                }
                is_corridor.push(part != u32::MAX);
                n_labels += 1;
            }
        }
        // Grow every seed component over the free cells, breadth-first from all at once.
        let mut q: VecDeque<[i32; 2]> = VecDeque::new();
        for y in min[1]..=max[1] {
            for x in min[0]..=max[0] {
                if label.get(idx(x, y)).is_some_and(|&l| l != u32::MAX) {
                    q.push_back([x, y]);
                }
            }
        }
        while let Some([cx, cy]) = q.pop_front() {
            let l = label[idx(cx, cy)];
            for [dx, dy] in n4 {
                let (ax, ay) = (cx + dx, cy + dy);
                if !inside(ax, ay) {
                    continue;
                }
                let j = idx(ax, ay);
                if label.get(j) == Some(&u32::MAX) && clear.get(j).is_some_and(|&d| d > 0.0) {
                    label[j] = l;
                    q.push_back([ax, ay]);
                }
            }
        }
        // Regions that share a boundary longer than `room_merge_contact_m` are one room: a door
        // is narrower, so no wall stands between them (furniture split the seeds).
        let merge_contacts = (self.cfg.room_merge_contact_m / s).ceil() as usize;
        let mut contact: BTreeMap<(u32, u32), usize> = BTreeMap::new();
        for y in min[1]..=max[1] {
            for x in min[0]..=max[0] {
                let Some(&a) = label.get(idx(x, y)).filter(|&&l| l != u32::MAX) else { continue };
                for [dx, dy] in [[1, 0], [0, 1]] {
                    let (bx, by) = (x + dx, y + dy);
                    if inside(bx, by)
                        && let Some(&b) = label.get(idx(bx, by))
                        && b != u32::MAX
                        && b != a
                    {
                        *contact.entry((a.min(b), a.max(b))).or_default() += 1;
                    }
                }
            }
        }
        let mut root: Vec<u32> = (0..n_labels).collect();
        fn find(root: &mut [u32], mut a: u32) -> u32 {
            while let Some(&p) = root.get(a as usize) {
                if p == a {
                    break;
                }
                a = p;
            }
            a
        }
        let corridor_label = |l: u32| is_corridor.get(l as usize).copied().unwrap_or(false);
        for (&(a, b), &n) in &contact {
            // Two parts of a corridor (split where a door widened it) are one corridor.
            let (ca, cb) = (corridor_label(a), corridor_label(b));
            if (ca && cb) || (n >= merge_contacts && !ca && !cb) {
                let (ra, rb) = (find(&mut root, a), find(&mut root, b));
                if let Some(slot) = root.get_mut(ra.max(rb) as usize) {
                    *slot = ra.min(rb);
                }
            }
        }
        let min_cells = (self.cfg.min_room_area_m2 / (s * s)).ceil() as usize;
        let mut rooms: Vec<FoundRoom> =
            (0..n_labels).map(|l| FoundRoom { cells: Vec::new(), corridor: corridor_label(l) }).collect();
        for y in min[1]..=max[1] {
            for x in min[0]..=max[0] {
                if let Some(r) = label
                    .get(idx(x, y))
                    .filter(|&&l| l != u32::MAX)
                    .map(|&l| find(&mut root, l))
                    .and_then(|l| rooms.get_mut(l as usize))
                {
                    r.cells.push([x, y]);
                }
            }
        }
        rooms.retain(|r| r.cells.len() >= min_cells);
        rooms.sort_by_key(|r| r.cells.iter().min().copied());
        rooms
    }

    fn reconcile_rooms(
        &mut self,
        graph: &mut SceneGraph,
        story: NodeId,
        st: &FoundStory,
        rooms: Vec<FoundRoom>,
        s: f64,
        now: Stamp,
    ) -> Result<StoryRooms, HsgError> {
        // Overlap of each new room with the earlier rooms of this story.
        let mut prev_cell: FastMap<[i32; 2], NodeId> = FastMap::default();
        for (&id, (st_id, cells)) in &self.room_cells {
            if *st_id == story {
                for &c in cells {
                    prev_cell.insert(c, id);
                }
            }
        }
        let mut pairs: Vec<(usize, usize, NodeId)> = Vec::new();
        for (k, room) in rooms.iter().enumerate() {
            let mut count: BTreeMap<NodeId, usize> = BTreeMap::new();
            for c in &room.cells {
                if let Some(&id) = prev_cell.get(c) {
                    *count.entry(id).or_default() += 1;
                }
            }
            pairs.extend(count.into_iter().map(|(id, n)| (n, k, id)));
        }
        pairs.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut assigned: BTreeMap<usize, NodeId> = BTreeMap::new();
        let mut taken = BTreeSet::new();
        for (_, k, id) in pairs {
            if !assigned.contains_key(&k) && !taken.contains(&id) && graph.vertex(id).is_some() {
                assigned.insert(k, id);
                taken.insert(id);
            }
        }
        let mut out = StoryRooms::default();
        let mut ids = Vec::with_capacity(rooms.len());
        for (k, FoundRoom { cells, corridor }) in rooms.into_iter().enumerate() {
            let (mut lo, mut hi) = ([i32::MAX; 2], [i32::MIN; 2]);
            for c in &cells {
                for i in 0..2 {
                    lo[i] = lo[i].min(c[i]);
                    hi[i] = hi[i].max(c[i]);
                }
            }
            let bbox = Aabb {
                min: Point3::new(f64::from(lo[0]) * s, f64::from(lo[1]) * s, st.floor_z_m),
                max: Point3::new(f64::from(hi[0] + 1) * s, f64::from(hi[1] + 1) * s, st.ceiling_z_m),
            };
            let d = bbox.max - bbox.min;
            let kind = if corridor || d.x.max(d.y) >= self.cfg.corridor_aspect * d.x.min(d.y) {
                RoomKind::Corridor
            } else {
                RoomKind::Room
            };
            let id = match assigned.get(&k) {
                Some(&id) => {
                    graph.update_vertex(id, |a| {
                        if let Attributes::Room { common, room_kind } = a {
                            common.bbox = Some(bbox);
                            common.position = bbox.center();
                            *room_kind = kind;
                        }
                    })?;
                    if graph.parent(id) != Some(story) {
                        if let Some(p) = graph.parent(id) {
                            graph.remove_edge(p, id)?;
                        }
                        graph.add_parent(story, id, now)?;
                    }
                    id
                }
                None => {
                    let c = Common::at(bbox.center()).with_bbox(bbox).seen(now, now);
                    let id = graph.add_vertex(LayerId::ROOMS, Attributes::room(c, kind))?;
                    graph.add_parent(story, id, now)?;
                    id
                }
            };
            for &c in &cells {
                out.cells.insert(c, id);
            }
            self.room_cells.insert(id, (story, cells));
            ids.push(id);
        }
        // Rooms whose cells touch are connected (through a door); refresh the relation set.
        let mut touching: BTreeSet<(NodeId, NodeId)> = BTreeSet::new();
        for (c, &a) in &out.cells {
            for d in [[1, 0], [0, 1]] {
                if let Some(&b) = out.cells.get(&[c[0] + d[0], c[1] + d[1]])
                    && a != b
                {
                    touching.insert((a.min(b), a.max(b)));
                }
            }
        }
        for &id in &ids {
            let siblings: Vec<NodeId> =
                graph.vertex(id).map(|v| v.siblings().iter().copied().collect()).unwrap_or_default();
            for o in siblings {
                if !touching.contains(&(id.min(o), id.max(o))) && !self.stairs.contains_key(&o) {
                    graph.remove_edge(id, o)?;
                }
            }
        }
        for (a, b) in touching {
            if graph.edge(a, b).is_none() {
                graph.add_relation(a, b, EdgeKind::Connected, None, now)?;
            }
        }
        Ok(out)
    }

    /// Staircases: 26-connected clusters of stair voxels that climb from one story's floor to
    /// within `max_slab_m` + a voxel of the next one's. Each is a [`RoomKind::Stairs`] room, child
    /// of the lower story, `connected` to the rooms of both stories its footprint touches (the
    /// stair hall below and the landing above), so that a room path crosses stories through it.
    /// Matched to earlier staircases by footprint overlap.
    #[allow(clippy::too_many_arguments)]
    fn build_stairs(
        &mut self,
        graph: &mut SceneGraph,
        occupied: &[crate::volume::OccupiedVoxel],
        found: &[FoundStory],
        story_ids: &[NodeId],
        story_rooms: &[StoryRooms],
        s: f64,
        now: Stamp,
    ) -> Result<(), HsgError> {
        let voxels: Vec<Voxel> = occupied.iter().filter(|o| o.role == Role::Stairs).map(|o| o.voxel).collect();
        // Steps are seen apart (a tread here, a riser there): voxels within a tread's depth join.
        let link = (self.cfg.floor_merge_m / s).ceil().max(1.0) as i32;
        let clusters = cluster_within(&voxels, link);
        let reach = (self.cfg.wall_reach_m / s).ceil().max(1.0) as i32;
        let mut keep = BTreeSet::new();
        for c in clusters.iter().filter(|c| c.len() >= self.cfg.min_construction_voxels) {
            let lo = c.iter().map(|v| v[2]).min().unwrap_or(0);
            let hi = c.iter().map(|v| v[2]).max().unwrap_or(0);
            // The story it starts from: the highest whose floor is at or below its lowest step.
            let Some(k) = found.iter().rposition(|st| f64::from(lo) * s >= st.floor_z_m - 2.0 * s) else { continue };
            // It starts at that floor (its lowest step within a slab's thickness of it) ...
            if f64::from(lo) * s > found.get(k).map_or(f64::NEG_INFINITY, |st| st.floor_z_m) + self.cfg.max_slab_m {
                continue;
            }
            let (Some(upper), Some(&story)) = (found.get(k + 1), story_ids.get(k)) else { continue };
            if f64::from(hi + 1) * s < upper.floor_z_m - self.cfg.max_slab_m - s {
                continue;
            }
            let (bbox, blocks) = bbox_and_blocks(c, s);
            let existing = self
                .stairs
                .iter()
                .filter(|(id, b)| !keep.contains(*id) && graph.vertex(**id).is_some() && overlap_xy(b, &bbox) > 0.0)
                .map(|(id, _)| *id)
                .next();
            let id = match existing {
                Some(id) => {
                    graph.update_vertex(id, |a| {
                        let cm = a.common_mut();
                        if cm.bbox != Some(bbox) || cm.mesh_blocks != blocks {
                            cm.bbox = Some(bbox);
                            cm.position = bbox.center();
                            cm.mesh_blocks = blocks.clone();
                            cm.last_seen = cm.last_seen.max(now);
                        }
                    })?;
                    if graph.parent(id) != Some(story) {
                        if let Some(p) = graph.parent(id) {
                            graph.remove_edge(p, id)?;
                        }
                        graph.add_parent(story, id, now)?;
                    }
                    id
                }
                None => {
                    let mut cm = Common::at(bbox.center()).with_bbox(bbox).with_role(Role::Stairs).seen(now, now);
                    cm.name = format!("stairs {k}-{}", k + 1);
                    cm.class = "stairs".to_owned();
                    cm.mesh_blocks = blocks;
                    let id = graph.add_vertex(LayerId::ROOMS, Attributes::room(cm, RoomKind::Stairs))?;
                    graph.add_parent(story, id, now)?;
                    id
                }
            };
            keep.insert(id);
            self.stairs.insert(id, bbox);
            // The rooms of both stories within reach of the footprint.
            let (x0, y0) = ((bbox.min.x / s).round() as i32 - reach, (bbox.min.y / s).round() as i32 - reach);
            let (x1, y1) = ((bbox.max.x / s).round() as i32 + reach, (bbox.max.y / s).round() as i32 + reach);
            let mut want = BTreeSet::new();
            for sr in [story_rooms.get(k), story_rooms.get(k + 1)].into_iter().flatten() {
                for y in y0..y1 {
                    for x in x0..x1 {
                        if let Some(&r) = sr.cells.get(&[x, y]) {
                            want.insert(r);
                        }
                    }
                }
            }
            let have: Vec<NodeId> =
                graph.vertex(id).map(|v| v.siblings().iter().copied().collect()).unwrap_or_default();
            for o in &have {
                if !want.contains(o) {
                    graph.remove_edge(id, *o)?;
                }
            }
            for r in want {
                if graph.edge(id, r).is_none() {
                    graph.add_relation(id, r, EdgeKind::Connected, None, now)?;
                }
            }
        }
        let stale: Vec<NodeId> = self.stairs.keys().filter(|id| !keep.contains(id)).copied().collect();
        for id in stale {
            self.stairs.remove(&id);
            if graph.vertex(id).is_some() {
                graph.remove_vertex(id)?;
            }
        }
        Ok(())
    }

    /// The story index a voxel height belongs to (floor voxels to the story they carry).
    fn story_index(found: &[FoundStory], vz: i32) -> Option<usize> {
        found.iter().rposition(|st| vz >= st.floor_vz.0)
    }

    /// The room set a construction voxel belongs to (`None`: not a construction voxel), and the
    /// role its construction takes.
    fn construction_rooms(
        &self,
        o: &crate::volume::OccupiedVoxel,
        found: &[FoundStory],
        story_rooms: &[StoryRooms],
    ) -> Option<(Role, BTreeSet<NodeId>)> {
        let reach = (self.cfg.wall_reach_m / self.voxel_size_m).ceil().max(1.0) as i32;
        let room_near = |k: usize, x: i32, y: i32, out: &mut BTreeSet<NodeId>, all_dirs: bool| {
            let Some(sr) = story_rooms.get(k) else { return };
            if let Some(&r) = sr.cells.get(&[x, y]) {
                out.insert(r);
                if !all_dirs {
                    return;
                }
            }
            for [dx, dy] in [[1, 0], [-1, 0], [0, 1], [0, -1]] {
                for step in 1..=reach {
                    if let Some(&r) = sr.cells.get(&[x + dx * step, y + dy * step]) {
                        out.insert(r);
                        break;
                    }
                }
                if !all_dirs && !out.is_empty() {
                    return;
                }
            }
        };
        let [x, y, z] = o.voxel;
        let mut rooms = BTreeSet::new();
        match o.role {
            Role::Wall | Role::Door | Role::Window | Role::Stairs => {
                if let Some(k) = Self::story_index(found, z) {
                    room_near(k, x, y, &mut rooms, true);
                }
            }
            Role::Floor | Role::Ceiling => {
                // The room above (the story whose floor this is, or the next one for a
                // ceiling) and the room below (the story under a floor surface, or this
                // ceiling's own story): a slab joins the two.
                let k = Self::story_index(found, z);
                let (below, above) = match (o.role, k) {
                    (Role::Floor, Some(k)) if z <= found.get(k).map_or(i32::MIN, |f| f.floor_vz.1) => {
                        (k.checked_sub(1), Some(k))
                    }
                    (_, Some(k)) => (Some(k), (k + 1 < found.len()).then_some(k + 1)),
                    (_, None) => (None, (!found.is_empty()).then_some(0)),
                };
                for k in [below, above].into_iter().flatten() {
                    room_near(k, x, y, &mut rooms, false);
                }
            }
            _ => return None,
        }
        let role = if o.role == Role::Floor && rooms.len() > 1 { Role::Ceiling } else { o.role };
        Some((role, rooms))
    }

    /// The construction voxels of one block with their role and interned room set.
    fn label_construction_block(
        &mut self,
        voxels: &[crate::volume::OccupiedVoxel],
        found: &[FoundStory],
        story_rooms: &[StoryRooms],
    ) -> Vec<(Role, u32, Voxel)> {
        let mut out = Vec::new();
        let mut buf: Vec<NodeId> = Vec::new();
        for o in voxels {
            let Some((role, rooms)) = self.construction_rooms(o, found, story_rooms) else { continue };
            buf.clear();
            buf.extend(rooms);
            let set = match self.room_set_index.get(buf.as_slice()) {
                Some(&k) => k,
                None => {
                    let k = self.room_sets.len() as u32;
                    self.room_set_index.insert(buf.clone(), k);
                    self.room_sets.push(buf.clone());
                    k
                }
            };
            out.push((role, set, o.voxel));
        }
        out
    }

    /// Constructions: every wall / door / window / floor / ceiling voxel labelled with the rooms
    /// it bounds, one construction per role and room set. Labels are cached per TSDF block and
    /// recomputed only for blocks whose generation moved or that lie within `wall_reach_m` of a
    /// cell whose room changed (`changed_cells`); a change of the stories recomputes all.
    #[allow(clippy::too_many_arguments)]
    fn build_constructions(
        &mut self,
        graph: &mut SceneGraph,
        occupied: &[crate::volume::OccupiedVoxel],
        found: &[FoundStory],
        story_rooms: &[StoryRooms],
        changed_cells: &[[i32; 2]],
        s: f64,
        now: Stamp,
    ) -> Result<(), HsgError> {
        let reach = (self.cfg.wall_reach_m / s).ceil().max(1.0) as i32;
        if self.construction_stories != found || self.block_cache.is_empty() {
            self.last_work.stories_changed = self.construction_stories != found;
            self.construction_cache.clear();
            self.room_sets.clear();
            self.room_set_index.clear();
            self.construction_stories = found.to_vec();
        }
        // Block columns (x, y) within reach of a changed cell.
        let n = VOXELS_PER_SIDE as i32;
        let mut dirty_columns: FastMap<[i32; 2], ()> = FastMap::default();
        for c in changed_cells {
            for bx in (c[0] - reach).div_euclid(n)..=(c[0] + reach).div_euclid(n) {
                for by in (c[1] - reach).div_euclid(n)..=(c[1] + reach).div_euclid(n) {
                    dirty_columns.insert([bx, by], ());
                }
            }
        }
        let mut by_set: FastMap<(Role, u32), Vec<Voxel>> = FastMap::default();
        if self.block_cache.is_empty() {
            // No block tracking: label every voxel.
            let labelled = self.label_construction_block(occupied, found, story_rooms);
            for (role, set, v) in labelled {
                by_set.entry((role, set)).or_default().push(v);
            }
        } else {
            let block_cache = std::mem::take(&mut self.block_cache);
            self.construction_cache.retain(|b, _| block_cache.contains_key(b));
            for (b, (g, voxels)) in &block_cache {
                let fresh = self.construction_cache.get(b).is_some_and(|c| c.0 == *g)
                    && !dirty_columns.contains_key(&[b.x, b.y]);
                if !fresh {
                    self.last_work.construction_blocks_relabelled += 1;
                    let labelled = self.label_construction_block(voxels, found, story_rooms);
                    self.construction_cache.insert(*b, (*g, labelled));
                }
            }
            self.block_cache = block_cache;
            for (_, labelled) in self.construction_cache.values() {
                for &(role, set, v) in labelled {
                    by_set.entry((role, set)).or_default().push(v);
                }
            }
        }
        let set_list = &self.room_sets;
        let mut groups: BTreeMap<(Role, Vec<NodeId>), Vec<Voxel>> = BTreeMap::new();
        for ((role, set), voxels) in by_set {
            if voxels.len() >= self.cfg.min_construction_voxels
                && let Some(rooms) = set_list.get(set as usize)
            {
                groups.insert((role, rooms.clone()), voxels);
            }
        }
        let keep: BTreeSet<&(Role, Vec<NodeId>)> = groups.keys().collect();
        let stale: Vec<((Role, Vec<NodeId>), NodeId)> =
            self.constructions.iter().filter(|(k, _)| !keep.contains(k)).map(|(k, v)| (k.clone(), *v)).collect();
        for (k, id) in stale {
            self.constructions.remove(&k);
            if graph.vertex(id).is_some() {
                graph.remove_vertex(id)?;
            }
        }
        for ((role, rooms), voxels) in groups {
            let (bbox, blocks) = bbox_and_blocks(&voxels, s);
            let key = (role, rooms.clone());
            let id = match self.constructions.get(&key).copied().filter(|&id| graph.vertex(id).is_some()) {
                Some(id) => {
                    graph.update_vertex(id, |a| {
                        let c = a.common_mut();
                        c.bbox = Some(bbox);
                        c.position = bbox.center();
                        c.mesh_blocks = blocks.clone();
                    })?;
                    id
                }
                None => {
                    let mut c = Common::at(bbox.center()).with_bbox(bbox).with_role(role).seen(now, now);
                    c.name = role.as_str().to_owned();
                    c.mesh_blocks = blocks;
                    let id = graph.add_vertex(LayerId::CONSTRUCTIONS, Attributes::construction(c))?;
                    self.constructions.insert(key, id);
                    id
                }
            };
            let want: BTreeSet<NodeId> = rooms.iter().copied().collect();
            let have: BTreeSet<NodeId> = graph.vertex(id).map(|v| v.parents().clone()).unwrap_or_default();
            for p in have.difference(&want) {
                graph.remove_edge(*p, id)?;
            }
            for p in want.difference(&have) {
                graph.add_parent(*p, id, now)?;
            }
        }
        Ok(())
    }

    fn room_at(found: &[FoundStory], story_rooms: &[StoryRooms], p: &Point3<f64>, s: f64) -> Option<NodeId> {
        let v = crate::volume::voxel_containing(p, s)?;
        let k = Self::story_index(found, v[2])?;
        story_rooms.get(k)?.cells.get(&[v[0], v[1]]).copied()
    }

    fn build_entities(
        &mut self,
        graph: &mut SceneGraph,
        occupied: &[crate::volume::OccupiedVoxel],
        found: &[FoundStory],
        story_rooms: &[StoryRooms],
        s: f64,
        now: Stamp,
    ) -> Result<(), HsgError> {
        let objects: FastMap<Voxel, (Role, u16, f32)> = occupied
            .iter()
            .filter(|o| o.role.is_object())
            .map(|o| (o.voxel, (o.role, o.label, o.confidence)))
            .collect();
        let mut sorted: Vec<Voxel> = objects.keys().copied().collect();
        sorted.sort_unstable();
        let clusters =
            cluster_26(&sorted, |a, b| objects.get(&a).map(|x| (x.0, x.1)) == objects.get(&b).map(|x| (x.0, x.1)));
        let clusters: Vec<Vec<Voxel>> =
            clusters.into_iter().filter(|c| c.len() >= self.cfg.min_entity_voxels).collect();

        // Match by voxel overlap, largest first; then by centroid among the unmatched.
        let mut pairs: Vec<(usize, usize, NodeId)> = Vec::new();
        for (k, c) in clusters.iter().enumerate() {
            let mut count: BTreeMap<NodeId, usize> = BTreeMap::new();
            for v in c {
                if let Some(&id) = self.entity_voxels.get(v) {
                    *count.entry(id).or_default() += 1;
                }
            }
            pairs.extend(count.into_iter().map(|(id, n)| (n, k, id)));
        }
        pairs.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut assigned: BTreeMap<usize, NodeId> = BTreeMap::new();
        let mut taken = BTreeSet::new();
        for (_, k, id) in pairs {
            if !assigned.contains_key(&k) && !taken.contains(&id) && graph.vertex(id).is_some() {
                assigned.insert(k, id);
                taken.insert(id);
            }
        }
        let meta: Vec<(Role, u16, f32, Point3<f64>)> = clusters
            .iter()
            .map(|c| {
                let (role, label, _) = c.first().and_then(|v| objects.get(v)).copied().unwrap_or((Role::Other, 0, 0.0));
                let conf = c.iter().filter_map(|v| objects.get(v)).map(|x| x.2).sum::<f32>() / c.len().max(1) as f32;
                let centroid =
                    c.iter().fold(Point3::origin(), |acc, &v| acc + voxel_center(v, s).coords) / c.len().max(1) as f64;
                (role, label, conf, centroid)
            })
            .collect();
        for (k, m) in meta.iter().enumerate() {
            if assigned.contains_key(&k) {
                continue;
            }
            let best = self
                .entity_meta
                .iter()
                .filter(|(id, (r, l, _))| {
                    !taken.contains(*id) && *r == m.0 && *l == m.1 && graph.vertex(**id).is_some()
                })
                .map(|(id, (_, _, c))| (*id, (c - m.3).norm()))
                .filter(|(_, d)| *d < self.cfg.entity_match_m)
                .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            if let Some((id, _)) = best {
                assigned.insert(k, id);
                taken.insert(id);
            }
        }
        let stale: Vec<NodeId> = self.entity_meta.keys().filter(|id| !taken.contains(id)).copied().collect();
        for id in stale {
            self.entity_meta.remove(&id);
            if graph.vertex(id).is_some() {
                graph.remove_vertex(id)?;
            }
        }
        self.entity_voxels.clear();
        let mut boxes: Vec<(NodeId, Aabb)> = Vec::with_capacity(clusters.len());
        let mut moved: BTreeSet<NodeId> = BTreeSet::new();
        for (k, c) in clusters.iter().enumerate() {
            let (role, label, conf, centroid) = meta[k];
            let (bbox, blocks) = bbox_and_blocks(c, s);
            let room = Self::room_at(found, story_rooms, &centroid, s).or_else(|| {
                // A centroid over no room cell (inside a wall niche, say): the room below its lowest voxel.
                let low = Point3::new(centroid.x, centroid.y, bbox.min.z + s / 2.0);
                Self::room_at(found, story_rooms, &low, s)
            });
            let id = match assigned.get(&k) {
                Some(&id) => {
                    graph.update_vertex(id, |a| {
                        let cm = a.common_mut();
                        if cm.bbox != Some(bbox) {
                            // Seen again with new geometry: stamped, and its relations with it.
                            cm.last_seen = cm.last_seen.max(now);
                            moved.insert(id);
                        }
                        cm.bbox = Some(bbox);
                        cm.position = centroid;
                        cm.mesh_blocks = blocks.clone();
                        cm.confidence = conf.clamp(0.0, 1.0);
                    })?;
                    id
                }
                None => {
                    let mut cm = Common::at(centroid).with_bbox(bbox).with_role(role).seen(now, now);
                    cm.class = label.to_string();
                    cm.confidence = conf.clamp(0.0, 1.0);
                    cm.mesh_blocks = blocks;
                    graph.add_vertex(LayerId::ENTITIES, Attributes::Entity { common: cm, track: None })?
                }
            };
            let parent = graph.parent(id);
            if parent != room {
                if let Some(p) = parent {
                    graph.remove_edge(p, id)?;
                }
                if let Some(r) = room {
                    graph.add_parent(r, id, now)?;
                }
            }
            for &v in c {
                self.entity_voxels.insert(v, id);
            }
            self.entity_meta.insert(id, (role, label, centroid));
            boxes.push((id, bbox));
        }
        let rooms: Vec<Option<NodeId>> = boxes.iter().map(|(id, _)| graph.parent(*id)).collect();
        let relations = self.relations(graph, &boxes, &rooms, s);
        // Drop relations that no longer hold; add new ones; refresh the time of one whose end
        // moved or changed shape (seen again with new geometry), as static vertices are stamped.
        for (a, _) in &boxes {
            let siblings: Vec<NodeId> =
                graph.vertex(*a).map(|v| v.siblings().iter().copied().collect()).unwrap_or_default();
            for o in siblings {
                let kind = graph.edge(*a, o).map(|e| e.kind);
                let spatial = matches!(kind, Some(EdgeKind::On | EdgeKind::NextTo | EdgeKind::InFrontOf));
                if spatial && !relations.contains_key(&EdgeKey::new(*a, o)) {
                    graph.remove_edge(*a, o)?;
                }
            }
        }
        for (key, (source, kind)) in relations {
            let target = if source == key.first() { key.second() } else { key.first() };
            let same = graph.edge(source, target).is_some_and(|e| e.kind == kind && e.source == source);
            if !same || moved.contains(&source) || moved.contains(&target) {
                graph.add_relation(source, target, kind, None, now)?;
            }
        }
        Ok(())
    }

    /// The spatial relations between static entities, one per pair (on, else in front of, else
    /// next to), keyed by the pair, with the source and kind:
    /// - **on**: the source's bottom is within two voxels of the target's top, their boxes
    ///   overlap in x and y, and the source reaches higher;
    /// - **next to**: both in the same room, boxes overlapping in height and at most
    ///   `next_to_m` apart in x and y;
    /// - **in front of**: next to, where the target stands against a side of the room's box
    ///   (within `against_wall_m`) and the source lies beyond the target's opposite side, the
    ///   two overlapping along the wall.
    fn relations(
        &self,
        graph: &SceneGraph,
        boxes: &[(NodeId, Aabb)],
        rooms: &[Option<NodeId>],
        s: f64,
    ) -> BTreeMap<EdgeKey, (NodeId, EdgeKind)> {
        let mut out: BTreeMap<EdgeKey, (NodeId, EdgeKind)> = BTreeMap::new();
        let room_box = |r: Option<NodeId>| r.and_then(|r| graph.attributes(r)).and_then(|a| a.common().bbox);
        for (i, (a, ba)) in boxes.iter().enumerate() {
            for (j, (b, bb)) in boxes.iter().enumerate() {
                if a == b {
                    continue;
                }
                let overlap_xy =
                    ba.min.x < bb.max.x && bb.min.x < ba.max.x && ba.min.y < bb.max.y && bb.min.y < ba.max.y;
                if overlap_xy && (ba.min.z - bb.max.z).abs() <= 2.0 * s + 1e-9 && ba.max.z > bb.max.z {
                    out.insert(EdgeKey::new(*a, *b), (*a, EdgeKind::On));
                }
                let (ra, rb) = (rooms.get(i).copied().flatten(), rooms.get(j).copied().flatten());
                if ra.is_none() || ra != rb || out.get(&EdgeKey::new(*a, *b)).is_some_and(|r| r.1 == EdgeKind::On) {
                    continue;
                }
                let gap_x = (ba.min.x - bb.max.x).max(bb.min.x - ba.max.x).max(0.0);
                let gap_y = (ba.min.y - bb.max.y).max(bb.min.y - ba.max.y).max(0.0);
                let overlap_z = ba.min.z < bb.max.z && bb.min.z < ba.max.z;
                if !(overlap_z && gap_x <= self.cfg.next_to_m && gap_y <= self.cfg.next_to_m) {
                    continue;
                }
                // a in front of b: b against a side of the room, a beyond b's other side.
                let front = room_box(rb).is_some_and(|rbox| {
                    (0..2).any(|ax| {
                        let other = 1 - ax;
                        let along = ba.min[other] < bb.max[other] && bb.min[other] < ba.max[other];
                        let (ca, w) = (ba.center()[ax], self.cfg.against_wall_m);
                        along
                            && ((rbox.max[ax] - bb.max[ax] <= w && ca < bb.min[ax])
                                || (bb.min[ax] - rbox.min[ax] <= w && ca > bb.max[ax]))
                    })
                });
                let key = EdgeKey::new(*a, *b);
                match out.get(&key) {
                    Some((_, EdgeKind::On | EdgeKind::InFrontOf)) => {}
                    _ if front => {
                        out.insert(key, (*a, EdgeKind::InFrontOf));
                    }
                    Some(_) => {}
                    None => {
                        out.insert(key, (key.first(), EdgeKind::NextTo));
                    }
                }
            }
        }
        out
    }

    fn track_dynamic(
        &mut self,
        graph: &mut SceneGraph,
        volume: &dyn SemanticVolume,
        found: &[FoundStory],
        story_rooms: &[StoryRooms],
        s: f64,
        now: Stamp,
    ) -> Result<(), HsgError> {
        let mut dynamic: FastMap<Voxel, (Role, Stamp)> = FastMap::default();
        let window_ns = (self.cfg.dynamic_window_s * 1e9) as i64;
        volume.dynamic(&mut |d| {
            if d.role.is_time_varying() && d.stamp.as_nanos() >= now.as_nanos().saturating_sub(window_ns) {
                dynamic.insert(d.voxel, (d.role, d.stamp));
            }
        });
        let mut sorted: Vec<Voxel> = dynamic.keys().copied().collect();
        sorted.sort_unstable();
        let pieces = cluster_26(&sorted, |a, b| dynamic.get(&a).map(|x| x.0) == dynamic.get(&b).map(|x| x.0));
        let clusters = self.merge_agent_pieces(pieces, &dynamic, s);
        self.tracked.retain(|id, _| graph.vertex(*id).is_some());
        // Tracks unseen for longer than the max age: gone, with their mesh blocks.
        let max_age_ns = (self.cfg.track_max_age_s * 1e9) as i64;
        let expired: Vec<NodeId> = self
            .tracked
            .keys()
            .filter(|id| {
                graph
                    .attributes(**id)
                    .is_some_and(|a| now.as_nanos().saturating_sub(a.common().last_seen.as_nanos()) > max_age_ns)
            })
            .copied()
            .collect();
        for id in expired {
            self.tracked.remove(&id);
            graph.remove_vertex(id)?;
        }
        let mut taken = BTreeSet::new();
        for c in clusters.into_iter().filter(|c| c.len() >= self.cfg.min_dynamic_voxels) {
            let Some(&(role, _)) = c.first().and_then(|v| dynamic.get(v)) else { continue };
            let stamp = c.iter().filter_map(|v| dynamic.get(v)).map(|x| x.1).max().unwrap_or(Stamp::ZERO);
            // Where it is now: the voxels of its latest frame, where there are enough of them
            // (the window also holds where it was a moment ago).
            let latest: Vec<Voxel> =
                c.iter().filter(|v| dynamic.get(*v).is_some_and(|x| x.1 == stamp)).copied().collect();
            let at = if latest.len() >= self.cfg.min_dynamic_voxels { &latest } else { &c };
            let centroid =
                at.iter().fold(Point3::origin(), |acc, &v| acc + voxel_center(v, s).coords) / at.len().max(1) as f64;
            let (bbox, blocks) = bbox_and_blocks(&c, s);
            let best = self
                .tracked
                .iter()
                .filter(|(id, r)| **r == role && !taken.contains(*id))
                .filter_map(|(id, _)| {
                    let a = graph.attributes(*id)?;
                    let samples = a.track().map(|t| t.samples()).unwrap_or_default();
                    let (last, at) = samples
                        .last()
                        .map(|x| (x.position, x.stamp))
                        .unwrap_or((a.common().position, a.common().last_seen));
                    let dt_s = (stamp.as_nanos().saturating_sub(at.as_nanos())).max(0) as f64 * 1e-9;
                    let gate = self.cfg.track_match_m + self.cfg.max_speed_mps * dt_s;
                    // Constant velocity from the last two samples (at most `max_speed_mps`): the
                    // distance is to the nearer of the last position and the prediction, so a
                    // track through an occlusion prefers the cluster where it should be now.
                    let velocity = match samples {
                        [.., p0, p1] if p1.stamp > p0.stamp => {
                            let v = (p1.position - p0.position)
                                / ((p1.stamp.as_nanos().saturating_sub(p0.stamp.as_nanos())) as f64 * 1e-9);
                            let speed = v.norm();
                            if speed > self.cfg.max_speed_mps { v * (self.cfg.max_speed_mps / speed) } else { v }
                        }
                        _ => nalgebra::Vector3::zeros(),
                    };
                    let predicted = last + velocity * dt_s;
                    let d = (last - centroid).norm().min((predicted - centroid).norm());
                    (d < gate).then_some((*id, d))
                })
                .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            let id = match best {
                Some((id, _)) => {
                    let mut pushed = Ok(());
                    graph.update_vertex(id, |a| {
                        if let Attributes::Entity { common, track } = a {
                            let t = track.get_or_insert_with(crate::Track::new);
                            if t.samples().last().is_none_or(|l| stamp > l.stamp) {
                                pushed = t.push(stamp, centroid);
                                common.position = centroid;
                                common.bbox = Some(bbox);
                                common.last_seen = common.last_seen.max(stamp);
                            }
                            common.mesh_blocks.extend(blocks.iter().copied());
                        }
                    })?;
                    pushed?;
                    id
                }
                None => {
                    let mut cm = Common::at(centroid).with_bbox(bbox).with_role(role).seen(stamp, stamp);
                    cm.name = role.as_str().to_owned();
                    cm.mesh_blocks = blocks;
                    let mut a = Attributes::entity(cm);
                    if let Attributes::Entity { track: Some(t), .. } = &mut a {
                        t.push(stamp, centroid)?;
                    }
                    let id = graph.add_vertex(LayerId::ENTITIES, a)?;
                    self.tracked.insert(id, role);
                    id
                }
            };
            taken.insert(id);
            let room = Self::room_at(found, story_rooms, &centroid, s);
            let parent = graph.parent(id);
            if parent != room {
                if let Some(p) = parent {
                    graph.remove_edge(p, id)?;
                }
                if let Some(r) = room {
                    graph.add_parent(r, id, stamp)?;
                }
            }
        }
        Ok(())
    }
}

impl Builder {
    /// Joins time-varying clusters of one role whose boxes come within `agent_merge_m` in x and
    /// y (transitively), each result sorted.
    fn merge_agent_pieces(
        &self,
        pieces: Vec<Vec<Voxel>>,
        dynamic: &FastMap<Voxel, (Role, Stamp)>,
        s: f64,
    ) -> Vec<Vec<Voxel>> {
        let info: Vec<(Option<Role>, Aabb)> = pieces
            .iter()
            .map(|c| (c.first().and_then(|v| dynamic.get(v)).map(|x| x.0), bbox_and_blocks(c, s).0))
            .collect();
        let mut parent: Vec<usize> = (0..pieces.len()).collect();
        fn root(p: &mut [usize], mut i: usize) -> usize {
            while let Some(&q) = p.get(i) {
                if q == i {
                    break;
                }
                let up = p.get(q).copied().unwrap_or(q);
                if let Some(x) = p.get_mut(i) {
                    *x = up;
                }
                i = q;
            }
            i
        }
        let d = self.cfg.agent_merge_m;
        for (i, (ri, bi)) in info.iter().enumerate() {
            for (j, (rj, bj)) in info.iter().enumerate().skip(i + 1) {
                let gap_x = (bi.min.x - bj.max.x).max(bj.min.x - bi.max.x);
                let gap_y = (bi.min.y - bj.max.y).max(bj.min.y - bi.max.y);
                if ri == rj && gap_x <= d && gap_y <= d {
                    let (a, b) = (root(&mut parent, i), root(&mut parent, j));
                    if let Some(x) = parent.get_mut(a.max(b)) {
                        *x = a.min(b);
                    }
                }
            }
        }
        let mut groups: BTreeMap<usize, Vec<Voxel>> = BTreeMap::new();
        for (i, c) in pieces.into_iter().enumerate() {
            let r = root(&mut parent, i);
            groups.entry(r).or_default().extend(c);
        }
        groups
            .into_values()
            .map(|mut c| {
                c.sort_unstable();
                c
            })
            .collect()
    }
}

/// Overlap area of two boxes' footprints (x, y), m².
fn overlap_xy(a: &Aabb, b: &Aabb) -> f64 {
    let dx = (a.max.x.min(b.max.x) - a.min.x.max(b.min.x)).max(0.0);
    let dy = (a.max.y.min(b.max.y) - a.min.y.max(b.min.y)).max(0.0);
    dx * dy
}

/// The voxels' bounding box (voxel faces) and the blocks that hold them.
fn bbox_and_blocks(voxels: &[Voxel], s: f64) -> (Aabb, BTreeSet<BlockIndex>) {
    let mut lo = [i32::MAX; 3];
    let mut hi = [i32::MIN; 3];
    let mut blocks = BTreeSet::new();
    let mut last = None;
    for v in voxels {
        for i in 0..3 {
            lo[i] = lo[i].min(v[i]);
            hi[i] = hi[i].max(v[i]);
        }
        let b = block_of(*v);
        if last != Some(b) {
            blocks.insert(b);
            last = Some(b);
        }
    }
    if voxels.is_empty() {
        return (Aabb { min: Point3::origin(), max: Point3::origin() }, blocks);
    }
    let p = |v: [i32; 3]| Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])) * s;
    (Aabb { min: p(lo), max: p(hi.map(|x| x + 1)) }, blocks)
}

/// Components of voxels linked through cells of `link` voxels on a side (voxels in the same or
/// 26-neighbouring cells join: up to about two cells apart); each component sorted,
/// components ordered by their smallest voxel.
fn cluster_within(voxels: &[Voxel], link: i32) -> Vec<Vec<Voxel>> {
    let link = link.max(1);
    let mut cells: BTreeMap<Voxel, Vec<Voxel>> = BTreeMap::new();
    for v in voxels {
        cells.entry(v.map(|c| c.div_euclid(link))).or_default().push(*v);
    }
    let keys: Vec<Voxel> = cells.keys().copied().collect();
    let mut out: Vec<Vec<Voxel>> = cluster_26(&keys, |_, _| true)
        .into_iter()
        .map(|comp| {
            let mut vs: Vec<Voxel> = comp.iter().filter_map(|k| cells.get(k)).flatten().copied().collect();
            vs.sort_unstable();
            vs.dedup();
            vs
        })
        .collect();
    out.sort_by_key(|c| c.first().copied());
    out
}

/// 26-connected components of sorted voxels where `same` holds between neighbours; each
/// component sorted, components ordered by their smallest voxel.
fn cluster_26(sorted: &[Voxel], same: impl Fn(Voxel, Voxel) -> bool) -> Vec<Vec<Voxel>> {
    let index: FastMap<Voxel, usize> = sorted.iter().enumerate().map(|(i, v)| (*v, i)).collect();
    let mut seen = vec![false; sorted.len()];
    let mut out = Vec::new();
    for (i, &start) in sorted.iter().enumerate() {
        if seen[i] {
            continue;
        }
        seen[i] = true;
        let mut comp = vec![start];
        let mut stack = vec![start];
        while let Some(v) = stack.pop() {
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let w = [v[0] + dx, v[1] + dy, v[2] + dz];
                        if let Some(&j) = index.get(&w)
                            && !seen[j]
                            && same(v, w)
                        {
                            seen[j] = true;
                            comp.push(w);
                            stack.push(w);
                        }
                    }
                }
            }
        }
        comp.sort_unstable();
        out.push(comp);
    }
    out
}
