//! A Euclidean signed distance field computed from the TSDF, for navigation and for the scene
//! graph's free-space segmentation.
//!
//! # API
//!
//! - [`Esdf::new`] with an [`EsdfConfig`]; [`Esdf::update`]`(tsdf, center, radius_m)` recomputes
//!   every block of the TSDF whose centre is within `radius_m` of `center` (the robot) and leaves
//!   the blocks beyond as they were; call it after integrating, as often as navigation needs.
//!   [`Esdf::update_incremental`] (same arguments) recomputes only what changed.
//! - [`Esdf::distance`] (by [`GlobalVoxelIndex`]) and [`Esdf::distance_at`] (by point): metres to
//!   the nearest surface, positive in observed free space, negative inside objects, `None` where
//!   the TSDF never observed the voxel; distances saturate at [`EsdfConfig::max_distance_m`].
//! - [`Esdf::layer`]: the [`Layer`] of [`EsdfVoxel`]s, same voxel size and block indices as the
//!   TSDF, for sorted block iteration (free-space segmentation: voxels with
//!   `distance_m > robot radius`).
//!
//! # Method
//!
//! Seeds are the observed TSDF voxels within one voxel of the surface; their distance is their
//! TSDF distance. From them a Dijkstra wavefront (26-neighbourhood, deterministic order) carries
//! each seed — its "site" — outwards through observed voxels of the same sign: a voxel's distance
//! is `|d(site)| + |x − site|` for the best site found. Unlike voxblox's quasi-Euclidean
//! wavefront (summing step lengths, up to ~8 % long on diagonals) the distance is measured to the
//! site itself, so it is within about one voxel of the true Euclidean distance.
//!
//! [`Esdf::update`] recomputes the whole region. [`Esdf::update_incremental`] recomputes only
//! what the TSDF changes since its last call can reach: the voxels whose seed codes changed (what
//! the field reads of a voxel: observed, its distance within a voxel of the surface, else its
//! side; a weight that grows or a free-space distance that moves is no change), and the blocks
//! within [`EsdfConfig::max_distance_m`] of them, seeded from the stored distances of the border
//! voxels next to them. This is a local re-computation, not voxblox's raise/lower wavefronts
//! (which repair voxel by voxel); its cost follows the change, not the map, and it is tested
//! against the full recomputation. With a moving camera every surface voxel in view changes
//! every frame, so in a room most of the region is recomputed either way (the example
//! `esdf_timing` measures both side by side).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::Point3;

use crate::hash::BlockMap;
use crate::layer::{Layer, VOXELS_PER_BLOCK, linear};
use crate::voxel::TsdfVoxel;
use crate::{BlockIndex, GlobalVoxelIndex, VOXELS_PER_SIDE};

/// ESDF parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EsdfConfig {
    /// Distances saturate here, m.
    pub max_distance_m: f32,
    /// TSDF voxels with less weight are unobserved.
    pub min_weight: f32,
}

impl Default for EsdfConfig {
    fn default() -> Self {
        EsdfConfig { max_distance_m: 2.0, min_weight: 1e-4 }
    }
}

/// One ESDF voxel.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EsdfVoxel {
    /// Signed distance to the nearest surface, m (positive in free space).
    pub distance_m: f32,
    /// The TSDF observed this voxel.
    pub observed: bool,
    /// The seed voxel the distance was measured to.
    pub site: [i32; 3],
}

/// The distance field (see the [module docs](self)).
#[derive(Debug, Clone)]
pub struct Esdf {
    cfg: EsdfConfig,
    layer: Layer<EsdfVoxel>,
    /// Per ESDF block, what its voxels were seeded from ([`seed_codes`]): a TSDF block whose
    /// codes are unchanged gives the same field, however its weights or far distances moved.
    /// With the TSDF block's generation then.
    seeded_from: BlockMap<BlockIndex, (u64, Box<[u32; VOXELS_PER_BLOCK]>)>,
}

/// [`seed_codes`] of a voxel the TSDF has not observed (a NaN pattern: no seed distance has it).
const CODE_UNOBSERVED: u32 = 0x7fc0_0000;
/// [`seed_codes`] of an observed voxel farther than a voxel in front of the surface (+∞).
const CODE_FREE: u32 = 0x7f80_0000;
/// [`seed_codes`] of an observed voxel farther than a voxel behind the surface (−∞).
const CODE_INSIDE: u32 = 0xff80_0000;

