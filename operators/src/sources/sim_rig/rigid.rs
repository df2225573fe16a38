//! A rigid transform in double precision: the poses of the simulated rig.

use glam::{DQuat, DVec3};

/// A rotation followed by a translation: `p' = rotation * p + translation`. As a pose, it maps
/// coordinates in the child frame to coordinates in the parent frame.
///
/// ```
/// use dexflow_operators::sources::sim_rig::Rigid;
/// use glam::{DQuat, DVec3};
/// let a = Rigid::new(DQuat::from_rotation_z(0.5), DVec3::new(1.0, 2.0, 3.0));
/// let p = DVec3::new(0.3, -0.2, 0.1);
/// assert!((a.inverse().apply(a.apply(p)) - p).length() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    /// Rotation (unit quaternion).
    pub rotation: DQuat,
    /// Translation, metres.
    pub translation: DVec3,
}

impl Default for Rigid {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Rigid {
    /// No rotation, no translation.
    pub const IDENTITY: Rigid = Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::ZERO,
    };

    /// A transform from its parts.
    pub const fn new(rotation: DQuat, translation: DVec3) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// A pure rotation.
    pub const fn from_rotation(rotation: DQuat) -> Self {
        Self::new(rotation, DVec3::ZERO)
    }

    /// A pure translation.
    pub const fn from_translation(translation: DVec3) -> Self {
        Self::new(DQuat::IDENTITY, translation)
    }

    /// Maps a point.
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Maps a direction (rotation only).
    pub fn apply_vector(&self, v: DVec3) -> DVec3 {
        self.rotation * v
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Rigid {
        let r = self.rotation.inverse();
        Rigid::new(r, -(r * self.translation))
    }

    /// `self * other`: first `other`, then `self`.
    pub fn then(&self, other: &Rigid) -> Rigid {
        Rigid::new(
            (self.rotation * other.rotation).normalize(),
            self.rotation * other.translation + self.translation,
        )
    }

    /// Interpolates: translation linearly, rotation by slerp.
    pub fn lerp(&self, other: &Rigid, s: f64) -> Rigid {
        Rigid::new(
            self.rotation.slerp(other.rotation, s).normalize(),
            self.translation.lerp(other.translation, s),
        )
    }

    /// Orientation as x, y, z, w with w >= 0 (one of the two equal quaternions, chosen so the
    /// stream does not flip sign from sample to sample).
    pub fn quat_xyzw(&self) -> [f64; 4] {
        xyzw(self.rotation)
    }
}

/// A quaternion as x, y, z, w with w >= 0.
pub fn xyzw(q: DQuat) -> [f64; 4] {
    let q = if q.w < 0.0 { -q } else { q };
    [q.x, q.y, q.z, q.w]
}
