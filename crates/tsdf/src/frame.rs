//! One RGB-D frame as the integrators take it: borrowed views from chiro-types, no files.

use chiro_types::{Camera, DepthM, DepthMm, ImageView, PinholeCamera, Rgb8, Stamp, Transform, World};

use crate::TsdfError;

/// A depth image in either of the two encodings chiro uses.
#[derive(Debug, Clone, Copy)]
pub enum Depth<'a> {
    /// u16 millimetres; 0 and 65535 are no measurement.
    Mm(ImageView<'a, DepthMm>),
    /// f32 metres; 0, NaN and ±inf are no measurement.
    M(ImageView<'a, DepthM>),
}

impl Depth<'_> {
    /// Width, pixels.
    pub fn width(&self) -> u32 {
        match self {
            Depth::Mm(v) => v.width(),
            Depth::M(v) => v.width(),
        }
    }

    /// Height, pixels.
    pub fn height(&self) -> u32 {
        match self {
            Depth::Mm(v) => v.height(),
            Depth::M(v) => v.height(),
        }
    }

    /// Writes row `y`'s depths in metres into `out` where they lie in `[min_z, max_z]` (and, when
    /// given, the pixel's ray is finite), 0 elsewhere; returns how many pixels were written with a
    /// depth. One tight loop per encoding that compiles to SIMD, and to AVX2 as well on x86-64
    /// CPUs that have it (detected at run time; the same IEEE operations, so the same depths).
    pub(crate) fn row_into(&self, y: u32, min_z: f32, max_z: f32, rays: Option<&[[f32; 4]]>, out: &mut [f32]) -> usize {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { self.row_into_avx2(y, min_z, max_z, rays, out) };
        }
        self.row_into_lanes(y, min_z, max_z, rays, out)
    }

    /// [`Self::row_into_lanes`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn row_into_avx2(&self, y: u32, min_z: f32, max_z: f32, rays: Option<&[[f32; 4]]>, out: &mut [f32]) -> usize {
        self.row_into_lanes(y, min_z, max_z, rays, out)
    }

    /// The body of [`Self::row_into`], inlined into each instruction-set variant.
    #[inline(always)]
    fn row_into_lanes(&self, y: u32, min_z: f32, max_z: f32, rays: Option<&[[f32; 4]]>, out: &mut [f32]) -> usize {
        // u32 lanes: a usize counter would make the loops work on 64-bit halves.
        let mut valid = 0u32;
        let written = match self {
            Depth::Mm(v) => {
                let bytes = v.row_bytes(y).unwrap_or(&[]);
                for (dst, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                    let mm = u16::from_le_bytes([b[0], b[1]]);
                    let z = f32::from(mm) / 1000.0;
                    let ok = mm != 0 && mm != u16::MAX && z >= min_z && z <= max_z;
                    *dst = if ok { z } else { 0.0 };
                    valid += u32::from(ok);
                }
                bytes.len() / 2
            }
            Depth::M(v) => {
                let bytes = v.row_bytes(y).unwrap_or(&[]);
                for (dst, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                    let z = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    // Comparisons are false for NaN; +inf fails z <= max_z.
                    let ok = z > 0.0 && z >= min_z && z <= max_z;
                    *dst = if ok { z } else { 0.0 };
                    valid += u32::from(ok);
                }
                bytes.len() / 4
            }
        };
        if let Some(rest) = out.get_mut(written..) {
            rest.fill(0.0);
        }
        if let Some(rays) = rays {
            for (dst, r) in out.iter_mut().zip(rays) {
                if *dst > 0.0 && !r[3].is_finite() {
                    *dst = 0.0;
                    valid -= 1;
                }
            }
        }
        valid as usize
    }

    /// Writes one row's depths in metres (NaN where there is no measurement) into `out`.
    pub(crate) fn row_metres(&self, y: u32, out: &mut Vec<f32>) {
        out.clear();
        match self {
            Depth::Mm(v) => out.extend(v.row(y).map(|d| d.metres().unwrap_or(f32::NAN))),
            Depth::M(v) => out.extend(v.row(y).map(|d| d.metres().unwrap_or(f32::NAN))),
        }
    }
}

/// One frame: depth, optional color of the same size, the camera and its pose.
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    /// Depth, registered to the color image.
    pub depth: Depth<'a>,
    /// Color of the same size, if any (voxels get gray 128 without it).
    pub color: Option<ImageView<'a, Rgb8>>,
    /// Intrinsics (of the depth image's size).
    pub camera: PinholeCamera,
    /// The camera's pose.
    pub world_from_camera: Transform<World, Camera>,
    /// When the frame was taken.
    pub stamp: Stamp,
}

impl DepthFrame<'_> {
    /// Checks sizes, intrinsics and the pose.
    pub fn validate(&self) -> Result<(), TsdfError> {
        let stamp_ns = self.stamp.as_nanos();
        self.camera.validate().map_err(|source| TsdfError::Camera { stamp_ns, source })?;
        let (w, h) = (self.camera.width, self.camera.height);
        let check = |what, fw, fh| {
            if (fw, fh) == (w, h) {
                Ok(())
            } else {
                Err(TsdfError::SizeMismatch { stamp_ns, what, found_w: fw, found_h: fh, expected_w: w, expected_h: h })
            }
        };
        check("depth", self.depth.width(), self.depth.height())?;
        if let Some(c) = &self.color {
            check("color", c.width(), c.height())?;
        }
        let iso = self.world_from_camera.isometry();
        let finite = iso.translation.vector.iter().all(|v| v.is_finite())
            && iso.rotation.coords.iter().all(|v| v.is_finite())
            && (iso.rotation.coords.norm() - 1.0).abs() < 1e-6;
        if !finite {
            return Err(TsdfError::Pose { stamp_ns, pose: format!("{:?}", self.world_from_camera) });
        }
        Ok(())
    }
}
