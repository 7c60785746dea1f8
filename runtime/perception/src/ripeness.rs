//! The HSV ripeness (fixation) classifier of thesis §3.2.4.2 and §3.3.3.1.
//!
//! A box's pixels are converted to OpenCV's 8-bit hue (0–179, degrees halved). Tomato hues
//! straddle red's wrap-around (170–179 and 0–10), so the origin is shifted by
//! [`HUE_SHIFT`]: h' = (h + 30) mod 180 puts red at 20–40, yellow near 55 and green at
//! 65–90, one contiguous range — the thesis shifts the origin for the same reason without
//! printing the amount. A one-dimensional Gaussian mixture is fitted to the shifted hues by
//! EM; the component with the largest weight is the fruit (the background is the smaller
//! mixture), and its mean is the box's hue. A quadratic least-squares map from that mean to
//! the class index (Green 0, Turning 1, Light Red 2, Red 3), fitted from labelled boxes,
//! classifies: the index rounded and clamped.

/// The hue origin shift, OpenCV hue units.
pub const HUE_SHIFT: u16 = 30;

/// OpenCV's 8-bit hue of an RGB pixel: 0–179 (degrees / 2, rounded; grey is 0).
pub fn hue(r: u8, g: u8, b: u8) -> u8 {
    let (r, g, b) = (r as f64, g as f64, b as f64);
    let v = r.max(g).max(b);
    let d = v - r.min(g).min(b);
    if d == 0.0 {
        return 0;
    }
    let mut h = if v == r {
        60.0 * (g - b) / d
    } else if v == g {
        120.0 + 60.0 * (b - r) / d
    } else {
        240.0 + 60.0 * (r - g) / d
    };
    if h < 0.0 {
        h += 360.0;
    }
    ((h / 2.0).round() as u16 % 180) as u8
}

/// The shifted hue h' = (h + [`HUE_SHIFT`]) mod 180.
pub fn shifted_hue(r: u8, g: u8, b: u8) -> f64 {
    ((hue(r, g, b) as u16 + HUE_SHIFT) % 180) as f64
}

/// A one-dimensional Gaussian mixture.
#[derive(Debug, Clone, PartialEq)]
pub struct Mixture {
    /// Component weights (sum to one).
    pub weights: Vec<f64>,
    /// Component means.
    pub means: Vec<f64>,
    /// Component variances.
    pub variances: Vec<f64>,
}

impl Mixture {
    /// The mean of the component with the largest weight.
    pub fn dominant_mean(&self) -> f64 {
        let k = (0..self.weights.len()).fold(0, |b, k| {
            if self.weights[k] > self.weights[b] {
                k
            } else {
                b
            }
        });
        self.means[k]
    }
}

/// Fits `k` Gaussians to `x` by EM: deterministic start at evenly spaced quantiles, at most
/// `iters` iterations, variances floored at 0.25 (hues are integers). `None` for no data.
pub fn fit_mixture(x: &[f64], k: usize, iters: usize) -> Option<Mixture> {
    if x.is_empty() || k == 0 {
        return None;
    }
    let mut sorted = x.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).max(0.25);
    let mut m = Mixture {
        weights: vec![1.0 / k as f64; k],
        means: (0..k)
            .map(|j| sorted[((j as f64 + 0.5) / k as f64 * (x.len() - 1) as f64) as usize])
            .collect(),
        variances: vec![var / k as f64; k],
    };
    let mut resp = vec![0.0; x.len() * k];
    let mut last = f64::NEG_INFINITY;
    for _ in 0..iters {
        // E step (log-sum-exp per point)
        let mut ll = 0.0;
        for (i, &xi) in x.iter().enumerate() {
            let logs: Vec<f64> = (0..k)
                .map(|j| {
                    let v = m.variances[j];
                    m.weights[j].max(1e-300).ln()
                        - 0.5
                            * ((2.0 * std::f64::consts::PI * v).ln()
                                + (xi - m.means[j]).powi(2) / v)
                })
                .collect();
            let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = logs.iter().map(|l| (l - top).exp()).sum();
            ll += top + z.ln();
            for j in 0..k {
                resp[i * k + j] = (logs[j] - top).exp() / z;
            }
        }
        // M step
        for j in 0..k {
            let nj: f64 = (0..x.len()).map(|i| resp[i * k + j]).sum();
            if nj < 1e-9 {
                m.weights[j] = 0.0;
                continue;
            }
            let mu = (0..x.len()).map(|i| resp[i * k + j] * x[i]).sum::<f64>() / nj;
            let v = (0..x.len())
                .map(|i| resp[i * k + j] * (x[i] - mu).powi(2))
                .sum::<f64>()
                / nj;
            m.weights[j] = nj / n;
            m.means[j] = mu;
            m.variances[j] = v.max(0.25);
        }
        if (ll - last).abs() <= 1e-9 * ll.abs().max(1.0) {
            break;
        }
        last = ll;
    }
    Some(m)
}

