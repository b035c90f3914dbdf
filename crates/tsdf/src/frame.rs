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
