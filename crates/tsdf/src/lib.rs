//! Volumetric–semantic reconstruction (paper sections 5.2 and 6.2, Eqs. 9–13): a voxel-hashed
//! truncated signed distance field with color and per-voxel class probabilities, integrated by
//! packaged raycasting, meshed by marching cubes, with an ESDF for the scene graph.
//!
//! # What is here
//!
//! - [`Layer<V>`]: hashed [`Block<V>`]s of 8×8×8 plain-data voxels ([`VOXELS_PER_SIDE`]),
//!   allocated on demand. Voxels are addressed by [`GlobalVoxelIndex`] or by point
//!   ([`Layer::voxel_at_point`]); blocks iterate in sorted [`BlockIndex`] order
//!   ([`Layer::sorted_blocks`]). Every block carries the layer generation in which it last
//!   changed ([`Block::generation`]) so consumers (mesher, ESDF, scene graph) can each find what
//!   changed since they last looked without mutating the layer.
//! - [`VolumetricMap`]: the static TSDF layer ([`TsdfVoxel`]: signed distance, weight, color), the
//!   semantic layer ([`SemanticLayer`], allocated only near surfaces) and the short-lived layer of
//!   time-varying classes ([`DynamicVoxel`]: person, animal, agent, with the time seen).
//! - Three integrators with the same volume semantics: [`ProjectiveIntegrator`] (the fast one:
//!   blocks allocated from the depth points' truncation bands, then every voxel of every block in
//!   view projected into the depth image, as Open3D and nvblox do; see [`projective`]),
//!   [`MergedIntegrator`] (the paper's packaged raycasting, voxblox's "merged": one ray per end
//!   voxel bundle) and [`ReferenceIntegrator`] (one ray per pixel, sequential: the simple
//!   reference the fast ones are tested against). The two parallel ones use rayon with one
//!   writer per block and are byte-identical for any thread count.
//!   Sign and truncation follow Eqs. 9–10 with the distance measured along the ray; weights are
//!   Eq. 11's constant 1 (or voxblox's 1/z² with drop-off behind the surface, [`WeightMode`]),
//!   summed and capped at W_max (Eq. 12) and fused by the running average of Eq. 13. How much
//!   free space a ray marks is [`FreeSpace`]: the band only, also inside existing blocks (as
//!   Open3D does), or the whole ray (which the ESDF needs).
//! - [`Mesher`]: incremental marching cubes over the blocks changed since its last call, one
//!   [`BlockMesh`] per block with per-vertex color and label; [`write_ply`] (binary or ASCII,
//!   read back by Open3D and by MeshLab in the tests).
//! - [`Esdf`]: a Euclidean distance field computed from the TSDF around a point (site
//!   propagation, see [`esdf`]), fully ([`Esdf::update`]) or only around the voxels whose seeds
//!   changed since the last call ([`Esdf::update_incremental`]); [`Esdf::distance_at`] answers
//!   queries.
//! - A memory bound: [`VolumetricMap::prune`] drops blocks beyond a radius or over a budget and
//!   counts them.
//!
//! # Reading the map (for the scene graph)
//!
//! - [`VolumetricMap::tsdf`] → [`Layer<TsdfVoxel>`]: [`Layer::voxel`] by [`GlobalVoxelIndex`],
//!   [`Layer::voxel_at_point`], [`Layer::sorted_blocks`] / [`Layer::sorted_indices`] in
//!   [`BlockIndex`] order, [`Layer::changed_since`] a generation.
//! - Semantics: [`VolumetricMap::label`] (argmax class and its probability per voxel),
//!   [`SemanticLayer::label_at_point`], [`SemanticBlock::probabilities`].
//! - Time-varying things: [`VolumetricMap::dynamic`] ([`DynamicVoxel`] with `label` and
//!   `last_seen_ns`), [`VolumetricMap::discard_dynamic`].
//! - Meshes: [`Mesher::update`] returns the re-meshed blocks, [`Mesher::mesh`] per block,
//!   [`Mesher::combined`] for export.
//! - Distances: [`Esdf::update`] then [`Esdf::distance`] / [`Esdf::distance_at`] (see [`esdf`]).
//!
//! Deviations from the paper's text, on purpose: the stored distance is in metres
//! (`truncation_m · tsdf_i` of Eq. 10, so the mesh and the ESDF need no rescale); Eq. 13 divides
//! by the uncapped weight sum `W_{i−1} + w_i` (dividing by the capped W_i would stop being an
//! average once the cap is reached); Eq. 9's distance is the projection of `p − x` on the ray,
//! which equals Eq. 9 for voxel centres on the ray and does not flip sign for centres beside it.
//!
//! ```
//! use chiro_tsdf::{DepthFrame, Depth, MergedIntegrator, Mesher, TsdfConfig, VolumetricMap};
//! use chiro_types::{DepthMm, ImageView, PinholeCamera, Stamp, Transform};
//!
//! let cfg = TsdfConfig { voxel_size_m: 0.05, truncation_m: 0.15, ..TsdfConfig::default() };
//! cfg.validate().unwrap();
//! // A 64×48 camera looking at a wall 1 m ahead.
//! let camera = PinholeCamera::new(64, 48, 60.0, 60.0, 32.0, 24.0).unwrap();
//! let depth: Vec<u8> = std::iter::repeat(1000u16.to_le_bytes()).take(64 * 48).flatten().collect();
//! let frame = DepthFrame {
//!     depth: Depth::Mm(ImageView::<DepthMm>::tight(64, 48, &depth).unwrap()),
//!     color: None,
//!     camera,
//!     world_from_camera: Transform::identity(),
//!     stamp: Stamp::from_secs_f64(0.0),
//! };
//! let mut map = VolumetricMap::new(cfg.clone()).unwrap();
//! let mut integrator = MergedIntegrator::new(cfg);
//! let stats = integrator.integrate(&mut map, &frame, None).unwrap();
//! assert_eq!(stats.pixels_integrated, 64 * 48);
//! // The voxel centred 2.5 cm in front of the wall holds +2.5 cm.
//! let v = map.tsdf().voxel_at_point(&nalgebra::Point3::new(0.025, 0.025, 0.975)).unwrap();
//! assert!((v.sdf_m - 0.025).abs() < 1e-3 && v.weight > 0.0);
//! let mut mesher = Mesher::default();
//! mesher.update(map.tsdf(), map.semantic());
//! assert!(mesher.triangle_count() > 0);
//! ```
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod esdf;
mod frame;
mod hash;
mod integrate;
mod layer;
mod map;
pub mod mesh;
pub mod projective;
mod rays;
mod semantic;
mod voxel;