/// The hue of a box: the dominant mixture component's mean of its pixels' shifted hues
/// (`pixels` as RGB triples).
pub fn box_hue(pixels: &[[u8; 3]], components: usize) -> Option<f64> {
    let h: Vec<f64> = pixels
        .iter()
        .map(|p| shifted_hue(p[0], p[1], p[2]))
        .collect();
    fit_mixture(&h, components, 200).map(|m| m.dominant_mean())
}

/// class ≈ a·h² + b·h + c.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuadraticMap {
    /// Coefficients (a, b, c).
    pub coefficients: [f64; 3],
}

impl QuadraticMap {
    /// Least-squares fit of class indices to hues (normal equations, solved exactly; at least
    /// three distinct hues). `None` when degenerate.
    pub fn fit(hues: &[f64], classes: &[usize]) -> Option<Self> {
        if hues.len() != classes.len() || hues.len() < 3 {
            return None;
        }
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        let mut atb = nalgebra::Vector3::<f64>::zeros();
        for (&h, &c) in hues.iter().zip(classes) {
            let row = nalgebra::Vector3::new(h * h, h, 1.0);
            ata += row * row.transpose();
            atb += row * c as f64;
        }
        let sol = ata.lu().solve(&atb)?;
        sol.iter().all(|v| v.is_finite()).then_some(QuadraticMap {
            coefficients: [sol[0], sol[1], sol[2]],
        })
    }

    /// The class index for a hue: the map's value rounded and clamped to 0 … `classes − 1`.
    pub fn classify(&self, hue: f64, classes: usize) -> usize {
        let [a, b, c] = self.coefficients;
        let v = a * hue * hue + b * hue + c;
        (v.round().max(0.0) as usize).min(classes.saturating_sub(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opencv_hue_of_primaries_and_mixes() {
        assert_eq!(hue(255, 0, 0), 0);
        assert_eq!(hue(0, 255, 0), 60);
        assert_eq!(hue(0, 0, 255), 120);
        assert_eq!(hue(255, 255, 0), 30);
        assert_eq!(hue(255, 0, 128), 165); // 330.1° / 2
        assert_eq!(hue(90, 90, 90), 0);
        // red both sides of the wrap become contiguous after the shift
        assert!(shifted_hue(255, 0, 20) < shifted_hue(255, 60, 0));
    }

    #[test]
    fn em_finds_the_heavier_component() {
        // 70 % fruit at hue 40 ± 3, 30 % leaves at 85 ± 4 (deterministic pseudo-samples)
        let mut x = Vec::new();
        for i in 0..700 {
            x.push(40.0 + 3.0 * ((i as f64 * 0.731).sin() * 1.7));
        }
        for i in 0..300 {
            x.push(85.0 + 4.0 * ((i as f64 * 1.31).cos() * 1.7));
        }
        let m = fit_mixture(&x, 2, 300).unwrap();
        assert!((m.dominant_mean() - 40.0).abs() < 0.5, "{m:?}");
        let total: f64 = m.weights.iter().sum();
        assert!((total - 1.0).abs() < 1e-9);
    }

    #[test]
    fn quadratic_fit_is_exact_on_a_quadratic_and_separates_ripeness() {
        // c(h) = (h − 20)²/400 takes the integer values 0, 1, 4 at h = 20, 40, 60
        let q = QuadraticMap::fit(&[20.0, 40.0, 60.0, 20.0, 60.0], &[0, 1, 4, 0, 4]).unwrap();
        let [a, b, c] = q.coefficients;
        assert!(
            (a - 1.0 / 400.0).abs() < 1e-12 && (b + 0.1).abs() < 1e-10 && (c - 1.0).abs() < 1e-8,
            "{q:?}"
        );
        // class means along the shifted hue (Red 30, Light Red 45, Turning 60, Green 80),
        // boxes scattered ±3 around them: the fitted map classifies every box
        let centres = [80.0, 60.0, 45.0, 30.0]; // class 0 Green … 3 Red
        let (mut hs, mut cs) = (Vec::new(), Vec::new());
        for (c, &m) in centres.iter().enumerate() {
            for k in 0..10 {
                hs.push(m + 3.0 * ((k as f64) * 0.9).sin());
                cs.push(c);
            }
        }
        let q = QuadraticMap::fit(&hs, &cs).unwrap();
        assert!(
            hs.iter().zip(&cs).all(|(h, c)| q.classify(*h, 4) == *c),
            "{q:?}"
        );
        assert_eq!(QuadraticMap::fit(&[1.0, 1.0, 1.0], &[0, 1, 2]), None);
    }
}
