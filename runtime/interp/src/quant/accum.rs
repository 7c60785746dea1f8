//! Exact integer accumulation for the quantised kernels.
//!
//! Integer convolutions and matrix products accumulate `Σ w·x` over int8 weights and
//! offset int8 inputs. Every such product is below 2^16 in magnitude and a sum of 2^37 of
//! them is still exactly representable in an f64, so the accumulation runs through the
//! interpreter's DGEMM and every result is the exact integer a target's int32
//! accumulator holds (targets overflow only past 2^31, far beyond any layer here; the
//! callers convert with a check).

use rayon::prelude::*;
use trellis_ir::Conv;

/// `C (m×n) = A (m×k) · B (k×n)`, all row-major and contiguous.
pub fn dgemm(m: usize, k: usize, n: usize, a: &[f64], b: &[f64], c: &mut [f64]) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    let mat = |ptr: *const f64, rs: usize| crate::gemm::Mat {
        ptr,
        rs: rs as isize,
        cs: 1,
    };
    // SAFETY: the slices hold matrices of the stated shapes (checked above), row-major
    // with unit column stride; `c` is a distinct mutable slice.
    unsafe {
        crate::gemm::gemm(
            (m, k, n),
            mat(a.as_ptr(), k),
            mat(b.as_ptr(), n),
            c.as_mut_ptr(),
            n,
            false,
            true,
        );
    }
}

/// Convolution sums of `x` (`[N,C,H,W]`, already offset so that padding is 0) with
/// integer weights `w` (`[M,C/g,kh,kw]`); returns `[N,M,oh,ow]` exact sums.
pub fn conv(
    c: &Conv,
    x: &[f64],
    xs: &[usize],
    w: &[f64],
    ws: &[usize],
    (oh, ow): (usize, usize),
) -> Vec<f64> {
    let (n, ci, h, wd) = (xs[0], xs[1], xs[2], xs[3]);
    let (m, cg, kh, kw) = (ws[0], ws[1], ws[2], ws[3]);
    let g = c.group;
    let mg = m / g;
    let k = cg * kh * kw;
    let np = oh * ow;
    let mut y = vec![0f64; n * m * np];
    if cg == 1 && g == ci && g > 1 {
        // Depthwise: one tap loop per output channel.
        y.par_chunks_mut(np).enumerate().for_each(|(bo, out)| {
            let (b, o) = (bo / m, bo % m);
            let ch = o / mg;
            let xc = &x[(b * ci + ch) * h * wd..][..h * wd];
            let wk = &w[o * kh * kw..][..kh * kw];
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = 0.0;
                    for ky in 0..kh {
                        let iy =
                            (oy * c.strides[0] + ky * c.dilations[0]) as isize - c.pads[0] as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        for kx in 0..kw {
                            let ix = (ox * c.strides[1] + kx * c.dilations[1]) as isize
                                - c.pads[1] as isize;
                            if ix < 0 || ix >= wd as isize {
                                continue;
                            }
                            s += wk[ky * kw + kx] * xc[iy as usize * wd + ix as usize];
                        }
                    }
                    out[oy * ow + ox] = s;
                }
            }
        });
        return y;
    }
    let mut col = vec![0f64; k * np];
    for b in 0..n {
        for gi in 0..g {
            let xg = &x[(b * ci + gi * cg) * h * wd..][..cg * h * wd];
            col.par_chunks_mut(np).enumerate().for_each(|(r, row)| {
                let (ch, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
                let plane = &xg[ch * h * wd..][..h * wd];
                for oy in 0..oh {
                    let iy =
                        (oy * c.strides[0] + ky * c.dilations[0]) as isize - c.pads[0] as isize;
                    for ox in 0..ow {
                        let ix =
                            (ox * c.strides[1] + kx * c.dilations[1]) as isize - c.pads[1] as isize;
                        row[oy * ow + ox] =
                            if iy < 0 || iy >= h as isize || ix < 0 || ix >= wd as isize {
                                0.0
                            } else {
                                plane[iy as usize * wd + ix as usize]
                            };
                    }
                }
            });
            let yg = &mut y[(b * m + gi * mg) * np..][..mg * np];
            dgemm(mg, k, np, &w[gi * mg * k..][..mg * k], &col, yg);
        }
    }
    y
}

/// Sums of a matrix product `x (rows×k) · w` where `w` is `k×n` (the weights packed once
/// in that layout); returns `rows×n`.
pub fn matmul(x: &[f64], rows: usize, k: usize, w: &[f64], n: usize) -> Vec<f64> {
    let mut y = vec![0f64; rows * n];
    dgemm(rows, k, n, x, w, &mut y);
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integer_convolution_sums_are_exact() {
        // A 3×3 kernel of 127s over a 4×4 plane of 255s with one pixel of padding: the
        // corner output sums 4 taps, the edge 6, the centre 9.
        let c = Conv {
            kernel: [3, 3],
            strides: [1, 1],
            pads: [1, 1, 1, 1],
            dilations: [1, 1],
            group: 1,
        };
        let x = vec![255.0; 16];
        let w = vec![127.0; 9];
        let y = conv(&c, &x, &[1, 1, 4, 4], &w, &[1, 1, 3, 3], (4, 4));
        assert_eq!(y[0], 4.0 * 127.0 * 255.0);
        assert_eq!(y[1], 6.0 * 127.0 * 255.0);
        assert_eq!(y[5], 9.0 * 127.0 * 255.0);
        // Depthwise with two channels of different weights.
        let dw = Conv { group: 2, ..c };
        let x2: Vec<f64> = (0..32).map(|i| i as f64 - 16.0).collect();
        let w2: Vec<f64> = (0..18).map(|i| if i < 9 { 1.0 } else { -2.0 }).collect();
        let y2 = conv(&dw, &x2, &[1, 2, 4, 4], &w2, &[2, 1, 3, 3], (4, 4));
        // Channel 0, output (1,1): sum of x[0..3, 0..3] = rows 0-2, cols 0-2.
        let s: f64 = [0, 1, 2, 4, 5, 6, 8, 9, 10].iter().map(|&i| x2[i]).sum();
        assert_eq!(y2[5], s);
        let s1: f64 = [0, 1, 2, 4, 5, 6, 8, 9, 10]
            .iter()
            .map(|&i| x2[16 + i])
            .sum();
        assert_eq!(y2[16 + 5], -2.0 * s1);
        // x · w with w = [[1, 2], [0, 2], [-1, 2]] (k = 3 rows of n = 2)
        let fc = matmul(&[1.0, 2.0, 3.0], 1, 3, &[1.0, 2.0, 0.0, 2.0, -1.0, 2.0], 2);
        assert_eq!(fc, vec![-2.0, 12.0]);
    }
}
