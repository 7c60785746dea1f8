//! Index arithmetic shared by everything that moves tensor elements: for each element of
//! an output shape, the flat index of the input element it reads.

use crate::types::{broadcast_strides, numel};

/// For each element of `to` (row-major), the index of the element of a tensor of shape
/// `from` that broadcasting reads.
pub fn broadcast_index(from: &[usize], to: &[usize]) -> Vec<usize> {
    let st = broadcast_strides(from, to);
    strided_index(to, &st, 0)
}

/// For each element of `shape` (row-major), `offset + Σ coord[i] * st[i]`.
pub fn strided_index(shape: &[usize], st: &[usize], offset: usize) -> Vec<usize> {
    let n = numel(shape);
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return out;
    }
    let r = shape.len();
    if r == 0 {
        out.push(offset);
        return out;
    }
    let inner = shape[r - 1];
    let sin = st[r - 1];
    let mut coord = vec![0usize; r];
    let mut base = offset;
    loop {
        for i in 0..inner {
            out.push(base + i * sin);
        }
        // Advance the outer odometer.
        let mut ax = r - 1;
        loop {
            if ax == 0 {
                return out;
            }
            ax -= 1;
            coord[ax] += 1;
            base += st[ax];
            if coord[ax] < shape[ax] {
                break;
            }
            base -= st[ax] * shape[ax];
            coord[ax] = 0;
        }
    }
}

/// For every element of `shape`, `Σ coords[axis][c_axis] * st[axis]`.
pub fn multi_index(shape: &[usize], coords: &[Vec<usize>], st: &[usize]) -> Vec<usize> {
    let n = numel(shape);
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return out;
    }
    let Some(last) = shape.len().checked_sub(1) else {
        out.push(0);
        return out;
    };
    // The innermost axis' offsets once; each outer position adds its base to them.
    let inner: Vec<usize> = coords[last][..shape[last]]
        .iter()
        .map(|&c| c * st[last])
        .collect();
    let mut c = vec![0usize; last];
    for _ in 0..n / shape[last] {
        let base: usize = (0..last).map(|a| coords[a][c[a]] * st[a]).sum();
        out.extend(inner.iter().map(|&i| base + i));
        for a in (0..last).rev() {
            c[a] += 1;
            if c[a] < shape[a] {
                break;
            }
            c[a] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, one element at a time (row-major odometer over every axis).
    fn naive(shape: &[usize], coords: &[Vec<usize>], st: &[usize]) -> Vec<usize> {
        let n = numel(shape);
        let mut c = vec![0usize; shape.len()];
        let mut out = Vec::new();
        for _ in 0..n {
            out.push((0..shape.len()).map(|a| coords[a][c[a]] * st[a]).sum());
            for a in (0..shape.len()).rev() {
                c[a] += 1;
                if c[a] < shape[a] {
                    break;
                }
                c[a] = 0;
            }
        }
        out
    }

    #[test]
    fn multi_index_is_the_definition() {
        let cases: [(&[usize], &[usize]); 5] = [
            (&[], &[]),
            (&[4], &[1]),
            (&[2, 3, 5], &[30, 7, 1]),
            (&[1, 2, 4, 3], &[100, 40, 9, 2]),
            (&[3, 0, 2], &[6, 2, 1]),
        ];
        for (shape, st) in cases {
            // Each axis reads a scrambled, repeating set of coordinates.
            let coords: Vec<Vec<usize>> = shape
                .iter()
                .enumerate()
                .map(|(a, &len)| (0..len).map(|o| (o * 7 + a) % (len + 1)).collect())
                .collect();
            assert_eq!(
                multi_index(shape, &coords, st),
                naive(shape, &coords, st),
                "{shape:?}"
            );
        }
    }
}