/// Everything the field takes from a TSDF block, one code per voxel: unobserved; a seed (within
/// one voxel of the surface) with its distance's bits; or the side of the surface of any other
/// observed voxel. [`Esdf`]'s re-seeding reads nothing else.
fn seed_codes(tb: &crate::layer::Block<TsdfVoxel>, min_weight: f32, voxel_size_m: f32) -> [u32; VOXELS_PER_BLOCK] {
    std::array::from_fn(|lin| {
        let Some(t) = tb.voxels().get(lin) else { return CODE_UNOBSERVED };
        if !(t.weight >= min_weight && t.sdf_m.is_finite()) {
            CODE_UNOBSERVED
        } else if t.sdf_m.abs() <= voxel_size_m {
            t.sdf_m.to_bits()
        } else if t.sdf_m.is_sign_negative() {
            CODE_INSIDE
        } else {
            CODE_FREE
        }
    })
}

/// What one [`Esdf::update_incremental`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EsdfUpdateStats {
    /// TSDF blocks in the region around the robot.
    pub region_blocks: usize,
    /// Of them, changed since the last update (or new to the region, or removed from the TSDF).
    pub changed_blocks: usize,
    /// Blocks recomputed: the changed ones dilated by the blocks a change can reach within
    /// [`EsdfConfig::max_distance_m`].
    pub recomputed_blocks: usize,
}

/// A box of voxels, lowest and highest coordinates (inclusive).
type VoxelBox = ([i32; 3], [i32; 3]);

/// The 26 neighbouring block offsets.
const NEIGHBOURS_26: [(i32, i32, i32); 26] = {
    let mut out = [(0, 0, 0); 26];
    let mut i = 0;
    let mut n = 0;
    while i < 27 {
        let (dx, dy, dz) = (i % 3 - 1, (i / 3) % 3 - 1, i / 9 - 1);
        if !(dx == 0 && dy == 0 && dz == 0) {
            out[n] = (dx, dy, dz);
            n += 1;
        }
        i += 1;
    }
    out
};

/// Total order on non-negative f32 distances for the heap.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Dist(f32);
impl Eq for Dist {}
impl PartialOrd for Dist {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Dist {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

impl Esdf {
    /// An empty field with the TSDF's voxel size.
    pub fn new(cfg: EsdfConfig, voxel_size_m: f64) -> Self {
        Esdf { cfg, layer: Layer::new(voxel_size_m), seeded_from: BlockMap::default() }
    }

    /// The voxels.
    pub fn layer(&self) -> &Layer<EsdfVoxel> {
        &self.layer
    }

    /// Distance at a voxel; `None` where unobserved.
    pub fn distance(&self, index: GlobalVoxelIndex) -> Option<f32> {
        self.layer.voxel(index).filter(|v| v.observed).map(|v| v.distance_m)
    }

    /// Distance at the voxel containing a point; `None` where unobserved.
    pub fn distance_at(&self, p: &Point3<f64>) -> Option<f32> {
        self.distance(GlobalVoxelIndex::containing(p, self.layer.voxel_size_m())?)
    }

    /// The TSDF blocks whose centre is within `radius_m` (plus half a block diagonal) of `center`.
    fn region(tsdf: &Layer<TsdfVoxel>, center: &Point3<f64>, radius_m: f64) -> Vec<BlockIndex> {
        let bs = tsdf.block_size_m();
        let reach = radius_m + bs * 3f64.sqrt() / 2.0;
        let half = nalgebra::Vector3::repeat(bs / 2.0);
        tsdf.sorted_indices().into_iter().filter(|k| (k.origin(bs) + half - center).norm() <= reach).collect()
    }

    /// Recomputes the blocks of `tsdf` within `radius_m` of `center`; returns how many.
    pub fn update(&mut self, tsdf: &Layer<TsdfVoxel>, center: &Point3<f64>, radius_m: f64) -> usize {
        let region = Self::region(tsdf, center, radius_m);
        self.recompute(tsdf, &region, &[]);
        region.len()
    }

