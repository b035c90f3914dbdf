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
//! what the TSDF changes since its last call can reach: the changed blocks dilated by the blocks
//! [`EsdfConfig::max_distance_m`] spans, seeded from the stored distances of the blocks around
//! them. This is a local re-computation, not voxblox's raise/lower wavefronts (which repair
//! voxel by voxel); its cost follows the change, not the map, and it is tested against the full
//! recomputation.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::Point3;

use crate::hash::BlockMap;
use crate::layer::{Layer, linear};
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
    /// The TSDF generation the last [`Esdf::update_incremental`] saw.
    seen_generation: u64,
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
        Esdf { cfg, layer: Layer::new(voxel_size_m), seen_generation: 0 }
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
        self.seen_generation = tsdf.generation();
        region.len()
    }

    /// The incremental update: only the blocks of the region around `center` that a TSDF change
    /// since the last call can affect are recomputed — the changed blocks (changed TSDF, new to
    /// the region, or gone from the TSDF) dilated by as many blocks as
    /// [`EsdfConfig::max_distance_m`] spans, plus one; the region's other blocks keep their
    /// distances and seed the recomputation from its border. Distances beyond
    /// `max_distance_m` saturate, so no change reaches farther, and the result is what
    /// [`Esdf::update`] computes over the whole region up to the order in which equal-distance
    /// sites are taken (tested against it).
    pub fn update_incremental(
        &mut self,
        tsdf: &Layer<TsdfVoxel>,
        center: &Point3<f64>,
        radius_m: f64,
    ) -> EsdfUpdateStats {
        let region = Self::region(tsdf, center, radius_m);
        let in_region: BlockMap<BlockIndex, ()> = region.iter().map(|k| (*k, ())).collect();
        let mut changed: Vec<BlockIndex> = region
            .iter()
            .copied()
            .filter(|k| {
                tsdf.block(*k).is_some_and(|b| b.generation() > self.seen_generation) || self.layer.block(*k).is_none()
            })
            .collect();
        // ESDF blocks whose TSDF block was pruned: drop them, their neighbours must be redone.
        for k in self.layer.sorted_indices() {
            if tsdf.block(k).is_none() {
                self.layer.take_block(k);
                changed.push(k);
            }
        }
        let mut stats =
            EsdfUpdateStats { region_blocks: region.len(), changed_blocks: changed.len(), ..Default::default() };
        self.seen_generation = tsdf.generation();
        if changed.is_empty() {
            return stats;
        }
        // Dilate: every region block within `steps` blocks (Chebyshev) of a change. A border
        // block is then more than `max_distance_m` from every changed voxel, so no site it holds
        // lies in a changed block.
        let bs = tsdf.block_size_m() as f32;
        let steps = (self.cfg.max_distance_m / bs).ceil() as i32 + 1;
        let affected: BlockMap<BlockIndex, ()> = region
            .iter()
            .copied()
            .filter(|k| {
                changed.iter().any(|c| (k.x - c.x).abs().max((k.y - c.y).abs()).max((k.z - c.z).abs()) <= steps)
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
        for &k in border {
            let Some(eb) = self.layer.block(k) else { continue };
            for (lin, e) in eb.voxels().iter().enumerate() {
                if e.observed && e.distance_m.abs() < max_d {
                    let g = k.voxel([lin % 8, (lin / 8) % 8, lin / 64]);
                    heap.push(Reverse((Dist(e.distance_m.abs()), g)));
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