pub use esdf::{Esdf, EsdfConfig, EsdfUpdateStats, EsdfVoxel};
pub use frame::{Depth, DepthFrame};
pub use integrate::{IntegrationStats, MergedIntegrator, ReferenceIntegrator};
pub use layer::{Block, Layer, VOXELS_PER_BLOCK};
pub use map::{PruneStats, VolumetricMap};
pub use mesh::{BlockMesh, Mesher, PlyFormat, write_ply};
pub use projective::{DEFAULT_ALLOCATION_STRIDE, ProjectiveIntegrator};
pub use semantic::{SemanticBlock, SemanticLayer};
pub use voxel::{DynamicVoxel, SdfVoxel, TsdfVoxel};

/// Voxels along each edge of a block (blocks are 8×8×8 voxels).
pub const VOXELS_PER_SIDE: usize = 8;

/// What can go wrong in the TSDF.
#[derive(Debug, thiserror::Error)]
pub enum TsdfError {
    /// A configuration value is out of range.
    #[error("tsdf config: `{field}` = {value} is invalid: {why}")]
    Config {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The allowed range.
        why: &'static str,
    },
    /// Two inputs of one frame do not match in size.
    #[error("frame at {stamp_ns} ns: {what} is {found_w}x{found_h}, the camera is {expected_w}x{expected_h}")]
    SizeMismatch {
        /// The frame's stamp.
        stamp_ns: i64,
        /// Which input.
        what: &'static str,
        /// Width found.
        found_w: u32,
        /// Height found.
        found_h: u32,
        /// Camera width.
        expected_w: u32,
        /// Camera height.
        expected_h: u32,
    },
    /// The camera intrinsics are unusable.
    #[error("frame at {stamp_ns} ns: {source}")]
    Camera {
        /// The frame's stamp.
        stamp_ns: i64,
        /// The cause.
        source: chiro_types::camera::CameraError,
    },
    /// The pose has a non-finite entry.
    #[error("frame at {stamp_ns} ns: world_from_camera is not finite: {pose}")]
    Pose {
        /// The frame's stamp.
        stamp_ns: i64,
        /// The pose, printed.
        pose: String,
    },
    /// The class probabilities do not fit the map's label map.
    #[error("frame at {stamp_ns} ns: probabilities have {found} classes, the label map has {expected}")]
    Classes {
        /// The frame's stamp.
        stamp_ns: i64,
        /// Classes in the probabilities.
        found: usize,
        /// Classes in the label map.
        expected: usize,
    },
    /// Probabilities were given to a map built without a label map.
    #[error(
        "frame at {stamp_ns} ns: probabilities given but the map has no label map (use VolumetricMap::with_semantics)"
    )]
    NoSemantics {
        /// The frame's stamp.
        stamp_ns: i64,
    },
    /// Writing a mesh failed.
    #[error("writing PLY: {0}")]
    Io(#[from] std::io::Error),
}

