//! `lower-conv-to-matmul`: a convolution of integers becomes FINN's form — the input
//! transposed to NHWC, unfolded by `Im2Col` into one row per output pixel (kernel row,
//! kernel column, channel), a `MatMul` by the weights reordered to `[kh·kw·C, M]`, and the
//! result transposed back to NCHW (qonnx's `LowerConvsToMatMul`). The transposes between
//! layers cancel later (`absorb-transposes`). Only convolutions whose output
//! `integer_range` knows (streamlined ones: no bias, integer weights, integer input),
//! without groups or depthwise (one group per channel, one output per group), and on a
//! batch of one (a FINN accelerator streams one image at a time; qonnx's `Im2Col` assumes
//! it) are lowered, so the sum stays exact whatever its order. A depthwise convolution's
//! `Im2Col` is marked `depthwise` and its weights become the block-diagonal `[kh·kw·C, C]`
//! matrix (zero where the input channel is not the output's), as qonnx lowers it and FINN's
//! vector-vector unit reads it. A pointwise convolution (1×1, stride 1, unpadded) needs no
//! `Im2Col`: its `MatMul` reads the NHWC input directly, as qonnx lowers it. A max pool
//! becomes `MaxPoolNHWC` between the same transposes, and the sum over the plane that
//! `avgpool-to-sum` makes of a global average pool FINN's `GlobalAccPool` (the NHWC sum
//! per channel, `[1, 1, 1, C]`). Numerics: exact.

use super::{append, constant, edit_error, integer_range};
use crate::{Pass, PassError};
use trellis_ir::{Graph, Im2Col, NodeId, Op, Tensor};

const PASS: &str = "lower-conv-to-matmul";

/// Lowers integer convolutions and max pools to NHWC.
pub struct LowerConvToMatmul;

impl Pass for LowerConvToMatmul {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            changed |= match g.node(n).op {
                Op::Conv(_) => lower_conv(g, n)?,
                Op::MaxPool(_) => lower_pool(g, n)?,
                Op::Reduce { .. } => lower_global_sum(g, n)?,
                _ => false,
            };
        }
        Ok(changed)
    }
}

const TO_NHWC: [usize; 4] = [0, 2, 3, 1];
const TO_NCHW: [usize; 4] = [0, 3, 1, 2];

fn transpose(
    g: &mut Graph,
    name: &str,
    x: trellis_ir::ValueId,
    perm: [usize; 4],
) -> Result<trellis_ir::ValueId, PassError> {
    let quant = g.value(x).quant.clone();
    let t = append(
        g,
        PASS,
        name,
        Op::Transpose {
            perm: perm.to_vec(),
        },
        vec![x],
    )?;
    g.value_mut(t).quant = quant;
    Ok(t)
}

fn lower_conv(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::Conv(c) = &node.op else {
        return Ok(false);
    };
    let batch = g.value(node.inputs[0]).ty.shape[0];
    if batch != 1 || node.inputs.len() != 2 || integer_range(g, node.outputs[0]).is_none() {
        return Ok(false);
    }
    let Some(w) = g.const_of(node.inputs[1]).cloned() else {
        return Ok(false);
    };
    let wq = g.value(node.inputs[1]).quant.clone();
    let (m, per_group, kh, kw) = (w.shape[0], w.shape[1], w.shape[2], w.shape[3]);
    let depthwise = c.group > 1 && per_group == 1 && m == c.group;
    if c.group != 1 && !depthwise {
        return Ok(false);
    }
    // the input channels the matrix reads, and the input channel of output o's k-th weight
    let ch = per_group * c.group;
    let input_channel = |o: usize, k: usize| if depthwise { o } else { k };
    let wv = w.as_f32().unwrap_or_default();
    let mut w2 = vec![0f32; kh * kw * ch * m];
    for o in 0..m {
        for k in 0..per_group {
            let ci = input_channel(o, k);
            for y in 0..kh {
                for x in 0..kw {
                    w2[((y * kw + x) * ch + ci) * m + o] =
                        wv[((o * per_group + k) * kh + y) * kw + x];
                }
            }
        }
    }
    let base = g.value(node.outputs[0]).name.clone();
    let x = transpose(g, &format!("{base}.input_nhwc"), node.inputs[0], TO_NHWC)?;
    // a pointwise convolution's rows are the NHWC pixels themselves
    let pointwise =
        !depthwise && c.kernel == [1, 1] && c.strides == [1, 1] && c.pads.iter().all(|&p| p == 0);
    let cols = if pointwise {
        x
    } else {
        let im2col = Op::Im2Col(Im2Col {
            kernel: c.kernel,
            strides: c.strides,
            pads: c.pads,
            dilations: c.dilations,
            pad_value: 0,
            depthwise,
        });
        let cols = append(g, PASS, &format!("{base}.im2col"), im2col, vec![x])?;
        g.value_mut(cols).quant = g.value(node.inputs[0]).quant.clone();
        cols
    };
    let wname = format!("{}.matmul", g.value(node.inputs[1]).name);
    let wc = constant(g, &wname, Tensor::from_f32(vec![kh * kw * ch, m], w2));
    g.value_mut(wc).quant = wq;
    let mm = append(g, PASS, &format!("{base}.nhwc"), Op::MatMul, vec![cols, wc])?;
    let y = transpose(g, &format!("{base}.nchw"), mm, TO_NCHW)?;
    g.replace_uses(node.outputs[0], y);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}

/// A sum of integers over the H and W axes of a 4-D map, kept as `[N, C, 1, 1]`.
fn lower_global_sum(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::Reduce {
        op: trellis_ir::ReduceOp::Sum,
        axes,
        keep_dims: true,
    } = &node.op
    else {
        return Ok(false);
    };
    if axes != &[2, 3]
        || g.value(node.inputs[0]).ty.shape.len() != 4
        || g.value(node.inputs[0]).ty.shape[0] != 1
        || integer_range(g, node.outputs[0]).is_none()
    {
        return Ok(false);
    }
    let base = g.value(node.outputs[0]).name.clone();
    let x = transpose(g, &format!("{base}.input_nhwc"), node.inputs[0], TO_NHWC)?;
    let sum = append(g, PASS, &format!("{base}.nhwc"), Op::GlobalAccPool, vec![x])?;
    let y = transpose(g, &format!("{base}.nchw"), sum, TO_NCHW)?;
    g.replace_uses(node.outputs[0], y);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}

fn lower_pool(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::MaxPool(p) = &node.op else {
        return Ok(false);
    };
    if g.value(node.inputs[0]).ty.shape[0] != 1
        || p.dilations != [1, 1]
        || integer_range(g, node.inputs[0]).is_none()
    {
        return Ok(false);
    }
    let base = g.value(node.outputs[0]).name.clone();
    let x = transpose(g, &format!("{base}.input_nhwc"), node.inputs[0], TO_NHWC)?;
    let pooled = append(
        g,
        PASS,
        &format!("{base}.nhwc"),
        Op::MaxPoolNhwc(p.clone()),
        vec![x],
    )?;
    g.value_mut(pooled).quant = g.value(node.inputs[0]).quant.clone();
    let y = transpose(g, &format!("{base}.nchw"), pooled, TO_NCHW)?;
    g.replace_uses(node.outputs[0], y);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}
