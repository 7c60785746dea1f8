//! Matrix products: `Gemm` and NumPy-style `MatMul`, both over `matrixmultiply`'s SGEMM.

use crate::movement::broadcast_to;
use crate::{KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{Gemm, Tensor, TensorType};

/// `alpha * op(A) @ op(B) + beta * C`.
pub fn gemm(g: &Gemm, x: &[&Tensor], out: &TensorType) -> KernelResult {
    let a = f32s(x[0])?;
    let b = f32s(x[1])?;
    let (m, n) = (out.shape[0], out.shape[1]);
    let k = if g.trans_a {
        x[0].shape[0]
    } else {
        x[0].shape[1]
    };
    let (rsa, csa) = if g.trans_a {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (rsb, csb) = if g.trans_b {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    let mut y = match x.get(2) {
        Some(c) if g.beta != 0.0 => {
            let mut cb = f32s(&broadcast_to(c, &out.shape))?.to_vec();
            cb.iter_mut().for_each(|v| *v *= g.beta);
            cb
        }
        _ => vec![0.0; m * n],
    };
    let mut prod = vec![0f32; m * n];
    // SAFETY: a is m×k (or k×m), b is k×n (or n×k), prod is m×n, strides as computed.
    unsafe {
        crate::sgemm(
            (m, k, n),
            (a.as_ptr(), rsa, csa),
            (b.as_ptr(), rsb, csb),
            (prod.as_mut_ptr(), n as isize, 1),
            false,
            true,
        );
    }
    for (o, p) in y.iter_mut().zip(prod) {
        *o += g.alpha * p;
    }
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

/// NumPy `matmul`: batch dimensions broadcast; 1-D operands are promoted and squeezed.
pub fn matmul(a: &Tensor, b: &Tensor, out: &TensorType) -> KernelResult {
    let ashape: Vec<usize> = if a.shape.len() == 1 {
        vec![1, a.shape[0]]
    } else {
        a.shape.clone()
    };
    let bshape: Vec<usize> = if b.shape.len() == 1 {
        vec![b.shape[0], 1]
    } else {
        b.shape.clone()
    };
    let (m, k) = (ashape[ashape.len() - 2], ashape[ashape.len() - 1]);
    let n = bshape[bshape.len() - 1];
    let batch =
        trellis_ir::broadcast_shapes(&ashape[..ashape.len() - 2], &bshape[..bshape.len() - 2])
            .ok_or("batch dimensions do not broadcast")?;
    let mut full_a = batch.clone();
    full_a.extend([m, k]);
    let mut full_b = batch.clone();
    full_b.extend([k, n]);
    let a2 = broadcast_to(&a.reshaped(ashape).ok_or("reshape")?, &full_a);
    let b2 = broadcast_to(&b.reshaped(bshape).ok_or("reshape")?, &full_b);
    let (ad, bd) = (f32s(&a2)?, f32s(&b2)?);
    let nb: usize = batch.iter().product();
    let mut y = vec![0f32; nb * m * n];
    let single = nb == 1;
    y.par_chunks_mut((m * n).max(1))
        .enumerate()
        .for_each(|(i, yc)| {
            // SAFETY: each batch's operands are contiguous m×k and k×n blocks; yc is m×n.
            unsafe {
                crate::sgemm(
                    (m, k, n),
                    (ad[i * m * k..].as_ptr(), k as isize, 1),
                    (bd[i * k * n..].as_ptr(), n as isize, 1),
                    (yc.as_mut_ptr(), n as isize, 1),
                    false,
                    single,
                );
            }
        });
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}
