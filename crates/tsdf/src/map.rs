//! The volumetric–semantic map: static TSDF, semantic layer, short-lived time-varying layer.

use chiro_types::{Label, LabelMap, Stamp};
use nalgebra::Point3;

use crate::layer::Layer;
use crate::semantic::SemanticLayer;
use crate::voxel::{DynamicVoxel, TsdfVoxel};
use crate::{BlockIndex, GlobalVoxelIndex, TsdfConfig, TsdfError};

/// What [`VolumetricMap::prune`] dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PruneStats {
    /// Blocks beyond the radius.
    pub beyond_radius: usize,
    /// Blocks over the budget (the farthest first).
    pub over_budget: usize,
}

/// The map the integrators write and the mesher, the ESDF and the scene graph read.
#[derive(Debug, Clone)]
pub struct VolumetricMap {
    cfg: TsdfConfig,
    tsdf: Layer<TsdfVoxel>,
    semantic: Option<SemanticLayer>,
    label_map: Option<LabelMap>,
    dynamic: Layer<DynamicVoxel>,
    dropped_blocks: u64,
}

impl VolumetricMap {
    /// A geometric map (no semantics).
    pub fn new(cfg: TsdfConfig) -> Result<Self, TsdfError> {
        cfg.validate()?;
        let vs = cfg.voxel_size_m;
        Ok(VolumetricMap {
            cfg,
            tsdf: Layer::new(vs),
            semantic: None,
            label_map: None,
            dynamic: Layer::new(vs),
            dropped_blocks: 0,
        })
    }

    /// A map that fuses class probabilities of `label_map`'s classes; classes whose role is
    /// time-varying go to the short-lived layer, sky is never fused.
    pub fn with_semantics(cfg: TsdfConfig, label_map: LabelMap) -> Result<Self, TsdfError> {
        let mut map = Self::new(cfg)?;
        map.semantic = Some(SemanticLayer::new(label_map.len(), map.cfg.voxel_size_m));
        map.label_map = Some(label_map);
        Ok(map)
    }

    /// The configuration.
    pub fn config(&self) -> &TsdfConfig {
        &self.cfg
    }

    /// The static TSDF layer.
    pub fn tsdf(&self) -> &Layer<TsdfVoxel> {
        &self.tsdf
    }

    /// The semantic layer (with [`VolumetricMap::with_semantics`]).
    pub fn semantic(&self) -> Option<&SemanticLayer> {
        self.semantic.as_ref()
    }

    /// The label map (with [`VolumetricMap::with_semantics`]).
    pub fn label_map(&self) -> Option<&LabelMap> {
        self.label_map.as_ref()
    }

    /// The short-lived layer of time-varying classes.
    pub fn dynamic(&self) -> &Layer<DynamicVoxel> {
        &self.dynamic
    }

    /// The most probable class of a voxel and its probability.
    pub fn label(&self, index: GlobalVoxelIndex) -> Option<(Label, f32)> {
        self.semantic.as_ref()?.label(index)
    }

    pub(crate) fn layers_mut(
        &mut self,
    ) -> (&mut Layer<TsdfVoxel>, Option<&mut SemanticLayer>, &mut Layer<DynamicVoxel>) {
        (&mut self.tsdf, self.semantic.as_mut(), &mut self.dynamic)
    }

    /// Drops every time-varying block (the paper's Figs. 14–15: discarding the person vertices
    /// removes their meshes). The static surface is untouched: time-varying pixels never enter
    /// it. Returns the blocks dropped.
    pub fn discard_dynamic(&mut self) -> usize {
        let n = self.dynamic.block_count();
        for index in self.dynamic.sorted_indices() {
            self.dynamic.remove_block(index);
        }
        n
    }

    /// Drops the time-varying blocks not observed at or after `stamp`; returns how many.
    pub fn discard_dynamic_before(&mut self, stamp: Stamp) -> usize {
        let cutoff = stamp.as_nanos();
        let stale: Vec<BlockIndex> = self
            .dynamic
            .sorted_blocks()
            .into_iter()
            .filter(|(_, b)| b.voxels().iter().all(|v| v.weight <= 0.0 || v.last_seen_ns < cutoff))
            .map(|(k, _)| k)
            .collect();
        for index in &stale {
            self.dynamic.remove_block(*index);
        }
        stale.len()
    }

    pub(crate) fn expire_dynamic(&mut self, now: Stamp) {
        let lifetime_ns = (self.cfg.dynamic_lifetime_s * 1e9) as i64;
        self.discard_dynamic_before(Stamp::from_nanos(now.as_nanos().saturating_sub(lifetime_ns)));
    }

    /// Memory bound: drops static (and semantic) blocks whose centre is farther than `radius_m`
    /// from `center`, then the farthest blocks until at most `max_blocks` remain. Counted in
    /// [`VolumetricMap::dropped_blocks`].
    pub fn prune(&mut self, center: &Point3<f64>, radius_m: f64, max_blocks: usize) -> PruneStats {
        let bs = self.tsdf.block_size_m();
        let half = nalgebra::Vector3::repeat(bs / 2.0);
        let mut by_distance: Vec<(f64, BlockIndex)> =
            self.tsdf.sorted_indices().into_iter().map(|k| ((k.origin(bs) + half - center).norm(), k)).collect();
        by_distance.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut stats = PruneStats::default();
        let mut remaining = by_distance.len();
        for (d, k) in by_distance {
            let far = d.is_nan() || d > radius_m;
            if !far && remaining <= max_blocks {
                break;
            }
            self.tsdf.remove_block(k);
            if let Some(s) = self.semantic.as_mut() {
                s.remove_block(k);
            }
            remaining -= 1;
            if far {
                stats.beyond_radius += 1;
            } else {
                stats.over_budget += 1;
            }
        }
        self.dropped_blocks += (stats.beyond_radius + stats.over_budget) as u64;
        stats
    }

    /// Blocks dropped by [`VolumetricMap::prune`] so far.
    pub fn dropped_blocks(&self) -> u64 {
        self.dropped_blocks
    }

    /// Bytes held by the voxel data of all layers.
    pub fn memory_bytes(&self) -> usize {
        self.tsdf.memory_bytes() + self.dynamic.memory_bytes() + self.semantic.as_ref().map_or(0, |s| s.memory_bytes())
    }
}
