//! The best-viewpoint estimator (§4.2.2, eqs. 4.15–4.43).
//!
//! The next camera position ĉ minimises the uncertainty left after observing the fruit from
//! there. The camera's observation covariance Σ_c is fixed in the camera frame (eq. 4.18,
//! largest along the optical axis); seen from ĉ it is Σ_n = R Σ_c Rᵀ (eq. 4.19) with R the
//! look-at rotation of eqs. 4.21–4.24. Fused with what is known so far, Σ_o, the precision is
//! P = Σ_o⁻¹ + Σ_n⁻¹ (4.26) and the losses are
//!
//! - dispersion, f = −ln det P (4.28), and
//! - maximum eigenvalue, f = max |eig((Σ_o⁻¹ + Σ_n⁻¹)⁻¹)| = 1/λ_min(P) (4.29),
//!
//! optionally plus the approach term β · act(i, a, b) · ‖k̂ − ĉ‖ with the sigmoid act (4.30,
//! 4.31). The constraints are the workspace sphere (4.32), the fruit sphere (4.33), the field
//! of view (4.34–4.37), the plant-row plane (4.38–4.40), the distance band (4.41–4.42) and
//! the step radius (4.43).
//!
//! Where the printed equations are garbled we use what they evidently mean, and say so:
//! the band is l_min ≤ ‖ĉ − k̂‖ ≤ l_max; e_c⊥ in 4.35 is the horizontal perpendicular
//! (−e_c,y, e_c,x, 0), normalised; the field-of-view constraint 4.37 keeps the angle to the
//! fruit's rim *below* HFOV/2, i.e. cos(HFOV/2) − cos(angle) ≤ 0; z_C in 4.23 is the cross
//! product e_x × e_y. E2.5's "kinematic constraints" of the Manipulator-H are not printed:
//! [`Kinematics`] stands in for them with the two limits every arm has, a dead zone around its
//! own base and a floor.
//!
//! The loss values are divided by a constant per step (the maximum-eigenvalue loss by
//! λ_max(Σ_o), the dispersion shifted by ln det Σ_o) so that the optimiser sees numbers of
//! order one; neither changes the minimiser.

use super::camera::look_rotation;
use super::optim::{self, Problem};
use super::{Mat3, Vec3};

/// The scalar loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Loss {
    /// −ln det(Σ_o⁻¹ + Σ_n⁻¹) (eq. 4.28).
    Dispersion,
    /// Largest eigenvalue of the fused covariance (eq. 4.29).
    MaxEigenvalue,
}

/// The approach term of eq. 4.31.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    /// α, the scale of the observability loss.
    pub alpha: f64,
    /// β, the scale of the distance term.
    pub beta: f64,
    /// a, the steepness of the sigmoid.
    pub a: f64,
    /// b, the iteration at which the sigmoid is one half.
    pub b: f64,
}

/// The E2.5 stand-in for the manipulator's kinematic limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kinematics {
    /// The camera stays at least this far from the workspace centre m (metres).
    pub inner_radius: f64,
    /// The camera stays at least this high (base-frame z, metres).
    pub min_height: f64,
}

/// Which constraints apply; `None` leaves one out.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Constraints {
    /// l_min ≤ ‖ĉ − k̂‖ ≤ l_max (4.41–4.42).
    pub distance: Option<(f64, f64)>,
    /// ‖ĉ − m‖ ≤ r_m (4.32): (m, r_m).
    pub workspace: Option<(Vec3, f64)>,
    /// ‖ĉ − k̂‖ ≥ r_k (4.33).
    pub fruit_radius: Option<f64>,
    /// The fruit's rim within HFOV/2 of the optical axis (4.37): the HFOV in radians. Uses
    /// `fruit_radius` (or 4 cm) as r_k.
    pub fov: Option<f64>,
    /// The plant-row plane d metres beyond the fruit (4.40).
    pub plane: Option<f64>,
    /// ‖ĉ − c_k‖ ≤ r_d (4.43).
    pub step: Option<f64>,
    /// Kinematic stand-in (E2.5).
    pub kinematics: Option<Kinematics>,
}

/// The estimator's configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bve {
    /// Loss.
    pub loss: Loss,
    /// Σ_c, the observation covariance in the camera body frame (x along the optical axis).
    pub camera_cov: Mat3,
    /// Constraints.
    pub constraints: Constraints,
    /// Approach term, if any.
    pub approach: Option<Approach>,
}

