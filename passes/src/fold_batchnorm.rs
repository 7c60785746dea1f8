//! `fold-batchnorm`: folds an inference `BatchNorm` into the `Conv` (or `ConvTranspose`)
//! that feeds it, when that convolution has constant weights and no other reader:
//! `w' = w · k`, `b' = (b − mean) · k + beta` with `k = gamma / sqrt(var + eps)`.
//! A BatchNorm on the `[N, C]` output of a `MatMul` or `Gemm` (alpha = beta = 1, no
//! transA) with constant weights folds the same way, column by column, into a `Gemm`
//! with a bias and `[N, K]` (transB) weights (FINN's CNV has BatchNorm after its fully
//! connected layers).
//! A BatchNorm with no such producer stays. Numerics: the folded form rounds
//! differently in the last bits of FP32 (well within 1e-5 relative).

use crate::{Pass, PassError};
use trellis_ir::{Graph, Op, Tensor};

/// Folds BatchNorm into convolutions.
pub struct FoldBatchNorm;

impl Pass for FoldBatchNorm {
    fn name(&self) -> &'static str {
        "fold-batchnorm"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            if !g.contains_node(n) {
                continue;
            }
            let bn = g.node(n).clone();
            let Op::BatchNorm { epsilon } = bn.op else {
                continue;
            };
            let x = bn.inputs[0];
            let Some(conv) = g.producer(x) else { continue };
            let cnode = g.node(conv).clone();
            let transposed = match cnode.op {
                Op::Conv(_) => false,
                Op::ConvTranspose(_) => true,
                Op::MatMul | Op::Gemm(_) => {
                    if g.use_count(x) == 1 && !g.outputs().contains(&x) {
                        changed |= fold_into_matmul(g, n, conv, epsilon)?;
                    }
                    continue;
                }
                _ => continue,
            };
            if g.use_count(x) != 1 || g.outputs().contains(&x) {
                continue;
            }
            let params: Option<Vec<Vec<f32>>> = bn.inputs[1..]
                .iter()
                .map(|&i| g.const_of(i).and_then(|t| t.as_f32().map(|v| v.to_vec())))
                .collect();
            let Some(params) = params else { continue };
            let Some(w) = g
                .const_of(cnode.inputs[1])
                .and_then(|t| t.as_f32().map(|_| t.clone()))
            else {
                continue;
            };
            let (gamma, beta, mean, var) = (&params[0], &params[1], &params[2], &params[3]);
            let m = gamma.len();
            let k: Vec<f32> = (0..m)
                .map(|c| gamma[c] / (var[c] + epsilon).sqrt())
                .collect();
            let bias: Vec<f32> = match cnode.inputs.get(2) {
                Some(&b) => match g.const_of(b).and_then(|t| t.as_f32().map(|v| v.to_vec())) {
                    Some(v) => v,
                    None => continue,
                },
                None => vec![0.0; m],
            };
            let wd = w.as_f32().expect("checked f32");
            let mut nw = wd.to_vec();
            if transposed {
                // [C, M/g, kh, kw]: output channel = g_index * (M/g) + row of axis 1.
                let (c_in, mg) = (w.shape[0], w.shape[1]);
                let inner = w.shape[2] * w.shape[3];
                let groups = m / mg;
                let cg = c_in / groups;
                for ci in 0..c_in {
                    for j in 0..mg {
                        let oc = (ci / cg) * mg + j;
                        for v in &mut nw[(ci * mg + j) * inner..][..inner] {
                            *v *= k[oc];
                        }
                    }
                }
            } else {
                let per = wd.len() / m;
                for (oc, chunk) in nw.chunks_mut(per).enumerate() {
                    chunk.iter_mut().for_each(|v| *v *= k[oc]);
                }
            }
            let nb: Vec<f32> = (0..m)
                .map(|c| (bias[c] - mean[c]) * k[c] + beta[c])
                .collect();
            let wname = g.fresh_name(&format!("{}.weight.bnfolded", cnode.name));
            let bname = g.fresh_name(&format!("{}.bias.bnfolded", cnode.name));
            let wv = g.add_const(wname, Tensor::from_f32(w.shape.clone(), nw));
            let bv = g.add_const(bname, Tensor::from_f32(vec![m], nb));
            g.set_inputs(conv, vec![cnode.inputs[0], wv, bv]);
            g.replace_uses(bn.outputs[0], x);
            g.remove_node(n).map_err(|e| edit_error(&bn.name, e))?;
            changed = true;
        }
        Ok(changed)
    }
}

/// A graph edit the pass made that the IR refused (a bug in the pass).
fn edit_error(node: &str, e: trellis_ir::IrError) -> PassError {
    PassError::Node {
        pass: "fold-batchnorm",
        node: node.to_string(),
        message: e.to_string(),
    }
}

