//! A small constrained optimiser: augmented Lagrangian (Powell–Hestenes–Rockafellar) over a
//! BFGS inner solver with central-difference gradients.
//!
//! Problems are `min f(x)` subject to `g_i(x) ≤ 0` and `h_j(x) = 0`, for a handful of
//! variables (the best-viewpoint estimator has three). The outer loop minimises
//!
//! L(x) = f(x) + ρ/2 · Σ max(0, g_i + λ_i/ρ)² + Σ ν_j h_j + ρ/2 · Σ h_j²
//!
//! then sets λ_i ← max(0, λ_i + ρ g_i), ν_j ← ν_j + ρ h_j, and multiplies ρ by ten when the
//! worst violation has not fallen to a quarter. L is once differentiable, which is all BFGS
//! with an Armijo backtracking line search needs; gradients are central differences with a
//! step of ∛ε · max(1, |x|). Deterministic: no randomness anywhere.

use nalgebra::{DMatrix, DVector};

/// Tolerances and limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// Largest allowed constraint violation at the solution.
    pub feasibility_tol: f64,
    /// Inner stop: infinity norm of the gradient of L.
    pub gradient_tol: f64,
    /// Outer iterations.
    pub max_outer: usize,
    /// BFGS iterations per outer iteration.
    pub max_inner: usize,
    /// Initial penalty ρ.
    pub initial_penalty: f64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            feasibility_tol: 1e-7,
            gradient_tol: 1e-8,
            max_outer: 40,
            max_inner: 100,
            initial_penalty: 10.0,
        }
    }
}

/// The result of [`minimise`].
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The minimiser found.
    pub x: Vec<f64>,
    /// f at `x`.
    pub f: f64,
    /// Largest violation of any constraint at `x` (0 when feasible).
    pub violation: f64,
    /// Objective evaluations used (including constraint evaluations, which share the call).
    pub evaluations: usize,
    /// Whether the tolerances were met.
    pub converged: bool,
}

/// A constrained problem: the objective and the two constraint families.
pub trait Problem {
    /// Number of variables.
    fn dim(&self) -> usize;
    /// The objective.
    fn objective(&self, x: &[f64]) -> f64;
    /// Appends every `g_i(x)` (feasible when ≤ 0).
    fn inequalities(&self, _x: &[f64], _out: &mut Vec<f64>) {}
    /// Appends every `h_j(x)` (feasible when = 0).
    fn equalities(&self, _x: &[f64], _out: &mut Vec<f64>) {}
}

struct Augmented<'a, P: Problem> {
    p: &'a P,
    lambda: Vec<f64>,
    nu: Vec<f64>,
    rho: f64,
    evals: std::cell::Cell<usize>,
    g: std::cell::RefCell<Vec<f64>>,
    h: std::cell::RefCell<Vec<f64>>,
}