    /// The incremental update: only the blocks of the region around `center` that a TSDF change
    /// since the last call can affect are recomputed. A change is a voxel whose seed code (what
    /// the field reads of it: observed or not, its distance within a voxel of the surface, else
    /// its side) differs from what its block was last seeded from — a weight that grows, or a
    /// free-space distance that moves, is none — or a whole block new to the region or gone
    /// from the TSDF. Recomputed are the region blocks within [`EsdfConfig::max_distance_m`]
    /// plus a voxel of a changed voxel (Euclidean, from the changed voxels' box per block);
    /// the region's other blocks keep their distances and seed the recomputation from its
    /// border, which lies farther than `max_distance_m` from every change, so no site it holds
    /// was changed. Distances beyond `max_distance_m` saturate, so no change reaches farther, and
    /// the result is what [`Esdf::update`] computes over the whole region up to the order in
    /// which equal-distance sites are taken (tested against it).
    pub fn update_incremental(
        &mut self,
        tsdf: &Layer<TsdfVoxel>,
        center: &Point3<f64>,
        radius_m: f64,
    ) -> EsdfUpdateStats {
        let region = Self::region(tsdf, center, radius_m);
        let in_region: BlockMap<BlockIndex, ()> = region.iter().map(|k| (*k, ())).collect();
        let vs = tsdf.voxel_size_m() as f32;
        const WHOLE: VoxelBox = ([0; 3], [VOXELS_PER_SIDE as i32 - 1; 3]);
        // Per changed block, the box (local voxel coordinates) of its changed voxels.
        let mut changed: Vec<(BlockIndex, VoxelBox)> = Vec::new();
        for &k in &region {
            let Some(tb) = tsdf.block(k) else { continue };
            let seeded = self.seeded_from.get(&k).filter(|_| self.layer.block(k).is_some());
            match seeded {
                None => changed.push((k, WHOLE)),
                Some((generation, _)) if tb.generation() <= *generation => {}
                Some((_, old)) => {
                    let new = seed_codes(tb, self.cfg.min_weight, vs);
                    let mut lo = [i32::MAX; 3];
                    let mut hi = [i32::MIN; 3];
                    for (lin, (a, b)) in old.iter().zip(new.iter()).enumerate() {
                        if a != b {
                            let l = [lin % VOXELS_PER_SIDE, (lin / VOXELS_PER_SIDE) % VOXELS_PER_SIDE, lin / 64];
                            for axis in 0..3 {
                                lo[axis] = lo[axis].min(l[axis] as i32);
                                hi[axis] = hi[axis].max(l[axis] as i32);
                            }
                        }
                    }
                    if lo[0] <= hi[0] {
                        changed.push((k, (lo, hi)));
                    } else if let Some(entry) = self.seeded_from.get_mut(&k) {
                        // Same codes: the block's field is unchanged; later calls compare from here.
                        entry.0 = tb.generation();
                    }
                }
            }
        }
        // ESDF blocks whose TSDF block was pruned: drop them, their neighbours must be redone.
        for k in self.layer.sorted_indices() {
            if tsdf.block(k).is_none() {
                self.layer.take_block(k);
                self.seeded_from.remove(&k);
                changed.push((k, WHOLE));
            }
        }
        let mut stats =
            EsdfUpdateStats { region_blocks: region.len(), changed_blocks: changed.len(), ..Default::default() };
        if changed.is_empty() {
            return stats;
        }
        // Every region block within `max_distance_m` plus a voxel of a changed voxel: the gap
        // between the block's voxel centres and the changed box, per axis, then Euclidean, which
        // is the least distance between a voxel centre of each. A border block is then farther
        // than that from every changed voxel.
        let side = VOXELS_PER_SIDE as i32;
        let reach_voxels = self.cfg.max_distance_m / vs + 1.0;
        let reach_sq = reach_voxels * reach_voxels;
        let boxes: Vec<VoxelBox> = changed
            .iter()
            .map(|(c, (lo, hi))| {
                let o = [c.x * side, c.y * side, c.z * side];
                ([o[0] + lo[0], o[1] + lo[1], o[2] + lo[2]], [o[0] + hi[0], o[1] + hi[1], o[2] + hi[2]])
            })
            .collect();
        let affected: BlockMap<BlockIndex, ()> = region
            .iter()
            .copied()
            .filter(|k| {
                let lo = [k.x * side, k.y * side, k.z * side];
                boxes.iter().any(|(clo, chi)| {
                    let mut gap_sq = 0f32;
                    for axis in 0..3 {
                        let gap = (clo[axis] - (lo[axis] + side - 1)).max(lo[axis] - chi[axis]).max(0) as f32;
                        gap_sq += gap * gap;
                    }
                    gap_sq <= reach_sq
                })
            })
            .map(|k| (k, ()))
            .collect();
        let mut recompute: Vec<BlockIndex> = affected.keys().copied().collect();
        recompute.sort_unstable();
        // The border: region blocks next to the recomputed ones keep their values and act as
        // sources.
        let mut border: Vec<BlockIndex> = Vec::new();
        for k in &recompute {
            for (dx, dy, dz) in NEIGHBOURS_26 {
                let n = k.offset(dx, dy, dz);
                if in_region.contains_key(&n) && !affected.contains_key(&n) && self.layer.block(n).is_some() {
                    border.push(n);
                }
            }
        }
        border.sort_unstable();
        border.dedup();
        stats.recomputed_blocks = recompute.len();
        self.recompute(tsdf, &recompute, &border);
        stats
    }

