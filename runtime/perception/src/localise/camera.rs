//! The pinhole camera of §4.2.1.3 and camera poses.
//!
//! A pose is the camera *body* frame in the base frame: x forward along the optical axis,
//! y to the left, z up. The optical (sensor) frame shares its origin and is rotated by the
//! fixed quaternion (x, y, z, w) = (−0.5, 0.5, −0.5, 0.5): optical z = body x, optical
//! x = −body y, optical y = −body z. Pixels count from the top-left corner, u to the right
//! and v down, through the intrinsic matrix of eq. 4.7.

use super::{LocaliseError, Mat3, Result, Vec3};
use nalgebra::{Quaternion, UnitQuaternion};

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels with the focal length of eq. 4.8, f = 0.5·w / tan(0.5·HFOV), and the
    /// principal point at the image centre (eq. 4.7).
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Result<Self> {
        if !(hfov_deg.is_finite() && hfov_deg > 0.0 && hfov_deg < 180.0) {
            return Err(LocaliseError::invalid(
                "camera.hfov_deg",
                format!("must be in (0, 180) degrees, got {hfov_deg}"),
            ));
        }
        let f = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Self::new(width, height, f, f, 0.5 * width as f64, 0.5 * height as f64)
    }

    /// Explicit intrinsics, validated.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self> {
        if width == 0 || height == 0 || width > 1 << 16 || height > 1 << 16 {
            return Err(LocaliseError::invalid(
                "camera.width/height",
                format!("image size {width}×{height} must be between 1 and 65536 pixels"),
            ));
        }
        for (name, v) in [("camera.fx", fx), ("camera.fy", fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(LocaliseError::invalid(
                    name,
                    format!("must be a positive number of pixels, got {v}"),
                ));
            }
        }
        for (name, v) in [("camera.cx", cx), ("camera.cy", cy)] {
            if !v.is_finite() {
                return Err(LocaliseError::invalid(name, "must be finite"));
            }
        }
        Ok(Intrinsics {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
        })
    }

    /// The horizontal field of view in radians.
    pub fn hfov(&self) -> f64 {
        2.0 * (0.5 * self.width as f64 / self.fx).atan()
    }
}

/// The rotation taking optical-frame coordinates to body-frame coordinates, the quaternion
/// (−0.5, 0.5, −0.5, 0.5) of §4.2.1.3.
pub fn optical_to_body() -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(0.5, -0.5, 0.5, -0.5))
}

/// A camera pose: the body frame's origin and orientation in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Camera centre in the base frame, metres.
    pub position: Vec3,
    /// Body-to-base rotation.
    pub orientation: UnitQuaternion<f64>,
}

impl Pose {
    /// A pose from a position and an (x, y, z, w) quaternion, which must have a non-zero,
    /// finite norm; it is normalised. `field` names the pose in errors.
    pub fn from_xyzw(position: [f64; 3], q: [f64; 4], field: &str) -> Result<Self> {
        if position.iter().any(|v| !v.is_finite()) {
            return Err(LocaliseError::invalid(
                format!("{field}.position"),
                "must be three finite numbers",
            ));
        }
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(n.is_finite() && n > 1e-9) {
            return Err(LocaliseError::invalid(
                format!("{field}.orientation"),
                format!("quaternion {q:?} has no direction (norm {n})"),
            ));
        }
        let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
        Ok(Pose {
            position: Vec3::from(position),
            orientation: UnitQuaternion::from_quaternion(quat),
        })
    }

    /// A camera at `position` whose optical axis points at `target`, with its body y axis
    /// horizontal (the convention of eqs. 4.21–4.24). Looking straight up or down, body y
    /// is the base y axis.
    pub fn look_at(position: Vec3, target: Vec3) -> Self {
        Pose {
            position,
            orientation: UnitQuaternion::from_matrix(&look_rotation(target - position)),
        }
    }

    /// The optical-frame coordinates of a base-frame point, as the affine map `m·p + t`.
    pub fn world_to_optical(&self) -> (Mat3, Vec3) {
        let r_bw = self.orientation.inverse().to_rotation_matrix();
        let r_ob = optical_to_body().inverse().to_rotation_matrix();
        let m = (r_ob * r_bw).into_inner();
        (m, -(m * self.position))
    }

    /// The position and orientation as arrays ((x, y, z, w) quaternion).
    pub fn to_arrays(&self) -> ([f64; 3], [f64; 4]) {
        let q = self.orientation.quaternion();
        (
            [self.position.x, self.position.y, self.position.z],
            [q.i, q.j, q.k, q.w],
        )
    }
}