/// Folds BatchNorm node `bn` into the MatMul / Gemm `mm` that feeds it (rank-2 output,
/// constant weights). Returns whether it did.
fn fold_into_matmul(
    g: &mut Graph,
    bn: trellis_ir::NodeId,
    mm: trellis_ir::NodeId,
    eps: f32,
) -> Result<bool, PassError> {
    let bnode = g.node(bn).clone();
    let mnode = g.node(mm).clone();
    let trans_b = match &mnode.op {
        Op::Gemm(gm) if gm.alpha == 1.0 && gm.beta == 1.0 && !gm.trans_a => gm.trans_b,
        Op::MatMul => false,
        _ => return Ok(false),
    };
    if g.value(mnode.inputs[0]).ty.rank() != 2 {
        return Ok(false);
    }
    let Some(w) = g.const_of(mnode.inputs[1]).cloned() else {
        return Ok(false);
    };
    let Some(wd) = w.as_f32() else {
        return Ok(false);
    };
    if w.shape.len() != 2 {
        return Ok(false);
    }
    let m = if trans_b { w.shape[0] } else { w.shape[1] };
    let params: Option<Vec<Vec<f32>>> = bnode.inputs[1..]
        .iter()
        .map(|&i| g.const_of(i).and_then(|t| t.as_f32().map(|v| v.to_vec())))
        .collect();
    let Some(params) = params else {
        return Ok(false);
    };
    if params.iter().any(|p| p.len() != m) {
        return Ok(false);
    }
    let bias: Vec<f32> = match mnode.inputs.get(2) {
        Some(&b) => match g.const_of(b) {
            Some(t) if t.numel() == m && t.as_f32().is_some() => t.as_f32().unwrap().to_vec(),
            _ => return Ok(false),
        },
        None => vec![0.0; m],
    };
    let (gamma, beta, mean, var) = (&params[0], &params[1], &params[2], &params[3]);
    let k: Vec<f32> = (0..m).map(|c| gamma[c] / (var[c] + eps).sqrt()).collect();
    // The folded weights as [N, K] (transB), the layout FULLY_CONNECTED stores.
    let kdim = if trans_b { w.shape[1] } else { w.shape[0] };
    let mut nw = vec![0f32; m * kdim];
    for o in 0..m {
        for i in 0..kdim {
            let v = if trans_b {
                wd[o * kdim + i]
            } else {
                wd[i * m + o]
            };
            nw[o * kdim + i] = v * k[o];
        }
    }
    let nb: Vec<f32> = (0..m)
        .map(|c| (bias[c] - mean[c]) * k[c] + beta[c])
        .collect();
    let wname = g.fresh_name(&format!("{}.weight.bnfolded", mnode.name));
    let bname = g.fresh_name(&format!("{}.bias.bnfolded", mnode.name));
    let wv = g.add_const(wname, Tensor::from_f32(vec![m, kdim], nw));
    let bv = g.add_const(bname, Tensor::from_f32(vec![m], nb));
    let gemm = Op::Gemm(trellis_ir::Gemm {
        alpha: 1.0,
        beta: 1.0,
        trans_a: false,
        trans_b: true,
    });
    let (_, out) = g
        .add_node(
            g.fresh_name(&mnode.name),
            gemm,
            vec![mnode.inputs[0], wv, bv],
            vec![g.fresh_name(&format!("{}.bnfolded", g.value(bnode.outputs[0]).name))],
        )
        .map_err(|e| edit_error(&bnode.name, e))?;
    g.replace_uses(bnode.outputs[0], out[0]);
    g.remove_node(bn).map_err(|e| edit_error(&bnode.name, e))?;
    g.remove_node(mm).map_err(|e| edit_error(&mnode.name, e))?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Conv, TensorType, verify};

    /// Conv (bias-free, grouped) → BatchNorm, checked against the unfolded graph and
    /// against the BatchNorm formula evaluated by hand for one element.
    #[test]
    fn folding_preserves_outputs() {
        let mut g = Graph::new("bn");
        let x = g.add_input("x", TensorType::f32(vec![1, 4, 5, 5]));
        let w: Vec<f32> = (0..6 * 2 * 9)
            .map(|i| ((i * 37 % 17) as f32 - 8.0) / 10.0)
            .collect();
        let w = g.add_const("w", Tensor::from_f32(vec![6, 2, 3, 3], w));
        let conv = Op::Conv(Conv {
            kernel: [3, 3],
            strides: [1, 1],
            pads: [1, 1, 1, 1],
            dilations: [1, 1],
            group: 2,
        });
        let (_, c) = g
            .add_node("conv", conv, vec![x, w], vec!["c".into()])
            .unwrap();
        let p = |v: [f32; 6]| Tensor::from_f32(vec![6], v.to_vec());
        let gamma = g.add_const("gamma", p([1.0, 0.5, 2.0, -1.0, 0.1, 3.0]));
        let beta = g.add_const("beta", p([0.0, 1.0, -1.0, 0.5, 0.2, -0.3]));
        let mean = g.add_const("mean", p([0.1, -0.2, 0.3, 0.0, 1.0, -1.0]));
        let var = g.add_const("var", p([1.0, 0.25, 4.0, 0.5, 2.0, 0.01]));
        let (_, y) = g
            .add_node(
                "bn",
                Op::BatchNorm { epsilon: 1e-5 },
                vec![c[0], gamma, beta, mean, var],
                vec!["y".into()],
            )
            .unwrap();
        g.add_output(y[0]);
        let input = Tensor::from_f32(
            vec![1, 4, 5, 5],
            (0..100).map(|i| (i as f32 * 0.37).sin()).collect(),
        );
        let before = trellis_interp::run(&g, std::slice::from_ref(&input)).unwrap();
        let conv_only = {
            let mut h = g.clone();
            h.replace_uses(y[0], c[0]);
            h.remove_dead_nodes();
            trellis_interp::run(&h, std::slice::from_ref(&input)).unwrap()
        };
        assert!(FoldBatchNorm.run(&mut g).unwrap());
        verify(&g).unwrap();
        assert!(!trellis_ir::print(&g).contains("BatchNorm"));
        let after = trellis_interp::run(&g, &[input]).unwrap();
        let (b, a) = (before[0].as_f32().unwrap(), after[0].as_f32().unwrap());
        for (u, v) in b.iter().zip(a) {
            assert!((u - v).abs() <= 1e-5 * (1.0 + u.abs()), "{u} vs {v}");
        }
        // Channel 5, element 7 by the formula: gamma (c - mean) / sqrt(var + eps) + beta.
        let cv = conv_only[0].as_f32().unwrap()[5 * 25 + 7];
        let want = 3.0 * (cv + 1.0) / (0.01f32 + 1e-5).sqrt() - 0.3;
        assert!(
            (a[5 * 25 + 7] - want).abs() < 1e-4,
            "{} vs {want}",
            a[5 * 25 + 7]
        );
        assert_eq!(
            g.value(g.outputs()[0]).name,
            "y",
            "the output keeps its name"
        );
    }

    /// MatMul → BatchNorm folds into a Gemm with a bias; the output equals the formula
    /// `gamma (x·W − mean) / sqrt(var + eps) + beta` evaluated here by hand.
    #[test]
    fn folding_into_matmul() {
        let mut g = Graph::new("bn_mm");
        let x = g.add_input("x", TensorType::f32(vec![1, 3]));
        let wv = [
            0.5f32, -1.0, 2.0, 0.25, 1.5, 0.0, -0.5, 1.0, -2.0, 3.0, 0.75, -0.25,
        ];
        let w = g.add_const("w", Tensor::from_f32(vec![3, 4], wv.to_vec()));
        let (_, mm) = g
            .add_node("mm", Op::MatMul, vec![x, w], vec!["mm".into()])
            .unwrap();
        let p = |v: [f32; 4]| Tensor::from_f32(vec![4], v.to_vec());
        let (gamma, beta) = ([1.0, 0.5, 2.0, -1.0], [0.0, 1.0, -1.0, 0.5]);
        let (mean, var) = ([0.1, -0.2, 0.3, 0.0], [1.0, 0.25, 4.0, 0.5]);
        let ins: Vec<_> = [gamma, beta, mean, var]
            .iter()
            .enumerate()
            .map(|(i, v)| g.add_const(format!("p{i}"), p(*v)))
            .collect();
        let (_, y) = g
            .add_node(
                "bn",
                Op::BatchNorm { epsilon: 1e-5 },
                vec![mm[0], ins[0], ins[1], ins[2], ins[3]],
                vec!["y".into()],
            )
            .unwrap();
        g.add_output(y[0]);
        assert!(FoldBatchNorm.run(&mut g).unwrap());
        verify(&g).unwrap();
        let text = trellis_ir::print(&g);
        assert!(
            !text.contains("BatchNorm") && text.contains("Gemm"),
            "{text}"
        );
        let xin = [1.0f32, -2.0, 0.5];
        let out = trellis_interp::run(&g, &[Tensor::from_f32(vec![1, 3], xin.to_vec())]).unwrap();
        let a = out[0].as_f32().unwrap();
        for c in 0..4 {
            let dot: f32 = (0..3).map(|k| xin[k] * wv[k * 4 + c]).sum();
            let want = gamma[c] * (dot - mean[c]) / (var[c] + 1e-5f32).sqrt() + beta[c];
            assert!((a[c] - want).abs() < 1e-5, "column {c}: {} vs {want}", a[c]);
        }
        assert_eq!(g.value(g.outputs()[0]).name, "y");
    }
}
