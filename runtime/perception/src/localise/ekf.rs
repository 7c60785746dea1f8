//! The extended Kalman filter of §4.2.2.1 (eqs. 4.44–4.54), plus a pixel (bearing)
//! measurement for views that give a box but no range.
//!
//! The state is the fruit centre x̂ with covariance P. The fruit does not move, so the
//! prediction is the identity (4.44, 4.46) and only adds the process noise Q (4.45). The
//! range measurement is h(x̂) = ‖x̂ − c‖ (4.47) with Jacobian H = (x̂ − c)ᵀ/‖x̂ − c‖ (4.49) and
//! variance R = σ_xx (4.51); the gain, covariance and state updates are 4.50, 4.52 and 4.53–4.54.

use super::camera::{Intrinsics, Pose};
use super::{Mat3, Vec3};
use nalgebra::{Matrix2, Matrix2x3, Vector2};

/// An EKF over a static 3D point.
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf {
    /// Estimated position x̂.
    pub x: Vec3,
    /// Estimation covariance P.
    pub p: Mat3,
    /// Process noise Q added at each prediction.
    pub q: Mat3,
}

impl Ekf {
    /// A filter at `x` with covariance `p` and process noise `q`.
    pub fn new(x: Vec3, p: Mat3, q: Mat3) -> Self {
        Ekf { x, p, q }
    }

    /// Prediction (4.44–4.46): x̂ stays, P ← P + Q.
    pub fn predict(&mut self) {
        self.p += self.q;
    }

    /// Correction with a measured range `z` from the camera at `c`, variance `r` (4.47–4.54).
    /// A camera at the estimate itself gives no direction and is ignored.
    pub fn update_range(&mut self, c: &Vec3, z: f64, r: f64) {
        let d = self.x - c;
        let n = d.norm();
        if n < 1e-9 {
            return;
        }
        let h = d.transpose() / n; // 1×3 (4.49)
        let s = (h * self.p * h.transpose())[(0, 0)] + r;
        let k = self.p * h.transpose() / s; // 3×1 (4.50)
        let innovation = z - n; // (4.53)
        self.x += k * innovation; // (4.54)
        self.p = (Mat3::identity() - k * h) * self.p; // (4.52)
        self.p = 0.5 * (self.p + self.p.transpose());
    }

    /// The squared Mahalanobis distance of a pixel measurement from the prediction,
    /// yᵀ S⁻¹ y with S = H P Hᵀ + r·I: the association gate. `None` behind the camera.
    pub fn pixel_distance(
        &self,
        k: &Intrinsics,
        pose: &Pose,
        u: f64,
        v: f64,
        r: f64,
    ) -> Option<f64> {
        let (y, h) = self.pixel_model(k, pose, u, v)?;
        let s = h * self.p * h.transpose() + Matrix2::identity() * r;
        let s_inv = s.try_inverse()?;
        Some((y.transpose() * s_inv * y)[(0, 0)])
    }

    /// Innovation and Jacobian of a pixel measurement.
    fn pixel_model(
        &self,
        k: &Intrinsics,
        pose: &Pose,
        u: f64,
        v: f64,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let (h, q) = super::camera::projection_jacobian(k, pose, &self.x)?;
        let pred = Vector2::new(k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy);
        Some((Vector2::new(u, v) - pred, h))
    }

    /// Correction with the pixel position `(u, v)` of the fruit's centre seen from `pose`,
    /// with per-axis variance `r` (pixels²). Points behind the camera are ignored.
    pub fn update_pixel(&mut self, k: &Intrinsics, pose: &Pose, u: f64, v: f64, r: f64) {
        // Iterated EKF (Gauss–Newton on the posterior): the projection is strongly non-linear
        // in depth, so the update is re-linearised about its own result a few times.
        let prior = self.x;
        let mut x = prior;
        let mut last = None;
        for _ in 0..5 {
            let probe = Ekf { x, ..self.clone() };
            let Some((y, h)) = probe.pixel_model(k, pose, u, v) else {
                return;
            };
            let s = h * self.p * h.transpose() + Matrix2::identity() * r;
            let Some(s_inv) = s.try_inverse() else { return };
            let gain = self.p * h.transpose() * s_inv;
            let next = prior + gain * (y - h * (prior - x));
            let step = (next - x).norm();
            x = next;
            last = Some((gain, h));
            if step < 1e-9 {
                break;
            }
        }
        let Some((gain, h)) = last else { return };
        self.x = x;
        self.p = (Mat3::identity() - gain * h) * self.p;
        self.p = 0.5 * (self.p + self.p.transpose());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_range_update_matches_the_scalar_kalman_formula() {
        // along the line of sight the EKF reduces to the scalar Kalman filter
        let mut f = Ekf::new(
            Vec3::new(1.0, 0.0, 0.0),
            Mat3::identity() * 0.04,
            Mat3::zeros(),
        );
        f.update_range(&Vec3::zeros(), 1.2, 0.01);
        let gain = 0.04 / (0.04 + 0.01);
        assert!((f.x.x - (1.0 + gain * 0.2)).abs() < 1e-12);
        assert!((f.p[(0, 0)] - (1.0 - gain) * 0.04).abs() < 1e-12);
        assert!(
            (f.p[(1, 1)] - 0.04).abs() < 1e-12,
            "no information across the ray"
        );
    }

    #[test]
    fn ranges_from_three_places_trilaterate() {
        let truth = Vec3::new(1.0, 0.2, 0.5);
        let cams = [
            Vec3::zeros(),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(0.5, -0.5, 0.0),
        ];
        let mut f = Ekf::new(
            Vec3::new(0.9, 0.3, 0.4),
            Mat3::identity() * 0.01,
            Mat3::zeros(),
        );
        for _ in 0..20 {
            for c in &cams {
                f.update_range(c, (truth - c).norm(), 1e-6);
            }
        }
        // an EKF is not a batch solver: its gain shrinks with P, so it ends within a
        // millimetre of a 17 cm initial error rather than at the exact root
        assert!((f.x - truth).norm() < 1e-3, "{:?}", f.x);
    }
}
