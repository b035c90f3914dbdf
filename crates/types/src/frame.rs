//! Coordinate frames and rigid transforms typed by them.
//!
//! `Transform<A, B>` maps coordinates in frame `B` to frame `A`: it is `a_from_b`. Composition
//! checks the frames at compile time: `Transform<A, B> * Transform<B, C> = Transform<A, C>`.

use std::fmt;
use std::marker::PhantomData;
use std::ops::Mul;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A named coordinate frame (a marker type).
pub trait Frame: Copy + fmt::Debug + Send + Sync + 'static {
    /// The frame's name as it appears in logs and `frame_id`s.
    const NAME: &'static str;
}

macro_rules! frame {
    ($(#[$doc:meta])* $ty:ident, $name:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
        pub struct $ty;
        impl Frame for $ty {
            const NAME: &'static str = $name;
        }
    };
}

frame!(
    /// Local ENU tangent plane anchored at a geodetic origin.
    World,
    "world"
);
frame!(
    /// Gravity-aligned visual-inertial odometry frame; differs from `world` by a yaw ψ and a
    /// translation.
    Odom,
    "odom"
);
frame!(
    /// The IMU body frame.
    Body,
    "body"
);
frame!(
    /// The camera's optical frame: x right, y down, z forward.
    Camera,
    "camera"
);

/// A rigid transform `to_from_from`: maps points in `From` to points in `To`.
#[derive(Clone, Copy, PartialEq)]
pub struct Transform<To: Frame, From: Frame> {
    iso: Isometry3<f64>,
    _frames: PhantomData<(To, From)>,
}

impl<To: Frame, From: Frame> fmt::Debug for Transform<To, From> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = self.iso.translation.vector;
        let q = self.iso.rotation;
        write!(
            f,
            "{}_from_{} {{ t: [{:.6}, {:.6}, {:.6}], q_xyzw: [{:.6}, {:.6}, {:.6}, {:.6}] }}",
            To::NAME,
            From::NAME,
            t.x,
            t.y,
            t.z,
            q.i,
            q.j,
            q.k,
            q.w
        )
    }
}

impl<To: Frame, From: Frame> Default for Transform<To, From> {
    fn default() -> Self {
        Self::identity()
    }
}

impl<To: Frame, From: Frame> Transform<To, From> {
    /// Wraps an isometry that maps `From` coordinates to `To` coordinates.
    pub fn new(to_from_from: Isometry3<f64>) -> Self {
        Transform { iso: to_from_from, _frames: PhantomData }
    }

    /// The identity.
    pub fn identity() -> Self {
        Self::new(Isometry3::identity())
    }

    /// From a translation and a unit quaternion.
    pub fn from_parts(translation: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        Self::new(Isometry3::from_parts(Translation3::from(translation), rotation))
    }

    /// From a row-major 4×4 homogeneous matrix (the 7-Scenes `pose.txt` layout). The rotation
    /// block is re-orthonormalised; `None` when it is not close to a rotation (|det − 1| or
    /// ‖RᵀR − I‖ above 1e-3), the last row is not `0 0 0 1`, or a value is not finite.
    pub fn from_row_major_4x4(m: &[f64; 16]) -> Option<Self> {
        if m.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let last_row_ok = m[12].abs() < 1e-6 && m[13].abs() < 1e-6 && m[14].abs() < 1e-6;
        if !last_row_ok || (m[15] - 1.0).abs() > 1e-6 {
            return None;
        }
        let r = nalgebra::Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let orthogonality = (r.transpose() * r - nalgebra::Matrix3::identity()).norm();
        if orthogonality > 1e-3 || (r.determinant() - 1.0).abs() > 1e-3 {
            return None;
        }
        let rot = nalgebra::Rotation3::from_matrix_eps(&r, 1e-12, 100, nalgebra::Rotation3::identity());
        Some(Self::from_parts(Vector3::new(m[3], m[7], m[11]), UnitQuaternion::from_rotation_matrix(&rot)))
    }

    /// From a TUM trajectory row's pose part `tx ty tz qx qy qz qw`; `None` when not finite or
    /// the quaternion's norm is far from 1.
    pub fn from_tum(v: [f64; 7]) -> Option<Self> {
        if v.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let q = Quaternion::new(v[6], v[3], v[4], v[5]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return None;
        }
        Some(Self::from_parts(Vector3::new(v[0], v[1], v[2]), UnitQuaternion::from_quaternion(q)))
    }

    /// The TUM pose part `tx ty tz qx qy qz qw` (quaternion with w ≥ 0).
    pub fn to_tum(&self) -> [f64; 7] {
        let t = self.iso.translation.vector;
        let mut q = *self.iso.rotation.quaternion();
        if q.w < 0.0 {
            q = -q;
        }
        [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
    }

    /// The underlying isometry.
    pub fn isometry(&self) -> &Isometry3<f64> {
        &self.iso
    }

    /// Translation part: the origin of `From` expressed in `To`.
    pub fn translation(&self) -> Vector3<f64> {
        self.iso.translation.vector
    }

    /// Rotation part.
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.iso.rotation
    }