    /// Re-seeds the `blocks` from the TSDF and propagates distances through them (sources: the
    /// seeds and the observed voxels of the `border` blocks, which are not modified).
    fn recompute(&mut self, tsdf: &Layer<TsdfVoxel>, blocks: &[BlockIndex], border: &[BlockIndex]) {
        let region = blocks;
        let generation = self.layer.next_generation();
        let vs = tsdf.voxel_size_m() as f32;
        let max_d = self.cfg.max_distance_m;
        let mut heap: BinaryHeap<Reverse<(Dist, GlobalVoxelIndex)>> = BinaryHeap::new();
        for &k in region {
            let Some(tb) = tsdf.block(k) else { continue };
            self.seeded_from.insert(k, (tb.generation(), Box::new(seed_codes(tb, self.cfg.min_weight, vs))));
            let eb = self.layer.allocate(k);
            eb.touch(generation);
            let voxels = eb.voxels_mut();
            for z in 0..VOXELS_PER_SIDE {
                for y in 0..VOXELS_PER_SIDE {
                    for x in 0..VOXELS_PER_SIDE {
                        let lin = linear([x, y, z]);
                        let (Some(t), Some(e)) = (tb.voxels().get(lin), voxels.get_mut(lin)) else { continue };
                        let g = k.voxel([x, y, z]);
                        let observed = t.weight >= self.cfg.min_weight && t.sdf_m.is_finite();
                        *e = EsdfVoxel { distance_m: 0.0, observed, site: [g.x, g.y, g.z] };
                        if !observed {
                            continue;
                        }
                        if t.sdf_m.abs() <= vs {
                            e.distance_m = t.sdf_m;
                            heap.push(Reverse((Dist(t.sdf_m.abs()), g)));
                        } else {
                            e.distance_m = max_d.copysign(t.sdf_m);
                        }
                    }
                }
            }
        }
        let in_region: BlockMap<BlockIndex, ()> = region.iter().map(|k| (*k, ())).collect();
        // Border voxels are sources only where one of their 26 neighbours is recomputed: the
        // others relax nothing (the wavefront stays in the recomputed blocks), and leaving them out
        // of the heap does not change the order of the rest.
        let side = VOXELS_PER_SIDE;
        let touches = |k: BlockIndex, l: [usize; 3]| {
            let span = |c: usize| {
                if c == 0 {
                    -1..=0
                } else if c == side - 1 {
                    0..=1
                } else {
                    0..=0
                }
            };
            span(l[2]).any(|dz| {
                span(l[1]).any(|dy| {
                    span(l[0]).any(|dx| (dx, dy, dz) != (0, 0, 0) && in_region.contains_key(&k.offset(dx, dy, dz)))
                })
            })
        };
        for &k in border {
            let Some(eb) = self.layer.block(k) else { continue };
            for (lin, e) in eb.voxels().iter().enumerate() {
                let l = [lin % side, (lin / side) % side, lin / (side * side)];
                if e.observed && e.distance_m.abs() < max_d && touches(k, l) {
                    heap.push(Reverse((Dist(e.distance_m.abs()), k.voxel(l))));
                }
            }
        }
        while let Some(Reverse((Dist(d), g))) = heap.pop() {
            let Some(&cur) = self.layer.voxel(g) else { continue };
            if cur.distance_m.abs() < d {
                continue;
            }
            let site = GlobalVoxelIndex::new(cur.site[0], cur.site[1], cur.site[2]);
            let Some(site_d) = self.layer.voxel(site).map(|s| s.distance_m) else { continue };
            let positive = site_d >= 0.0;
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        if (dx, dy, dz) == (0, 0, 0) {
                            continue;
                        }
                        let n = g.offset(dx, dy, dz);
                        if !in_region.contains_key(&n.block()) {
                            continue;
                        }
                        let Some(block) = self.layer.block_mut(n.block()) else { continue };
                        let Some(v) = block.voxels_mut().get_mut(linear(n.local())) else { continue };
                        if !v.observed || (v.distance_m >= 0.0) != positive {
                            continue;
                        }
                        let off = [(n.x - site.x) as f32, (n.y - site.y) as f32, (n.z - site.z) as f32];
                        let cand = site_d.abs() + vs * (off[0] * off[0] + off[1] * off[1] + off[2] * off[2]).sqrt();
                        if cand < v.distance_m.abs() && cand < max_d {
                            v.distance_m = cand.copysign(site_d);
                            v.site = [site.x, site.y, site.z];
                            heap.push(Reverse((Dist(cand), n)));
                        }
                    }
                }
            }
        }
    }
}