/// The integer index of a block in the hash map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BlockIndex {
    /// x index.
    pub x: i32,
    /// y index.
    pub y: i32,
    /// z index.
    pub z: i32,
}

impl BlockIndex {
    /// A block index.
    pub const fn new(x: i32, y: i32, z: i32) -> Self {
        BlockIndex { x, y, z }
    }

    /// The block that contains a point (floor division, so −0.01 m is in block −1).
    pub fn containing(p: &nalgebra::Point3<f64>, block_size_m: f64) -> Self {
        let f = |v: f64| (v / block_size_m).floor() as i32;
        BlockIndex { x: f(p.x), y: f(p.y), z: f(p.z) }
    }

    /// The block's minimum corner in metres.
    pub fn origin(&self, block_size_m: f64) -> nalgebra::Point3<f64> {
        nalgebra::Point3::new(f64::from(self.x), f64::from(self.y), f64::from(self.z)) * block_size_m
    }

    /// The global index of the block's voxel at local coordinates (each in 0..8).
    pub fn voxel(&self, local: [usize; 3]) -> GlobalVoxelIndex {
        let side = VOXELS_PER_SIDE as i32;
        GlobalVoxelIndex::new(
            self.x * side + local[0] as i32,
            self.y * side + local[1] as i32,
            self.z * side + local[2] as i32,
        )
    }

    /// The index offset by `(dx, dy, dz)` blocks.
    pub const fn offset(&self, dx: i32, dy: i32, dz: i32) -> Self {
        BlockIndex { x: self.x + dx, y: self.y + dy, z: self.z + dz }
    }
}

/// The integer index of a voxel in the whole volume: voxel `(x, y, z)` covers
/// `[x·s, (x+1)·s) × …` for voxel size `s`, its centre is at `(x + ½)·s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct GlobalVoxelIndex {
    /// x index.
    pub x: i32,
    /// y index.
    pub y: i32,
    /// z index.
    pub z: i32,
}

impl GlobalVoxelIndex {
    /// A voxel index.
    pub const fn new(x: i32, y: i32, z: i32) -> Self {
        GlobalVoxelIndex { x, y, z }
    }

    /// The voxel that contains a point; `None` for a non-finite point or one beyond ±2³¹ voxels.
    pub fn containing(p: &nalgebra::Point3<f64>, voxel_size_m: f64) -> Option<Self> {
        let f = |v: f64| {
            let q = (v / voxel_size_m).floor();
            (q.is_finite() && q >= f64::from(i32::MIN) && q <= f64::from(i32::MAX)).then_some(q as i32)
        };
        Some(GlobalVoxelIndex { x: f(p.x)?, y: f(p.y)?, z: f(p.z)? })
    }

