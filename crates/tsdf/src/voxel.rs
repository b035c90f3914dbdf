//! Plain-data voxel types.

/// What the mesher and the ESDF need from a voxel: a signed distance, a weight and a color.
pub trait SdfVoxel: Copy + Default + Send + Sync + std::fmt::Debug + 'static {
    /// Signed distance, m (positive in front of the surface, Eq. 9).
    fn sdf_m(&self) -> f32;
    /// Accumulated weight W (0: never observed).
    fn weight(&self) -> f32;
    /// RGB color.
    fn color(&self) -> [u8; 3];
    /// A label stored in the voxel itself (the time-varying layer keeps one), if any.
    fn label(&self) -> Option<chiro_types::Label> {
        None
    }
}

/// A voxel of the static TSDF: signed distance, weight and color (12 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TsdfVoxel {
    /// Signed distance, m, in [−truncation, +truncation] (Eq. 10 times the truncation distance).
    pub sdf_m: f32,
    /// Accumulated weight W_i (Eq. 12), capped at W_max.
    pub weight: f32,
    /// Weighted mean color of the measurements near the surface.
    pub color: [u8; 3],
}

impl SdfVoxel for TsdfVoxel {
    fn sdf_m(&self) -> f32 {
        self.sdf_m
    }
    fn weight(&self) -> f32 {
        self.weight
    }
    fn color(&self) -> [u8; 3] {
        self.color
    }
}

/// A voxel of the short-lived layer of time-varying classes (person, animal, agent).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DynamicVoxel {
    /// Signed distance, m.
    pub sdf_m: f32,
    /// Accumulated weight.
    pub weight: f32,
    /// Color.
    pub color: [u8; 3],
    /// The class last fused here.
    pub label: u8,
    /// When the voxel was last observed, ns since the Unix epoch.
    pub last_seen_ns: i64,
}

impl SdfVoxel for DynamicVoxel {
    fn sdf_m(&self) -> f32 {
        self.sdf_m
    }
    fn weight(&self) -> f32 {
        self.weight
    }
    fn color(&self) -> [u8; 3] {
        self.color
    }
    fn label(&self) -> Option<chiro_types::Label> {
        (self.weight > 0.0).then_some(chiro_types::Label(self.label))
    }
}

/// One measurement for one voxel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Measurement {
    /// Signed distance along the ray, clamped to ≤ truncation.
    pub sdf_m: f32,
    /// w_i(x).
    pub weight: f32,
    /// Measured color.
    pub color: [u8; 3],
    /// |sdf| < truncation: the voxel is near the surface (colors are only fused there).
    pub near_surface: bool,
    /// Stored distances at or above this are free space only (just under the truncation).
    pub free_limit_m: f32,
    /// Class (time-varying layer only).
    pub label: u8,
    /// Frame stamp, ns.
    pub stamp_ns: i64,
}

/// Voxels the integrators can fuse a measurement into.
pub(crate) trait FusableVoxel: SdfVoxel {
    fn fuse(&mut self, m: &Measurement, max_weight: f32);
}

/// Eqs. 12–13 and the color running average. The average divides by the uncapped sum so that it
/// stays a convex combination once W reaches W_max.
#[inline]
fn fuse_common(sdf: &mut f32, weight: &mut f32, color: &mut [u8; 3], m: &Measurement, max_weight: f32) {
    let w_old = *weight;
    let w_sum = w_old + m.weight;
    if m.weight <= 0.0 || !w_sum.is_finite() {
        return;
    }
    // Blending a color with itself gives it back exactly (the convex combination is within a few
    // ulps of it, and the rounding lands on it): skipped, which saves the divide for frames
    // without color (every voxel gray).
    if m.near_surface && *color != m.color {
        // A voxel seen so far only as free space (distance at the truncation limit) has no color
        // yet: its old weight does not count for the color.
        let w_color = if *sdf < m.free_limit_m { w_old } else { 0.0 };
        let inv = 1.0 / (w_color + m.weight);
        for (c, mc) in color.iter_mut().zip(m.color) {
            let v = (w_color * f32::from(*c) + m.weight * f32::from(mc)) * inv;
            // Round half up without the libm call; v is in [0, 255] (a convex combination).
            *c = (v + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
    *sdf = (w_old * *sdf + m.weight * m.sdf_m) / w_sum;
    *weight = w_sum.min(max_weight);
}

impl FusableVoxel for TsdfVoxel {
    #[inline]
    fn fuse(&mut self, m: &Measurement, max_weight: f32) {
        fuse_common(&mut self.sdf_m, &mut self.weight, &mut self.color, m, max_weight);
    }
}

impl FusableVoxel for DynamicVoxel {
    #[inline]
    fn fuse(&mut self, m: &Measurement, max_weight: f32) {
        fuse_common(&mut self.sdf_m, &mut self.weight, &mut self.color, m, max_weight);
        self.label = m.label;
        self.last_seen_ns = self.last_seen_ns.max(m.stamp_ns);
    }
}
