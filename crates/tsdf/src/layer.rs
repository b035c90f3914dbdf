//! `Layer<V>`: hashed blocks of 8×8×8 plain-data voxels.

use nalgebra::Point3;

use crate::hash::BlockMap;
use crate::{BlockIndex, GlobalVoxelIndex, VOXELS_PER_SIDE};

/// Voxels in one block (8³).
pub const VOXELS_PER_BLOCK: usize = VOXELS_PER_SIDE * VOXELS_PER_SIDE * VOXELS_PER_SIDE;

/// The linear index of local voxel coordinates: x fastest, then y, then z.
#[inline]
pub(crate) const fn linear(local: [usize; 3]) -> usize {
    local[0] + VOXELS_PER_SIDE * (local[1] + VOXELS_PER_SIDE * local[2])
}

/// An 8×8×8 block of voxels.
#[derive(Clone)]
pub struct Block<V> {
    voxels: Box<[V; VOXELS_PER_BLOCK]>,
    generation: u64,
}

impl<V: std::fmt::Debug> std::fmt::Debug for Block<V> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Block").field("generation", &self.generation).finish_non_exhaustive()
    }
}

impl<V: Copy + Default> Block<V> {
    pub(crate) fn new(generation: u64) -> Self {
        Block { voxels: Box::new([V::default(); VOXELS_PER_BLOCK]), generation }
    }
}

impl<V> Block<V> {
    /// The voxel at local coordinates (each in 0..8); `None` outside.
    #[inline]
    pub fn voxel(&self, local: [usize; 3]) -> Option<&V> {
        if local.iter().any(|&c| c >= VOXELS_PER_SIDE) {
            return None;
        }
        self.voxels.get(linear(local))
    }

    /// All 512 voxels, x fastest, then y, then z.
    pub fn voxels(&self) -> &[V; VOXELS_PER_BLOCK] {
        &self.voxels
    }

    /// The layer generation in which this block last changed.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    #[inline]
    pub(crate) fn voxels_mut(&mut self) -> &mut [V; VOXELS_PER_BLOCK] {
        &mut self.voxels
    }

    pub(crate) fn touch(&mut self, generation: u64) {
        self.generation = self.generation.max(generation);
    }
}

/// A sparse volume of voxels `V` in hashed 8³ blocks, allocated on demand.
#[derive(Clone)]
pub struct Layer<V> {
    voxel_size_m: f64,
    blocks: BlockMap<BlockIndex, Block<V>>,
    generation: u64,
}

impl<V> std::fmt::Debug for Layer<V> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Layer")
            .field("voxel_size_m", &self.voxel_size_m)
            .field("blocks", &self.blocks.len())
            .field("generation", &self.generation)
            .finish()
    }
}

impl<V: Copy + Default> Layer<V> {
    /// An empty layer (the voxel size is taken as given; [`crate::TsdfConfig::validate`] checks it).
    pub fn new(voxel_size_m: f64) -> Self {
        Layer { voxel_size_m, blocks: BlockMap::default(), generation: 0 }
    }

    /// Voxel edge, m.
    pub fn voxel_size_m(&self) -> f64 {
        self.voxel_size_m
    }

    /// Block edge, m.
    pub fn block_size_m(&self) -> f64 {
        self.voxel_size_m * VOXELS_PER_SIDE as f64
    }

    /// The current generation: it grows by one per integrated frame (and per pruning); a block
    /// changed in generation g has [`Block::generation`] g.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Opens a new generation (what the integrators do once per frame) and returns it.
    pub fn next_generation(&mut self) -> u64 {
        self.generation += 1;
        self.generation
    }

    /// Number of allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// `true` when no block is allocated.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// The block at an index, if allocated.
    pub fn block(&self, index: BlockIndex) -> Option<&Block<V>> {
        self.blocks.get(&index)
    }

    /// The voxel at a global index, if its block is allocated.
    pub fn voxel(&self, index: GlobalVoxelIndex) -> Option<&V> {
        self.blocks.get(&index.block())?.voxel(index.local())
    }

    /// The voxel containing a point, if its block is allocated.
    pub fn voxel_at_point(&self, p: &Point3<f64>) -> Option<&V> {
        self.voxel(GlobalVoxelIndex::containing(p, self.voxel_size_m)?)
    }

    /// Block indices in sorted order.
    pub fn sorted_indices(&self) -> Vec<BlockIndex> {
        let mut v: Vec<BlockIndex> = self.blocks.keys().copied().collect();
        v.sort_unstable();
        v
    }

    /// Blocks in sorted index order.
    pub fn sorted_blocks(&self) -> Vec<(BlockIndex, &Block<V>)> {
        let mut v: Vec<(BlockIndex, &Block<V>)> = self.blocks.iter().map(|(k, b)| (*k, b)).collect();
        v.sort_unstable_by_key(|(k, _)| *k);
        v
    }