    /// The block holding this voxel.
    pub const fn block(&self) -> BlockIndex {
        BlockIndex { x: self.x >> 3, y: self.y >> 3, z: self.z >> 3 }
    }

    /// Local coordinates inside its block, each in 0..8.
    pub const fn local(&self) -> [usize; 3] {
        [(self.x & 7) as usize, (self.y & 7) as usize, (self.z & 7) as usize]
    }

    /// The voxel's centre in metres.
    pub fn center(&self, voxel_size_m: f64) -> nalgebra::Point3<f64> {
        nalgebra::Point3::new(
            (f64::from(self.x) + 0.5) * voxel_size_m,
            (f64::from(self.y) + 0.5) * voxel_size_m,
            (f64::from(self.z) + 0.5) * voxel_size_m,
        )
    }

    /// The index offset by `(dx, dy, dz)` voxels.
    pub const fn offset(&self, dx: i32, dy: i32, dz: i32) -> Self {
        GlobalVoxelIndex { x: self.x + dx, y: self.y + dy, z: self.z + dz }
    }
}

/// How a measurement's weight `w_i(x)` is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightMode {
    /// Eq. 11: 1 for every voxel in view.
    #[default]
    Constant,
    /// voxblox's: 1/z² for a point at depth z, dropping linearly to 0 between one voxel and the
    /// truncation distance behind the surface.
    InverseSquareDepth,
}

/// Which voxels in front of the surface a ray updates (with distance +truncation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FreeSpace {
    /// Only the truncation band around the surface point: fastest; spurious surfaces are never
    /// erased by later views.
    Band,
    /// The band, plus the free space the ray crosses inside blocks that already exist (what
    /// Open3D's VoxelBlockGrid does): erases spurious surfaces without allocating free space.
    AllocatedBlocks,
    /// The whole ray from the camera, allocating blocks along it: the ESDF needs this to know
    /// free space away from surfaces.
    #[default]
    Carve,
}

/// TSDF parameters (paper section 6.2 settings are given in each field's doc).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TsdfConfig {
    /// Voxel edge, m (paper: 0.20 EuRoC, 0.15 uHumans2/KITTI, 0.30 drone). Default 0.05.
    pub voxel_size_m: f64,
    /// Truncation distance, m (paper: 1.0 EuRoC, 2 voxels for uHumans2/KITTI). Default 0.15.
    pub truncation_m: f64,
    /// Depth readings beyond this are not integrated, m (paper: 6 EuRoC, 10 uHumans2/KITTI,
    /// 5 drone). Default 5.
    pub max_ray_length_m: f64,
    /// Depth readings closer than this are not integrated, m. Default 0.1.
    pub min_ray_length_m: f64,
    /// Weight cap W_max (paper: 10 000).
    pub max_weight: f64,
    /// How the per-measurement weight is chosen. Default: Eq. 11's constant.
    pub weight_mode: WeightMode,
    /// Which free space the rays mark. Default [`FreeSpace::Carve`] (the ESDF needs it).
    pub free_space: FreeSpace,
    /// Class probabilities are fused into voxels within this many voxels of the surface (the
    /// semantic layer exists only there). Default 2.
    pub semantic_band_voxels: f64,
    /// Time-varying classes (person, animal, agent) not seen for this long are dropped, s.
    /// Default 5.
    pub dynamic_lifetime_s: f64,
}

impl Default for TsdfConfig {
    fn default() -> Self {
        TsdfConfig {
            voxel_size_m: 0.05,
            truncation_m: 0.15,
            max_ray_length_m: 5.0,
            min_ray_length_m: 0.1,
            max_weight: 10_000.0,
            weight_mode: WeightMode::Constant,
            free_space: FreeSpace::Carve,
            semantic_band_voxels: 2.0,
            dynamic_lifetime_s: 5.0,
        }
    }
}

