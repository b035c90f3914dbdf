//! Volumetric–semantic reconstruction (paper sections 5.2 and 6.2, Eqs. 9–13): a voxel-hashed
//! truncated signed distance field with color and per-voxel class probabilities, integrated by
//! packaged raycasting, meshed by marching cubes, with an ESDF for the scene graph.
//!
//! Built so far: the configuration ([`TsdfConfig`]) and the voxel/block indexing that every
//! layer uses ([`BlockIndex`], [`VOXELS_PER_SIDE`]).
//!
//! ```
//! use chiro_tsdf::{BlockIndex, TsdfConfig};
//! let cfg = TsdfConfig::default();
//! cfg.validate().unwrap();
//! let b = BlockIndex::containing(&nalgebra::Point3::new(-0.01, 0.5, 3.3), cfg.block_size_m());
//! assert_eq!(b, BlockIndex::new(-1, 0, 2));
//! ```
#![warn(missing_docs)]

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
}

/// TSDF parameters (paper section 6.2 settings are given in each field's doc).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TsdfConfig {
    /// Voxel edge, m (paper: 0.20 EuRoC, 0.15 uHumans2/KITTI, 0.30 drone).
    pub voxel_size_m: f64,
    /// Truncation distance, m (paper: 1.0 EuRoC, 2 voxels for uHumans2/KITTI).
    pub truncation_m: f64,
    /// Rays are cut at this length, m (paper: 6 EuRoC, 10 uHumans2/KITTI, 5 drone).
    pub max_ray_length_m: f64,
    /// Weight cap W_max (paper: 10 000).
    pub max_weight: f64,
}

impl Default for TsdfConfig {
    fn default() -> Self {
        TsdfConfig { voxel_size_m: 0.05, truncation_m: 0.15, max_ray_length_m: 5.0, max_weight: 10_000.0 }
    }
}

impl TsdfConfig {
    /// Block edge length, m.
    pub fn block_size_m(&self) -> f64 {
        self.voxel_size_m * VOXELS_PER_SIDE as f64
    }

    /// Positive range checks (so NaN fails).
    pub fn validate(&self) -> Result<(), TsdfError> {
        let checks: [(&'static str, f64, bool, &'static str); 4] = [
            ("voxel_size_m", self.voxel_size_m, self.voxel_size_m > 0.0 && self.voxel_size_m <= 10.0, "in (0, 10]"),
            ("truncation_m", self.truncation_m, self.truncation_m >= self.voxel_size_m, ">= voxel_size_m"),
            (
                "max_ray_length_m",
                self.max_ray_length_m,
                self.max_ray_length_m > 0.0 && self.max_ray_length_m.is_finite(),
                "positive and finite",
            ),
            ("max_weight", self.max_weight, self.max_weight >= 1.0 && self.max_weight.is_finite(), ">= 1 and finite"),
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
    fn config_validation() {
        assert!(TsdfConfig::default().validate().is_ok());
        let nan = TsdfConfig { voxel_size_m: f64::NAN, ..TsdfConfig::default() };
        assert!(matches!(nan.validate(), Err(TsdfError::Config { field: "voxel_size_m", .. })));
        let thin = TsdfConfig { truncation_m: 0.01, ..TsdfConfig::default() };
        assert!(matches!(thin.validate(), Err(TsdfError::Config { field: "truncation_m", .. })));
        let w = TsdfConfig { max_weight: 0.0, ..TsdfConfig::default() };
        assert!(w.validate().is_err());
    }
}