impl<P: Problem> Augmented<'_, P> {
    fn value(&self, x: &[f64]) -> f64 {
        self.evals.set(self.evals.get() + 1);
        let mut v = self.p.objective(x);
        let (mut g, mut h) = (self.g.borrow_mut(), self.h.borrow_mut());
        g.clear();
        h.clear();
        self.p.inequalities(x, &mut g);
        self.p.equalities(x, &mut h);
        for (i, gi) in g.iter().enumerate() {
            let l = self.lambda.get(i).copied().unwrap_or(0.0);
            let t = (gi + l / self.rho).max(0.0);
            v += 0.5 * self.rho * t * t - 0.5 * l * l / self.rho;
        }
        for (j, hj) in h.iter().enumerate() {
            v += self.nu.get(j).copied().unwrap_or(0.0) * hj + 0.5 * self.rho * hj * hj;
        }
        if v.is_nan() { f64::INFINITY } else { v }
    }

    fn gradient(&self, x: &DVector<f64>) -> DVector<f64> {
        let mut g = DVector::zeros(x.len());
        let mut xp = x.as_slice().to_vec();
        for i in 0..x.len() {
            let h = 6.055e-6 * x[i].abs().max(1.0); // ∛ε
            let xi = xp[i];
            xp[i] = xi + h;
            let fp = self.value(&xp);
            xp[i] = xi - h;
            let fm = self.value(&xp);
            xp[i] = xi;
            g[i] = (fp - fm) / (2.0 * h);
        }
        g
    }

    /// BFGS from `x`; returns the new point.
    fn bfgs(&self, x: DVector<f64>, opts: &Options) -> DVector<f64> {
        let n = x.len();
        let mut x = x;
        let mut fx = self.value(x.as_slice());
        let mut g = self.gradient(&x);
        let mut hinv = DMatrix::<f64>::identity(n, n);
        let mut fresh = true;
        for _ in 0..opts.max_inner {
            if g.amax() < opts.gradient_tol {
                break;
            }
            let mut d = -(&hinv * &g);
            if d.dot(&g) >= 0.0 {
                hinv = DMatrix::identity(n, n);
                d = -g.clone();
                fresh = true;
            }
            // never jump further than the scale of x in one step: a steepest-descent step
            // of length ‖g‖ can land in a far, unbounded valley of L
            let max_len = 0.5 * (1.0 + x.norm());
            let len = d.norm();
            if len > max_len {
                d *= max_len / len;
            }
            let slope = d.dot(&g);
            let mut t = 1.0;
            let mut accepted = None;
            for _ in 0..60 {
                let xn = &x + &d * t;
                let fnew = self.value(xn.as_slice());
                if fnew <= fx + 1e-4 * t * slope {
                    accepted = Some((xn, fnew));
                    break;
                }
                t *= 0.5;
            }
            let Some((xn, fnew)) = accepted else { break };
            let gn = self.gradient(&xn);
            let s = &xn - &x;
            let y = &gn - &g;
            let sy = s.dot(&y);
            if sy > 1e-16 * s.norm() * y.norm() {
                if fresh {
                    // scale the identity to the curvature just seen (Nocedal & Wright eq. 6.20)
                    hinv = DMatrix::identity(n, n) * (sy / y.dot(&y));
                }
                let rho = 1.0 / sy;
                let i = DMatrix::<f64>::identity(n, n);
                let a = &i - &s * y.transpose() * rho;
                let b = &i - &y * s.transpose() * rho;
                hinv = &a * &hinv * &b + &s * s.transpose() * rho;
            }
            let small = s.amax() <= 1e-10 * (1.0 + x.amax());
            x = xn;
            fx = fnew;
            g = gn;
            if small {
                // a poor quasi-Newton model gives tiny steps: restart from steepest descent
                // once before giving up
                if fresh {
                    break;
                }
                hinv = DMatrix::identity(n, n);
                fresh = true;
            } else {
                fresh = false;
            }
        }
        x
    }
}

/// Minimises `p` from `x0` (which need not be feasible).
pub fn minimise<P: Problem>(p: &P, x0: &[f64], opts: &Options) -> Solution {
    assert_eq!(x0.len(), p.dim(), "starting point has the wrong dimension");
    let mut al = Augmented {
        p,
        lambda: Vec::new(),
        nu: Vec::new(),
        rho: opts.initial_penalty,
        evals: std::cell::Cell::new(0),
        g: Default::default(),
        h: Default::default(),
    };
    let mut x = DVector::from_column_slice(x0);
    let mut prev_violation = f64::INFINITY;
    let mut converged = false;
    let (mut g, mut h) = (Vec::new(), Vec::new());
    for _ in 0..opts.max_outer {
        let x_prev = x.clone();
        x = al.bfgs(x, opts);
        g.clear();
        h.clear();
        p.inequalities(x.as_slice(), &mut g);
        p.equalities(x.as_slice(), &mut h);
        al.lambda.resize(g.len(), 0.0);
        al.nu.resize(h.len(), 0.0);
        for (l, gi) in al.lambda.iter_mut().zip(&g) {
            *l = (*l + al.rho * gi).max(0.0);
        }
        for (nu, hj) in al.nu.iter_mut().zip(&h) {
            *nu += al.rho * hj;
        }
        let violation = violation_of(&g, &h);
        let moved = (&x - &x_prev).amax();
        // complementarity: a multiplier may only be positive on an active constraint
        let slack = al
            .lambda
            .iter()
            .zip(&g)
            .map(|(l, gi)| l.min(-gi).abs())
            .fold(0.0, f64::max);
        if violation <= opts.feasibility_tol
            && slack <= opts.feasibility_tol
            && moved <= 1e-9 * (1.0 + x.amax())
        {
            converged = true;
            break;
        }
        if violation > 0.25 * prev_violation {
            al.rho = (al.rho * 10.0).min(1e12);
        }
        prev_violation = violation;
    }
    g.clear();
    h.clear();
    p.inequalities(x.as_slice(), &mut g);
    p.equalities(x.as_slice(), &mut h);
    let violation = violation_of(&g, &h);
    Solution {
        f: p.objective(x.as_slice()),
        x: x.as_slice().to_vec(),
        violation,
        evaluations: al.evals.get(),
        converged: converged || violation <= opts.feasibility_tol,
    }
}

