//! Fusing position estimates by their covariances (the ensemble of figure 4.22).
//!
//! Independent Gaussian estimates combine as the product of Gaussians (eqs. 4.16–4.17):
//! P = (Σ P_i⁻¹)⁻¹ and x = P · Σ P_i⁻¹ x_i. The fused covariance is never larger than any
//! input's; the estimate leans to whichever estimator is surer along each direction.

use super::{Mat3, Vec3};

/// The product of the Gaussians `(x_i, P_i)`; `None` if a covariance or the sum of the
/// precisions is singular.
pub fn fuse(estimates: &[(Vec3, Mat3)]) -> Option<(Vec3, Mat3)> {
    let mut info = Mat3::zeros();
    let mut v = Vec3::zeros();
    for (x, p) in estimates {
        let pi = p.try_inverse()?;
        info += pi;
        v += pi * x;
    }
    let p = info.try_inverse()?;
    Some((p * v, 0.5 * (p + p.transpose())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_product_of_gaussians() {
        // per axis: (x1/σ1² + x2/σ2²)/(1/σ1² + 1/σ2²)
        let a = (
            Vec3::new(1.0, 0.0, 0.0),
            Mat3::from_diagonal(&Vec3::new(1.0, 4.0, 1.0)),
        );
        let b = (
            Vec3::new(3.0, 2.0, 0.0),
            Mat3::from_diagonal(&Vec3::new(1.0, 1.0, 9.0)),
        );
        let (x, p) = fuse(&[a, b]).unwrap();
        assert!((x.x - 2.0).abs() < 1e-12);
        assert!((x.y - (0.0 / 4.0 + 2.0) / (0.25 + 1.0)).abs() < 1e-12);
        assert!((p[(1, 1)] - 1.0 / 1.25).abs() < 1e-12);
        assert!(fuse(&[(Vec3::zeros(), Mat3::zeros())]).is_none());
    }
}