    /// The inverse, `from_from_to`.
    pub fn inverse(&self) -> Transform<From, To> {
        Transform::new(self.iso.inverse())
    }

    /// Maps a point in `From` to `To`.
    pub fn transform_point(&self, point_in_from: &Point3<f64>) -> Point3<f64> {
        self.iso.transform_point(point_in_from)
    }

    /// Rotates a direction in `From` into `To`.
    pub fn transform_vector(&self, v_in_from: &Vector3<f64>) -> Vector3<f64> {
        self.iso.transform_vector(v_in_from)
    }
}

impl<A: Frame, B: Frame, C: Frame> Mul<Transform<B, C>> for Transform<A, B> {
    type Output = Transform<A, C>;
    fn mul(self, rhs: Transform<B, C>) -> Transform<A, C> {
        Transform::new(self.iso * rhs.iso)
    }
}

/// A transform at a time, with its frames named at run time (what a ROS `TransformStamped` or a
/// trajectory row carries).
#[derive(Debug, Clone, PartialEq)]
pub struct StampedTransform {
    /// When the transform holds.
    pub stamp: crate::Stamp,
    /// The frame points are mapped into.
    pub parent: String,
    /// The frame points are mapped from.
    pub child: String,
    /// `parent_from_child`.
    pub parent_from_child: Isometry3<f64>,
}

impl StampedTransform {
    /// From a typed transform.
    pub fn from_typed<To: Frame, From: Frame>(stamp: crate::Stamp, t: &Transform<To, From>) -> Self {
        StampedTransform {
            stamp,
            parent: To::NAME.to_owned(),
            child: From::NAME.to_owned(),
            parent_from_child: *t.isometry(),
        }
    }

    /// Back to a typed transform, `None` when the frame names do not match `To` and `From`.
    pub fn to_typed<To: Frame, From: Frame>(&self) -> Option<Transform<To, From>> {
        (self.parent == To::NAME && self.child == From::NAME).then(|| Transform::new(self.parent_from_child))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};

    fn random_iso(rng: &mut impl Rng) -> Isometry3<f64> {
        let axis = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        let t = Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
        Isometry3::new(t, axis * rng.random_range(0.0..3.0))
    }

    #[test]
    fn composition_and_inverse() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut checked = 0;
        for _ in 0..50 {
            let world_from_body: Transform<World, Body> = Transform::new(random_iso(&mut rng));
            let body_from_camera: Transform<Body, Camera> = Transform::new(random_iso(&mut rng));
            let world_from_camera = world_from_body * body_from_camera;
            let p = Point3::new(rng.random_range(-3.0..3.0), 0.5, rng.random_range(0.1..4.0));
            let via = world_from_body.transform_point(&body_from_camera.transform_point(&p));
            assert_relative_eq!(world_from_camera.transform_point(&p), via, epsilon = 1e-9);
            let back = world_from_camera.inverse() * world_from_camera;
            assert_relative_eq!(back.isometry().to_homogeneous(), nalgebra::Matrix4::identity(), epsilon = 1e-9);
            checked += 1;
        }
        assert_eq!(checked, 50);
    }

    #[test]
    fn tum_round_trip() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let t: Transform<World, Body> = Transform::new(random_iso(&mut rng));
            let row = t.to_tum();
            assert!(row[6] >= 0.0);
            let back = Transform::<World, Body>::from_tum(row).unwrap();
            assert_relative_eq!(back.isometry().to_homogeneous(), t.isometry().to_homogeneous(), epsilon = 1e-12);
        }
        assert!(Transform::<World, Body>::from_tum([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]).is_none());
        assert!(Transform::<World, Body>::from_tum([f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn row_major_matrix() {
        // A 7-Scenes style pose: 90° about z and a translation.
        let m = [0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.0, 1.0];
        let t = Transform::<World, Camera>::from_row_major_4x4(&m).unwrap();
        assert_relative_eq!(t.transform_point(&Point3::new(1.0, 0.0, 0.0)), Point3::new(1.0, 3.0, 3.0), epsilon = 1e-9);
        let mut bad = m;
        bad[0] = 2.0;
        assert!(Transform::<World, Camera>::from_row_major_4x4(&bad).is_none());
        let mut bad_row = m;
        bad_row[15] = 0.0;
        assert!(Transform::<World, Camera>::from_row_major_4x4(&bad_row).is_none());
    }

    #[test]
    fn stamped_named_frames() {
        let t: Transform<World, Body> = Transform::new(Isometry3::translation(1.0, 2.0, 3.0));
        let s = StampedTransform::from_typed(crate::Stamp::from_nanos(5), &t);
        assert_eq!((s.parent.as_str(), s.child.as_str()), ("world", "body"));
        assert!(s.to_typed::<World, Body>().is_some());
        assert!(s.to_typed::<Odom, Body>().is_none());
        assert!(format!("{t:?}").starts_with("world_from_body"));
    }
}