    /// Blocks changed after generation `since`, sorted.
    pub fn changed_since(&self, since: u64) -> Vec<BlockIndex> {
        let mut v: Vec<BlockIndex> =
            self.blocks.iter().filter(|(_, b)| b.generation > since).map(|(k, _)| *k).collect();
        v.sort_unstable();
        v
    }

    /// Bytes held by the blocks (voxel arrays plus the map's per-entry share).
    pub fn memory_bytes(&self) -> usize {
        self.blocks.capacity() * (std::mem::size_of::<BlockIndex>() + std::mem::size_of::<Block<V>>() + 1)
            + self.blocks.len() * std::mem::size_of::<[V; VOXELS_PER_BLOCK]>()
    }

    /// The block at an index, allocated (with default voxels) when absent.
    pub fn allocate(&mut self, index: BlockIndex) -> &mut Block<V> {
        let g = self.generation;
        self.blocks.entry(index).or_insert_with(|| Block::new(g))
    }

    /// A mutable voxel by global index, allocating its block; marks the block changed in the
    /// current generation (the integrators open a new generation per frame; a writer outside them
    /// that wants consumers to notice calls [`Layer::next_generation`] first).
    pub fn voxel_mut(&mut self, index: GlobalVoxelIndex) -> &mut V {
        let g = self.generation;
        let block = self.allocate(index.block());
        block.touch(g);
        &mut block.voxels_mut()[linear(index.local())]
    }

    /// Removes a block; its neighbours below it (whose meshes read its voxels) are marked changed.
    pub fn remove_block(&mut self, index: BlockIndex) -> Option<Block<V>> {
        let removed = self.blocks.remove(&index)?;
        let g = self.next_generation();
        for (dx, dy, dz) in NEGATIVE_NEIGHBOURS {
            if let Some(b) = self.blocks.get_mut(&index.offset(dx, dy, dz)) {
                b.touch(g);
            }
        }
        Some(removed)
    }

    /// Block indices in the map's (deterministic, unsorted) order.
    pub(crate) fn keys(&self) -> impl Iterator<Item = BlockIndex> + '_ {
        self.blocks.keys().copied()
    }

    pub(crate) fn block_mut(&mut self, index: BlockIndex) -> Option<&mut Block<V>> {
        self.blocks.get_mut(&index)
    }

    pub(crate) fn take_block(&mut self, index: BlockIndex) -> Option<Block<V>> {
        self.blocks.remove(&index)
    }

    pub(crate) fn put_block(&mut self, index: BlockIndex, block: Block<V>) {
        self.blocks.insert(index, block);
    }
}

/// The seven blocks whose marching cubes read a block's voxels (the block's faces at −x, −y, −z).
pub(crate) const NEGATIVE_NEIGHBOURS: [(i32, i32, i32); 7] =
    [(-1, 0, 0), (0, -1, 0), (0, 0, -1), (-1, -1, 0), (-1, 0, -1), (0, -1, -1), (-1, -1, -1)];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TsdfVoxel;

    #[test]
    fn voxel_access_by_index_and_point() {
        let mut layer = Layer::<TsdfVoxel>::new(0.1);
        let idx = GlobalVoxelIndex::new(-1, 9, 3);
        layer.voxel_mut(idx).sdf_m = 0.25;
        assert_eq!(layer.block_count(), 1);
        assert_eq!(layer.voxel(idx).map(|v| v.sdf_m), Some(0.25));
        assert_eq!(layer.voxel_at_point(&Point3::new(-0.05, 0.95, 0.35)).map(|v| v.sdf_m), Some(0.25));
        assert!(layer.voxel(GlobalVoxelIndex::new(100, 0, 0)).is_none());
        assert_eq!(layer.sorted_indices(), vec![BlockIndex::new(-1, 1, 0)]);
    }

    #[test]
    fn sorted_iteration_and_change_tracking() {
        let mut layer = Layer::<TsdfVoxel>::new(0.1);
        for x in [5, -3, 0, 2] {
            layer.allocate(BlockIndex::new(x, 0, 0));
        }
        let keys: Vec<i32> = layer.sorted_blocks().iter().map(|(k, _)| k.x).collect();
        assert_eq!(keys, vec![-3, 0, 2, 5]);
        let g = layer.next_generation();
        layer.voxel_mut(GlobalVoxelIndex::new(16, 0, 0)).weight = 1.0;
        assert_eq!(layer.changed_since(g - 1), vec![BlockIndex::new(2, 0, 0)]);
        layer.remove_block(BlockIndex::new(2, 0, 0));
        assert!(layer.block(BlockIndex::new(2, 0, 0)).is_none());
        // Removing block 2 marks block 1? It is absent; the allocated neighbour below is none.
        assert!(layer.changed_since(g).is_empty());
    }
}
