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
    let r = shape.len();
    let mut c = vec![0usize; r];
    for _ in 0..n {
        out.push((0..r).map(|a| coords[a][c[a]] * st[a]).sum());
        for a in (0..r).rev() {
            c[a] += 1;
            if c[a] < shape[a] {
                break;
            }
            c[a] = 0;
        }
    }
    out
}