/// Σ_n = R Σ_c Rᵀ for a camera at `c` looking at `k` (eq. 4.19).
pub fn observation_cov(camera_cov: &Mat3, k: &Vec3, c: &Vec3) -> Mat3 {
    let r = look_rotation(k - c);
    r * camera_cov * r.transpose()
}

/// Eigenvalues of a symmetric 3×3 matrix, ascending, by the closed form of Smith (1961).
pub fn sym3_eigenvalues(a: &Mat3) -> [f64; 3] {
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    if p1 <= 1e-30 * (q * q).max(1e-300) {
        let mut d = [a[(0, 0)], a[(1, 1)], a[(2, 2)]];
        d.sort_by(f64::total_cmp);
        return d;
    }
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let b = (a - Mat3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let e1 = q + 2.0 * p * phi.cos();
    let e3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    let e2 = 3.0 * q - e1 - e3;
    let mut e = [e1, e2, e3];
    e.sort_by(f64::total_cmp);
    e
}

/// The sigmoid of eq. 4.30.
pub fn act(i: f64, a: f64, b: f64) -> f64 {
    1.0 / (1.0 + (-a * (i - b)).exp())
}

/// One step's problem: everything fixed but ĉ.
struct Step<'a> {
    bve: &'a Bve,
    k: Vec3,
    c_prev: Vec3,
    so_inv: Mat3,
    loss_scale: f64,
    loss_shift: f64,
    iteration: f64,
    cam_inv: Mat3,
}

impl Step<'_> {
    fn loss(&self, c: &Vec3) -> f64 {
        let r = look_rotation(self.k - c);
        let p = self.so_inv + r * self.cam_inv * r.transpose();
        let f = match self.bve.loss {
            Loss::Dispersion => -p.determinant().max(1e-300).ln() - self.loss_shift,
            Loss::MaxEigenvalue => self.loss_scale / sym3_eigenvalues(&p)[0].max(1e-300),
        };
        match self.bve.approach {
            None => f,
            Some(ap) => {
                ap.alpha * f + ap.beta * act(self.iteration, ap.a, ap.b) * (self.k - c).norm()
            }
        }
    }
}

impl Problem for Step<'_> {
    fn dim(&self) -> usize {
        3
    }
    fn objective(&self, x: &[f64]) -> f64 {
        self.loss(&Vec3::new(x[0], x[1], x[2]))
    }
    fn inequalities(&self, x: &[f64], out: &mut Vec<f64>) {
        let c = Vec3::new(x[0], x[1], x[2]);
        let cs = &self.bve.constraints;
        let k = self.k;
        let dist = (c - k).norm();
        if let Some((lo, hi)) = cs.distance {
            out.push(lo - dist);
            out.push(dist - hi);
        }
        if let Some((m, rm)) = cs.workspace {
            out.push((c - m).norm_squared() - rm * rm);
        }
        if let Some(rk) = cs.fruit_radius {
            out.push(rk * rk - (c - k).norm_squared());
        }
        if let Some(hfov) = cs.fov {
            let rk = cs.fruit_radius.unwrap_or(0.04);
            let ec = (k - c) / dist.max(1e-12);
            let h = (ec.x * ec.x + ec.y * ec.y).sqrt();
            let perp = if h > 1e-9 {
                Vec3::new(-ec.y / h, ec.x / h, 0.0)
            } else {
                Vec3::x()
            };
            let xlim = k + perp * rk;
            let to = xlim - c;
            out.push((0.5 * hfov).cos() - to.dot(&ec) / to.norm().max(1e-12));
        }
        if let Some(d) = cs.plane {
            let n = Vec3::new(k.x, k.y, 0.0);
            let nn = n.norm();
            if nn > 1e-9 {
                let en = n / nn;
                let w = k - en * d;
                out.push(en.dot(&(c - w)));
            }
        }
        if let Some(rd) = cs.step {
            out.push((c - self.c_prev).norm() - rd);
        }
        if let Some(kin) = cs.kinematics {
            let m = cs.workspace.map(|w| w.0).unwrap_or_else(Vec3::zeros);
            out.push(kin.inner_radius - (c - m).norm());
            out.push(kin.min_height - c.z);
        }
    }
}

