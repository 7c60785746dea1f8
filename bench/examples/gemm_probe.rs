//! Probe: raw gemm-crate throughput on a RetinaNet head-sized product (64×576 · 576×1600),
//! in both orientations.
use std::time::Instant;
fn main() {
    let (m, k, n): (usize, usize, usize) = std::env::args()
        .nth(1)
        .map(|s| {
            let v: Vec<usize> = s.split(",").map(|x| x.parse().unwrap()).collect();
            (v[0], v[1], v[2])
        })
        .unwrap_or((64, 576, 1600));
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0f32; m * n];
    for par in [gemm::Parallelism::None, gemm::Parallelism::Rayon(2)] {
        for transposed in [false, true] {
            let t = Instant::now();
            for _ in 0..20 {
                unsafe {
                    if transposed {
                        // C^T (n×m, col-major view of row-major C) = B^T A^T
                        gemm::gemm(
                            n,
                            m,
                            k,
                            c.as_mut_ptr(),
                            n as isize,
                            1,
                            false,
                            b.as_ptr(),
                            n as isize,
                            1,
                            a.as_ptr(),
                            k as isize,
                            1,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            par,
                        );
                    } else {
                        gemm::gemm(
                            m,
                            n,
                            k,
                            c.as_mut_ptr(),
                            1,
                            n as isize,
                            false,
                            a.as_ptr(),
                            1,
                            k as isize,
                            b.as_ptr(),
                            1,
                            n as isize,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            par,
                        );
                    }
                }
            }
            let ms = t.elapsed().as_secs_f64() * 1e3 / 20.0;
            println!(
                "{par:?} transposed={transposed}: {ms:.3} ms, {:.1} GMAC/s",
                (m * k * n) as f64 / ms / 1e6
            );
        }
    }
    // matrixmultiply-free baseline: a naive blocked loop for scale.
}