fn violation_of(g: &[f64], h: &[f64]) -> f64 {
    g.iter()
        .map(|v| v.max(0.0))
        .chain(h.iter().map(|v| v.abs()))
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hock & Schittkowski problem 71: f* = 17.0140173 at (1, 4.7429994, 3.8211503, 1.3794082).
    struct Hs71;
    impl Problem for Hs71 {
        fn dim(&self) -> usize {
            4
        }
        fn objective(&self, x: &[f64]) -> f64 {
            x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2]
        }
        fn inequalities(&self, x: &[f64], out: &mut Vec<f64>) {
            out.push(25.0 - x[0] * x[1] * x[2] * x[3]);
            for &xi in x {
                out.push(1.0 - xi);
                out.push(xi - 5.0);
            }
        }
        fn equalities(&self, x: &[f64], out: &mut Vec<f64>) {
            out.push(x.iter().map(|v| v * v).sum::<f64>() - 40.0);
        }
    }

    #[test]
    fn hock_schittkowski_71() {
        let s = minimise(&Hs71, &[1.0, 5.0, 5.0, 1.0], &Options::default());
        assert!(s.converged && s.violation < 1e-7, "{s:?}");
        assert!((s.f - 17.014_017_3).abs() < 1e-5, "{s:?}");
        let want = [1.0, 4.742_999_4, 3.821_150_3, 1.379_408_2];
        for (a, b) in s.x.iter().zip(want) {
            assert!((a - b).abs() < 1e-4, "{s:?}");
        }
    }

    /// min (x−2)² + (y−1)² s.t. x² ≤ y, x + y ≤ 2: the optimum is (1, 1) with f = 1, both
    /// constraints active (a textbook KKT example).
    struct Textbook;
    impl Problem for Textbook {
        fn dim(&self) -> usize {
            2
        }
        fn objective(&self, x: &[f64]) -> f64 {
            (x[0] - 2.0).powi(2) + (x[1] - 1.0).powi(2)
        }
        fn inequalities(&self, x: &[f64], out: &mut Vec<f64>) {
            out.push(x[0] * x[0] - x[1]);
            out.push(x[0] + x[1] - 2.0);
        }
    }

    #[test]
    fn two_active_constraints() {
        let s = minimise(&Textbook, &[0.0, 0.0], &Options::default());
        assert!(s.converged, "{s:?}");
        assert!(
            (s.x[0] - 1.0).abs() < 1e-6 && (s.x[1] - 1.0).abs() < 1e-6,
            "{s:?}"
        );
        assert!((s.f - 1.0).abs() < 1e-6);
    }

    /// Projection onto the unit ball: min ‖x − p‖² s.t. ‖x‖² ≤ 1 gives p/‖p‖ when ‖p‖ > 1,
    /// and p itself (constraint inactive) when ‖p‖ < 1.
    struct Ball([f64; 3]);
    impl Problem for Ball {
        fn dim(&self) -> usize {
            3
        }
        fn objective(&self, x: &[f64]) -> f64 {
            x.iter().zip(&self.0).map(|(a, b)| (a - b).powi(2)).sum()
        }
        fn inequalities(&self, x: &[f64], out: &mut Vec<f64>) {
            out.push(x.iter().map(|v| v * v).sum::<f64>() - 1.0);
        }
    }

    #[test]
    fn projection_onto_a_ball() {
        let p = [2.0, -1.0, 2.0];
        let s = minimise(&Ball(p), &[0.0; 3], &Options::default());
        for (a, b) in s.x.iter().zip(p) {
            assert!((a - b / 3.0).abs() < 1e-6, "{s:?}");
        }
        let q = [0.3, 0.2, -0.1];
        let s = minimise(&Ball(q), &[0.9, 0.0, 0.0], &Options::default());
        for (a, b) in s.x.iter().zip(q) {
            assert!((a - b).abs() < 1e-6, "{s:?}");
        }
    }
}
