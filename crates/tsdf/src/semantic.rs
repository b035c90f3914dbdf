//! Per-voxel class probabilities, fused in log space (the Bayesian update of Kimera-Semantics):
//! `log P(c | z_1..i) = log P(c | z_1..i−1) + log p_i(c) − normaliser`.
//!
//! Stored compactly: per voxel one i16 per class (the log-probability relative to the most
//! probable class, in 1/[`LOG_UNITS_PER_NAT`] nats, floored at −[`LOG_FLOOR_NATS`] nats so a voxel
//! can change its mind after enough contrary evidence) and a u16 observation count. That is
//! `2·C + 2` bytes per voxel: 24 for 11 classes, 66 for 32. Blocks exist only where a ray's
//! distance to the surface was within the semantic band.

use chiro_types::Label;

use crate::hash::BlockMap;
use crate::layer::{VOXELS_PER_BLOCK, linear};
use crate::{BlockIndex, GlobalVoxelIndex, VOXELS_PER_SIDE};

/// Fixed-point scale of the stored log-probabilities.
pub const LOG_UNITS_PER_NAT: f32 = 256.0;
/// Stored log-probabilities never go below −this many nats (relative to the best class).
pub const LOG_FLOOR_NATS: f32 = 40.0;
/// Per-pixel probabilities are floored at this before the log, so one confident wrong pixel
/// cannot make a class impossible.
pub const PROBABILITY_FLOOR: f32 = 1e-3;

const LOG_FLOOR_UNITS: i32 = -((LOG_FLOOR_NATS * LOG_UNITS_PER_NAT) as i32);

/// Quantised log-likelihoods of one measurement (C values), what [`SemanticBlock::fuse`] adds.
pub(crate) fn log_likelihood_units(probabilities: impl Iterator<Item = f32>, out: &mut Vec<i16>) {
    out.clear();
    out.extend(probabilities.map(|p| {
        let p = if p.is_finite() { p.clamp(PROBABILITY_FLOOR, 1.0) } else { PROBABILITY_FLOOR };
        (p.ln() * LOG_UNITS_PER_NAT).round().max(LOG_FLOOR_UNITS as f32) as i16
    }));
}

/// Class log-probabilities of one 8³ block.
#[derive(Clone)]
pub struct SemanticBlock {
    classes: usize,
    log_probs: Box<[i16]>,
    observations: Box<[u16]>,
}

impl std::fmt::Debug for SemanticBlock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SemanticBlock").field("classes", &self.classes).finish_non_exhaustive()
    }
}

impl SemanticBlock {
    pub(crate) fn new(classes: usize) -> Self {
        SemanticBlock {
            classes,
            log_probs: vec![0; classes * VOXELS_PER_BLOCK].into_boxed_slice(),
            observations: vec![0; VOXELS_PER_BLOCK].into_boxed_slice(),
        }
    }

    /// Fuses one measurement into the voxel with linear index `lin`.
    pub(crate) fn fuse(&mut self, lin: usize, log_likelihood: &[i16]) {
        let c = self.classes;
        let Some(l) = self.log_probs.get_mut(lin * c..(lin + 1) * c) else { return };
        let mut max = i32::MIN;
        let mut sums = [0i32; 64];
        let mut big: Vec<i32>;
        let acc: &mut [i32] = if c <= sums.len() {
            &mut sums[..c]
        } else {
            big = vec![0; c];
            &mut big
        };
        for ((a, &old), &ll) in acc.iter_mut().zip(l.iter()).zip(log_likelihood) {
            *a = i32::from(old) + i32::from(ll);
            max = max.max(*a);
        }
        for (dst, a) in l.iter_mut().zip(acc.iter()) {
            *dst = (a - max).max(LOG_FLOOR_UNITS) as i16;
        }
        if let Some(n) = self.observations.get_mut(lin) {
            *n = n.saturating_add(1);
        }
    }

    /// Most probable class and its probability at local coordinates; `None` if never observed.
    pub fn label(&self, local: [usize; 3]) -> Option<(Label, f32)> {
        if local.iter().any(|&c| c >= VOXELS_PER_SIDE) {
            return None;
        }
        let lin = linear(local);
        if self.observations.get(lin).copied().unwrap_or(0) == 0 {
            return None;
        }
        let l = self.log_probs.get(lin * self.classes..(lin + 1) * self.classes)?;
        let mut best = 0usize;
        let mut norm = 0.0f32;
        for (i, &v) in l.iter().enumerate() {
            if v > l[best] {
                best = i;
            }
            norm += (f32::from(v) / LOG_UNITS_PER_NAT).exp();
        }
        let conf = (f32::from(l[best]) / LOG_UNITS_PER_NAT).exp() / norm;
        Some((Label(u8::try_from(best).unwrap_or(u8::MAX)), conf))
    }

    /// Probabilities of every class at local coordinates (summing to 1); `None` if never observed.
    pub fn probabilities(&self, local: [usize; 3]) -> Option<Vec<f32>> {
        self.label(local)?;
        let lin = linear(local);
        let l = self.log_probs.get(lin * self.classes..(lin + 1) * self.classes)?;
        let e: Vec<f32> = l.iter().map(|&v| (f32::from(v) / LOG_UNITS_PER_NAT).exp()).collect();
        let s: f32 = e.iter().sum();
        Some(e.into_iter().map(|v| v / s).collect())
    }

