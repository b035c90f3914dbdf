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

/// Lanes of one row of [`ROW_LANES`] voxels: the measurements of the lanes set in `mask`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowMeasurements {
    /// Bit `i`: lane `i` has a measurement.
    pub mask: u32,
    /// Per lane as [`Measurement::sdf_m`].
    pub sdf_m: [f32; ROW_LANES],
    /// Per lane as [`Measurement::weight`] (> 0 where the mask is set).
    pub weight: [f32; ROW_LANES],
    /// Per lane as [`Measurement::color`].
    pub color: [[u8; 3]; ROW_LANES],
    /// Bit `i`: as [`Measurement::near_surface`] for lane `i`.
    pub near_surface: u32,
    /// Per lane as [`Measurement::label`].
    pub label: [u8; ROW_LANES],
    /// As [`Measurement::free_limit_m`].
    pub free_limit_m: f32,
    /// As [`Measurement::stamp_ns`].
    pub stamp_ns: i64,
}

/// Voxels in one row of a block (along x), fused together by [`FusableVoxel::fuse_row`].
pub(crate) const ROW_LANES: usize = crate::VOXELS_PER_SIDE;

impl RowMeasurements {
    /// Lane `i`'s measurement.
    #[inline]
    fn lane(&self, i: usize) -> Measurement {
        Measurement {
            sdf_m: self.sdf_m[i],
            weight: self.weight[i],
            color: self.color[i],
            near_surface: self.near_surface & (1 << i) != 0,
            free_limit_m: self.free_limit_m,
            label: self.label[i],
            stamp_ns: self.stamp_ns,
        }
    }
}

/// Voxels the integrators can fuse a measurement into.
pub(crate) trait FusableVoxel: SdfVoxel {
    fn fuse(&mut self, m: &Measurement, max_weight: f32);

    /// Fuses a row's lanes, each exactly as [`Self::fuse`] would (the same result to the bit).
    #[inline(always)]
    fn fuse_row(row: &mut [Self; ROW_LANES], m: &RowMeasurements, max_weight: f32) {
        let mut mask = m.mask;
        while mask != 0 {
            let i = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            if let Some(v) = row.get_mut(i) {
                v.fuse(&m.lane(i), max_weight);
            }
        }
    }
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

    /// [`fuse_common`] in lanes: the distances and weights of the row are computed together and
    /// written back with a select (SIMD), the color blend (rare without a color image: a voxel's
    /// color equals the measured gray after its first frame) per lane where it applies.
    #[inline(always)]
    fn fuse_row(row: &mut [Self; ROW_LANES], m: &RowMeasurements, max_weight: f32) {
        const L: usize = ROW_LANES;
        let sdf_old: [f32; L] = std::array::from_fn(|i| row[i].sdf_m);
        let w_old: [f32; L] = std::array::from_fn(|i| row[i].weight);
        let w_sum: [f32; L] = std::array::from_fn(|i| w_old[i] + m.weight[i]);
        // fuse_common's early return: no change where the sum is not finite.
        let mut fine = 0u32;
        for (i, w) in w_sum.iter().enumerate() {
            fine |= u32::from(w.is_finite()) << i;
        }
        let fine = fine & m.mask;
        // Colors first: the blend reads the distance before this measurement.
        let mut blend = fine & m.near_surface;
        while blend != 0 {
            let i = blend.trailing_zeros() as usize;
            blend &= blend - 1;
            if let Some(v) = row.get_mut(i)
                && v.color != m.color[i]
            {
                let w_color = if v.sdf_m < m.free_limit_m { w_old[i] } else { 0.0 };
                let inv = 1.0 / (w_color + m.weight[i]);
                for (c, mc) in v.color.iter_mut().zip(m.color[i]) {
                    let x = (w_color * f32::from(*c) + m.weight[i] * f32::from(mc)) * inv;
                    *c = (x + 0.5).clamp(0.0, 255.0) as u8;
                }
            }
        }
        let sdf_new: [f32; L] = std::array::from_fn(|i| (w_old[i] * sdf_old[i] + m.weight[i] * m.sdf_m[i]) / w_sum[i]);
        for (i, v) in row.iter_mut().enumerate() {
            let on = fine & (1 << i) != 0;
            v.sdf_m = if on { sdf_new[i] } else { sdf_old[i] };
            v.weight = if on { w_sum[i].min(max_weight) } else { w_old[i] };
        }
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