impl TsdfConfig {
    /// Block edge length, m.
    pub fn block_size_m(&self) -> f64 {
        self.voxel_size_m * VOXELS_PER_SIDE as f64
    }

    /// Positive range checks (so NaN fails).
    pub fn validate(&self) -> Result<(), TsdfError> {
        let checks: [(&'static str, f64, bool, &'static str); 7] = [
            ("voxel_size_m", self.voxel_size_m, self.voxel_size_m > 1e-4 && self.voxel_size_m <= 10.0, "in (1e-4, 10]"),
            (
                "truncation_m",
                self.truncation_m,
                self.truncation_m >= self.voxel_size_m && self.truncation_m <= 100.0 * self.voxel_size_m,
                ">= voxel_size_m and <= 100 voxels",
            ),
            (
                "max_ray_length_m",
                self.max_ray_length_m,
                self.max_ray_length_m > 0.0 && self.max_ray_length_m <= 1000.0,
                "in (0, 1000]",
            ),
            (
                "min_ray_length_m",
                self.min_ray_length_m,
                self.min_ray_length_m >= 0.0 && self.min_ray_length_m < self.max_ray_length_m,
                ">= 0 and < max_ray_length_m",
            ),
            ("max_weight", self.max_weight, self.max_weight >= 1.0 && self.max_weight <= 1e9, "in [1, 1e9]"),
            (
                "semantic_band_voxels",
                self.semantic_band_voxels,
                self.semantic_band_voxels >= 0.5 && self.semantic_band_voxels <= 100.0,
                "in [0.5, 100]",
            ),
            (
                "dynamic_lifetime_s",
                self.dynamic_lifetime_s,
                self.dynamic_lifetime_s >= 0.0 && self.dynamic_lifetime_s <= 1e6,
                "in [0, 1e6]",
            ),
        ];
        for (field, value, ok, why) in checks {
            if !ok {
                return Err(TsdfError::Config { field, value, why });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_indexing() {
        let s = 0.4;
        assert_eq!(BlockIndex::containing(&nalgebra::Point3::new(0.0, 0.39, -0.41), s), BlockIndex::new(0, 0, -2));
        let b = BlockIndex::new(-3, 2, 0);
        assert_eq!(BlockIndex::containing(&(b.origin(s) + nalgebra::Vector3::repeat(0.01)), s), b);
    }

    #[test]
    fn voxel_indexing_is_floor_division() {
        let v = GlobalVoxelIndex::containing(&nalgebra::Point3::new(-0.01, 0.0, 0.159), 0.02).unwrap();
        assert_eq!(v, GlobalVoxelIndex::new(-1, 0, 7));
        assert_eq!(v.block(), BlockIndex::new(-1, 0, 0));
        assert_eq!(v.local(), [7, 0, 7]);
        assert_eq!(v.block().voxel(v.local()), v);
        assert!(GlobalVoxelIndex::containing(&nalgebra::Point3::new(f64::NAN, 0.0, 0.0), 0.02).is_none());
        assert!(GlobalVoxelIndex::containing(&nalgebra::Point3::new(1e12, 0.0, 0.0), 0.02).is_none());
    }

    #[test]
    fn config_validation() {
        assert!(TsdfConfig::default().validate().is_ok());
        let nan = TsdfConfig { voxel_size_m: f64::NAN, ..TsdfConfig::default() };
        assert!(matches!(nan.validate(), Err(TsdfError::Config { field: "voxel_size_m", .. })));
        let thin = TsdfConfig { truncation_m: 0.01, ..TsdfConfig::default() };
        assert!(matches!(thin.validate(), Err(TsdfError::Config { field: "truncation_m", .. })));
        let w = TsdfConfig { max_weight: 0.0, ..TsdfConfig::default() };
        assert!(w.validate().is_err());
        let near = TsdfConfig { min_ray_length_m: 6.0, ..TsdfConfig::default() };
        assert!(matches!(near.validate(), Err(TsdfError::Config { field: "min_ray_length_m", .. })));
    }
}
