//! The per-camera ray cache every integrator reads: one ray per pixel, computed once per camera.

use chiro_types::PinholeCamera;

/// Per-pixel rays of one camera, row-major: `[rx, ry, rz, |r|]` with `r` the camera model's
/// unprojection of the pixel centre (z = 1 for the pinhole and distortion models), NaN where the
/// model cannot unproject. The point of a pixel with depth z is `z·r`; its unit ray is `r/|r|`.
#[derive(Debug, Default)]
pub(crate) struct RayCache {
    camera: Option<PinholeCamera>,
    rays: Vec<[f32; 4]>,
    all_finite: bool,
}

impl RayCache {
    /// Recomputes the rays when the camera differs from the cached one.
    pub(crate) fn update(&mut self, camera: &PinholeCamera) {
        if self.camera.as_ref() == Some(camera) {
            return;
        }
        let (w, h) = (camera.width as usize, camera.height as usize);
        self.rays.clear();
        self.rays.reserve(w * h);
        for y in 0..h {
            for x in 0..w {
                let r = camera.unproject(&nalgebra::Point2::new(x as f64, y as f64));
                self.rays.push(r.map_or([f32::NAN; 4], |r| [r.x as f32, r.y as f32, r.z as f32, r.norm() as f32]));
            }
        }
        self.all_finite = self.rays.iter().all(|r| r[3].is_finite());
        self.camera = Some(*camera);
    }

    /// `true` when every pixel has a ray (always for the pinhole model).
    pub(crate) fn all_finite(&self) -> bool {
        self.all_finite
    }

    /// All rays, row-major.
    pub(crate) fn rays(&self) -> &[[f32; 4]] {
        &self.rays
    }

    /// The rays of image row `y` (empty past the last row).
    pub(crate) fn row(&self, y: usize, width: usize) -> &[[f32; 4]] {
        self.rays.get(y * width..(y + 1) * width).unwrap_or(&[])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_unproject_pixel_centres_and_are_recomputed_for_a_new_camera() {
        let mut cache = RayCache::default();
        let cam = PinholeCamera::new(4, 3, 2.0, 4.0, 1.5, 1.0).unwrap();
        cache.update(&cam);
        assert_eq!(cache.rays().len(), 12);
        let r = cache.row(2, 4)[3];
        // Pixel (3, 2): ((3 − 1.5)/2, (2 − 1)/4, 1).
        assert_eq!(&r[..3], &[0.75, 0.25, 1.0]);
        assert!((r[3] - (0.75f32 * 0.75 + 0.0625 + 1.0).sqrt()).abs() < 1e-6);
        assert!(cache.row(3, 4).is_empty());
        assert!(cache.all_finite());
        let cam2 = PinholeCamera::new(2, 2, 2.0, 2.0, 1.0, 1.0).unwrap();
        cache.update(&cam2);
        assert_eq!(cache.rays().len(), 4);
    }
}
