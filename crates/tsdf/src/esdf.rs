//! A Euclidean signed distance field computed from the TSDF, for navigation and for the scene
//! graph's free-space segmentation.
//!
//! # API
//!
//! - [`Esdf::new`] with an [`EsdfConfig`]; [`Esdf::update`]`(tsdf, center, radius_m)` recomputes
//!   every block of the TSDF whose centre is within `radius_m` of `center` (the robot) and leaves
//!   the blocks beyond as they were; call it after integrating, as often as navigation needs.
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
//! site itself, so it is within about one voxel of the true Euclidean distance. The update is a
//! recomputation of the region, not voxblox's raise/lower incremental scheme.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::Point3;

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
}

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
        Esdf { cfg, layer: Layer::new(voxel_size_m) }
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

    /// Recomputes the blocks of `tsdf` within `radius_m` of `center`; returns how many.
    pub fn update(&mut self, tsdf: &Layer<TsdfVoxel>, center: &Point3<f64>, radius_m: f64) -> usize {
        let bs = tsdf.block_size_m();
        let reach = radius_m + bs * 3f64.sqrt() / 2.0;
        let half = nalgebra::Vector3::repeat(bs / 2.0);
        let region: Vec<BlockIndex> =
            tsdf.sorted_indices().into_iter().filter(|k| (k.origin(bs) + half - center).norm() <= reach).collect();
        let generation = self.layer.next_generation();
        let vs = tsdf.voxel_size_m() as f32;
        let max_d = self.cfg.max_distance_m;
        let mut heap: BinaryHeap<Reverse<(Dist, GlobalVoxelIndex)>> = BinaryHeap::new();
        for &k in &region {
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
        let in_region: crate::hash::BlockMap<BlockIndex, ()> = region.iter().map(|k| (*k, ())).collect();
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
        region.len()
    }
}