/// The body-to-base rotation of a camera looking along `dir` with a horizontal body y axis:
/// the columns are e_x (eq. 4.21), e_y = (−e_x2, e_x1, 0) normalised (eq. 4.22) and
/// e_z = e_x × e_y (eq. 4.23), as in eq. 4.24.
pub fn look_rotation(dir: Vec3) -> Mat3 {
    let n = dir.norm();
    let ex = if n > 1e-12 { dir / n } else { Vec3::x() };
    let horiz = (ex.x * ex.x + ex.y * ex.y).sqrt();
    let ey = if horiz > 1e-9 {
        Vec3::new(-ex.y / horiz, ex.x / horiz, 0.0)
    } else {
        Vec3::y()
    };
    let ez = ex.cross(&ey);
    Mat3::from_columns(&[ex, ey, ez])
}

/// Projects a base-frame point to pixels; `None` when it is not in front of the camera.
pub fn project(k: &Intrinsics, pose: &Pose, p: &Vec3) -> Option<(f64, f64)> {
    let (m, t) = pose.world_to_optical();
    let q = m * p + t;
    if q.z <= 1e-9 {
        return None;
    }
    Some((k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy))
}

/// The Jacobian d(u, v)/dp of the projection of base-frame point `p` from `pose`, and its
/// optical-frame position; `None` when the point is not in front of the camera.
pub fn projection_jacobian(
    k: &Intrinsics,
    pose: &Pose,
    p: &Vec3,
) -> Option<(nalgebra::Matrix2x3<f64>, Vec3)> {
    let (m, t) = pose.world_to_optical();
    let q = m * p + t;
    if q.z <= 1e-6 {
        return None;
    }
    // d(u, v)/dq, then through the rotation m
    let j = nalgebra::Matrix2x3::new(
        k.fx / q.z,
        0.0,
        -k.fx * q.x / (q.z * q.z),
        0.0,
        k.fy / q.z,
        -k.fy * q.y / (q.z * q.z),
    );
    Some((j * m, q))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn optical_axes_follow_the_body_frame() {
        let r = optical_to_body();
        // optical z (the viewing direction) is body x; optical x is −body y; optical y is −body z
        assert!((r * Vec3::z() - Vec3::x()).norm() < 1e-12);
        assert!((r * Vec3::x() + Vec3::y()).norm() < 1e-12);
        assert!((r * Vec3::y() + Vec3::z()).norm() < 1e-12);
    }

    #[test]
    fn focal_length_from_hfov_matches_eq_4_8() {
        let k = Intrinsics::from_hfov(640, 480, 69.0).unwrap();
        let f = 0.5 * 640.0 / (0.5f64 * 69.0 * std::f64::consts::PI / 180.0).tan();
        assert!((k.fx - f).abs() < 1e-9 && (k.fy - f).abs() < 1e-9);
        assert_eq!((k.cx, k.cy), (320.0, 240.0));
        assert!((k.hfov().to_degrees() - 69.0).abs() < 1e-9);
    }

    #[test]
    fn a_point_ahead_lands_at_the_principal_point_and_left_is_left() {
        let k = Intrinsics::from_hfov(640, 480, 90.0).unwrap();
        let pose = Pose::from_xyzw([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], "p").unwrap();
        let (u, v) = project(&k, &pose, &Vec3::new(1.0, 0.0, 0.0)).unwrap();
        assert!((u - 320.0).abs() < 1e-9 && (v - 240.0).abs() < 1e-9);
        // a point to the body's left (+y) appears left in the image (smaller u); up is smaller v
        let (u, v) = project(&k, &pose, &Vec3::new(1.0, 0.5, 0.25)).unwrap();
        assert!((u - (320.0 - 320.0 * 0.5)).abs() < 1e-9);
        assert!((v - (240.0 - 320.0 * 0.25)).abs() < 1e-9);
        assert!(project(&k, &pose, &Vec3::new(-1.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn look_at_centres_the_target() {
        let k = Intrinsics::from_hfov(640, 480, 69.0).unwrap();
        let target = Vec3::new(0.7, -0.2, 0.9);
        let pose = Pose::look_at(Vec3::new(0.1, 0.3, 0.4), target);
        let (u, v) = project(&k, &pose, &target).unwrap();
        assert!((u - 320.0).abs() < 1e-9 && (v - 240.0).abs() < 1e-9);
        let r = pose.orientation.to_rotation_matrix();
        assert!(
            (r.matrix().column(1)[2]).abs() < 1e-12,
            "body y stays horizontal"
        );
    }
}