    /// How many measurements were fused at local coordinates.
    pub fn observations(&self, local: [usize; 3]) -> u16 {
        if local.iter().any(|&c| c >= VOXELS_PER_SIDE) {
            return 0;
        }
        self.observations.get(linear(local)).copied().unwrap_or(0)
    }
}

/// The semantic layer: [`SemanticBlock`]s by block index, only near surfaces.
#[derive(Debug, Clone)]
pub struct SemanticLayer {
    classes: usize,
    voxel_size_m: f64,
    blocks: BlockMap<BlockIndex, SemanticBlock>,
}

impl SemanticLayer {
    pub(crate) fn new(classes: usize, voxel_size_m: f64) -> Self {
        SemanticLayer { classes, voxel_size_m, blocks: BlockMap::default() }
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Stored bytes per voxel for `classes` classes: `2·classes + 2`.
    pub const fn bytes_per_voxel(classes: usize) -> usize {
        2 * classes + 2
    }

    /// Number of allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Block indices, sorted.
    pub fn sorted_indices(&self) -> Vec<BlockIndex> {
        let mut v: Vec<BlockIndex> = self.blocks.keys().copied().collect();
        v.sort_unstable();
        v
    }

    /// The block at an index.
    pub fn block(&self, index: BlockIndex) -> Option<&SemanticBlock> {
        self.blocks.get(&index)
    }

    /// Most probable class and its probability at a voxel; `None` where never observed.
    pub fn label(&self, index: GlobalVoxelIndex) -> Option<(Label, f32)> {
        self.blocks.get(&index.block())?.label(index.local())
    }

    /// Most probable class and its probability at the voxel containing a point.
    pub fn label_at_point(&self, p: &nalgebra::Point3<f64>) -> Option<(Label, f32)> {
        self.label(GlobalVoxelIndex::containing(p, self.voxel_size_m)?)
    }

    /// Bytes held by the blocks.
    pub fn memory_bytes(&self) -> usize {
        self.blocks.len() * VOXELS_PER_BLOCK * Self::bytes_per_voxel(self.classes)
    }

    pub(crate) fn take_block(&mut self, index: BlockIndex) -> Option<SemanticBlock> {
        self.blocks.remove(&index)
    }

    pub(crate) fn put_block(&mut self, index: BlockIndex, block: SemanticBlock) {
        self.blocks.insert(index, block);
    }

    pub(crate) fn block_or_new(&mut self, index: BlockIndex) -> &mut SemanticBlock {
        let c = self.classes;
        self.blocks.entry(index).or_insert_with(|| SemanticBlock::new(c))
    }

    pub(crate) fn remove_block(&mut self, index: BlockIndex) -> bool {
        self.blocks.remove(&index).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_space_fusion_matches_bayes() {
        let mut b = SemanticBlock::new(3);
        let mut ll = Vec::new();
        let obs = [[0.6f32, 0.3, 0.1], [0.2, 0.7, 0.1], [0.5, 0.4, 0.1]];
        for o in obs {
            log_likelihood_units(o.into_iter(), &mut ll);
            b.fuse(0, &ll);
        }
        // Bayes with a uniform prior: product of likelihoods, normalised.
        let prod: Vec<f32> = (0..3).map(|c| obs.iter().map(|o| o[c]).product()).collect();
        let s: f32 = prod.iter().sum();
        let p = b.probabilities([0, 0, 0]).unwrap();
        for c in 0..3 {
            assert!((p[c] - prod[c] / s).abs() < 2e-3, "{p:?} vs {prod:?}");
        }
        let (label, conf) = b.label([0, 0, 0]).unwrap();
        assert_eq!(label, Label(1));
        assert!((conf - prod[1] / s).abs() < 2e-3);
        assert_eq!(b.observations([0, 0, 0]), 3);
        assert!(b.label([1, 0, 0]).is_none());
    }

    #[test]
    fn floor_keeps_voxel_revisable_and_nan_is_safe() {
        let mut b = SemanticBlock::new(2);
        let mut ll = Vec::new();
        log_likelihood_units([1.0f32, 0.0].into_iter(), &mut ll);
        for _ in 0..1000 {
            b.fuse(5, &ll);
        }
        log_likelihood_units([0.0f32, 1.0].into_iter(), &mut ll);
        for _ in 0..7 {
            b.fuse(5, &ll);
        }
        assert_eq!(b.label([5, 0, 0]).unwrap().0, Label(1));
        log_likelihood_units([f32::NAN, f32::INFINITY].into_iter(), &mut ll);
        b.fuse(5, &ll);
        assert!(b.label([5, 0, 0]).unwrap().1.is_finite());
    }

    #[test]
    fn bytes_per_voxel() {
        assert_eq!(SemanticLayer::bytes_per_voxel(11), 24);
        assert_eq!(SemanticLayer::bytes_per_voxel(32), 66);
    }
}