/// The outcome of one viewpoint optimisation.
#[derive(Debug, Clone, PartialEq)]
pub struct Viewpoint {
    /// The next camera position ĉ.
    pub position: Vec3,
    /// The loss there.
    pub loss: f64,
    /// Largest constraint violation left (0 when every constraint holds).
    pub violation: f64,
}

impl Bve {
    /// The next viewpoint from camera position `c_prev`, fruit estimate `k` and current
    /// covariance `sigma_o`, at estimator iteration `iteration` (for the approach term).
    pub fn next_viewpoint(
        &self,
        c_prev: &Vec3,
        k: &Vec3,
        sigma_o: &Mat3,
        iteration: usize,
    ) -> Viewpoint {
        let so_inv = sigma_o
            .try_inverse()
            .unwrap_or_else(|| Mat3::identity() * 1e12);
        let cam_inv = self
            .camera_cov
            .try_inverse()
            .unwrap_or_else(|| Mat3::identity() * 1e12);
        let step = Step {
            bve: self,
            k: *k,
            c_prev: *c_prev,
            so_inv,
            loss_scale: sym3_eigenvalues(&so_inv)[0].max(1e-300),
            loss_shift: -so_inv.determinant().max(1e-300).ln(),
            iteration: iteration as f64,
            cam_inv,
        };
        // Looking again from where Σ_o was observed is a critical point of both losses (by
        // symmetry the gradient vanishes there), so the search starts from two points just
        // off it, across the line of sight, and keeps the better feasible answer.
        let basis = look_rotation(k - c_prev);
        let nudge = 0.25
            * self
                .constraints
                .step
                .unwrap_or(0.04 * (k - c_prev).norm().max(0.1));
        let mut best: Option<Viewpoint> = None;
        for axis in [1, 2] {
            let x0 = c_prev + basis.column(axis) * nudge;
            // constraints are in metres and the losses of order one: start with a penalty that
            // makes a centimetre of violation cost about as much as the loss can gain
            let opts = optim::Options {
                initial_penalty: 1e3,
                ..Default::default()
            };
            let s = optim::minimise(&step, x0.as_slice(), &opts);
            let position = Vec3::new(s.x[0], s.x[1], s.x[2]);
            let cand = Viewpoint {
                position,
                loss: step.loss(&position),
                violation: s.violation,
            };
            let better = match &best {
                None => true,
                Some(b) => {
                    let (feasible, bfeasible) = (cand.violation <= 1e-6, b.violation <= 1e-6);
                    (feasible && !bfeasible)
                        || (feasible == bfeasible
                            && (cand.loss, cand.violation) < (b.loss, b.violation))
                }
            };
            if better {
                best = Some(cand);
            }
        }
        best.expect("two starts")
    }
}

/// Σ_u = (Σ_o⁻¹ + Σ_n⁻¹)⁻¹ (eq. 4.25): the covariance after observing from `c`.
pub fn fused_cov(sigma_o: &Mat3, camera_cov: &Mat3, k: &Vec3, c: &Vec3) -> Mat3 {
    let sn = observation_cov(camera_cov, k, c);
    match (sigma_o.try_inverse(), sn.try_inverse()) {
        (Some(a), Some(b)) => (a + b).try_inverse().unwrap_or(*sigma_o),
        _ => *sigma_o,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_eigenvalues_match_nalgebra() {
        let a = Mat3::new(4.0, 1.0, -2.0, 1.0, 2.0, 0.5, -2.0, 0.5, 3.0);
        let mut want: Vec<f64> = a.symmetric_eigen().eigenvalues.iter().copied().collect();
        want.sort_by(f64::total_cmp);
        let got = sym3_eigenvalues(&a);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-12, "{got:?} vs {want:?}");
        }
        assert_eq!(
            sym3_eigenvalues(&Mat3::from_diagonal(&Vec3::new(3.0, 1.0, 2.0))),
            [1.0, 2.0, 3.0]
        );
    }

    #[test]
    fn the_best_second_view_is_orthogonal_to_the_first() {
        // Σ_o from one look along +x; with no constraints but the distance band the next
        // look should be along an axis orthogonal to x, i.e. the camera moves off the x line.
        let cam = Mat3::from_diagonal(&Vec3::new(
            0.05f64.powi(2),
            0.01f64.powi(2),
            0.01f64.powi(2),
        ));
        let k = Vec3::new(1.0, 0.0, 0.5);
        let c0 = Vec3::new(0.0, 0.0, 0.5);
        let so = observation_cov(&cam, &k, &c0);
        let bve = Bve {
            loss: Loss::Dispersion,
            camera_cov: cam,
            constraints: Constraints {
                distance: Some((0.9, 1.1)),
                ..Default::default()
            },
            approach: None,
        };
        let v = bve.next_viewpoint(&Vec3::new(0.05, 0.1, 0.52), &k, &so, 0);
        let dir = (k - v.position).normalize();
        let first = (k - c0).normalize();
        assert!(
            dir.dot(&first).abs() < 1e-3,
            "not orthogonal: {:?} (cos {})",
            v.position,
            dir.dot(&first)
        );
        assert!(v.violation < 1e-6);
        // and the dispersion there equals the analytic optimum: both axes measured at 0.01 m
        let p = so.try_inverse().unwrap()
            + observation_cov(&cam, &k, &v.position)
                .try_inverse()
                .unwrap();
        let want = -(1.0 / 0.05f64.powi(2) + 1.0 / 0.01f64.powi(2)).powi(2).ln()
            - (2.0 / 0.01f64.powi(2)).ln();
        assert!((-p.determinant().ln() - want).abs() < 1e-6);
    }

    #[test]
    fn the_approach_term_pulls_the_camera_in_once_active() {
        // eq. 4.31: with act(i, a, b) ≈ 0 the distance term is off; well past b it dominates
        let cam = Mat3::from_diagonal(&Vec3::new(0.0025, 0.0001, 0.0001));
        let k = Vec3::new(1.0, 0.0, 0.5);
        let c0 = Vec3::new(0.1, 0.05, 0.5);
        let so = observation_cov(&cam, &k, &c0);
        let bve = Bve {
            loss: Loss::Dispersion,
            camera_cov: cam,
            constraints: Constraints {
                step: Some(0.02),
                ..Default::default()
            },
            approach: Some(Approach {
                alpha: 1.0,
                beta: 50.0,
                a: 2.0,
                b: 20.0,
            }),
        };
        assert!(act(0.0, 2.0, 20.0) < 1e-15 && (act(20.0, 2.0, 20.0) - 0.5).abs() < 1e-15);
        let early = bve.next_viewpoint(&c0, &k, &so, 0);
        let late = bve.next_viewpoint(&c0, &k, &so, 40);
        let d0 = (k - c0).norm();
        assert!(
            (k - late.position).norm() < d0 - 0.019,
            "late: {:?}",
            late.position
        );
        assert!(
            (k - early.position).norm() > (k - late.position).norm() + 0.01,
            "early: {:?}",
            early.position
        );
    }

    #[test]
    fn step_radius_and_workspace_hold() {
        let cam = Mat3::from_diagonal(&Vec3::new(0.0025, 0.0001, 0.0001));
        let k = Vec3::new(1.0, 0.1, 0.5);
        let c0 = Vec3::new(0.1, 0.0, 0.4);
        let so = observation_cov(&cam, &k, &c0);
        for loss in [Loss::Dispersion, Loss::MaxEigenvalue] {
            let bve = Bve {
                loss,
                camera_cov: cam,
                constraints: Constraints {
                    distance: Some((0.8, 1.0)),
                    workspace: Some((Vec3::new(0.0, 0.0, 0.159), 0.645)),
                    step: Some(0.02),
                    ..Default::default()
                },
                approach: None,
            };
            let v = bve.next_viewpoint(&c0, &k, &so, 0);
            assert!(
                (v.position - c0).norm() <= 0.02 + 1e-6,
                "{loss:?}: {:?}",
                v.position
            );
            assert!((v.position - Vec3::new(0.0, 0.0, 0.159)).norm() <= 0.645 + 1e-6);
            assert!(
                v.loss
                    < Step {
                        bve: &bve,
                        k,
                        c_prev: c0,
                        so_inv: so.try_inverse().unwrap(),
                        loss_scale: sym3_eigenvalues(&so.try_inverse().unwrap())[0],
                        loss_shift: -so.try_inverse().unwrap().determinant().ln(),
                        iteration: 0.0,
                        cam_inv: cam.try_inverse().unwrap(),
                    }
                    .loss(&c0),
                "{loss:?}: moving must help"
            );
        }
    }
}
