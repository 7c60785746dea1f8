//! The HLS C++ project of a dataflow accelerator (`hls/` in the bundle).
//!
//! `finn_kernels.h` is Trellis' own header-only library of streaming kernels (matrix and
//! depthwise units with fused thresholds, thresholds, sliding window, padding, max pool,
//! label select, width converter) with Vitis HLS interface, dataflow and pipeline
//! directives. The generator writes, for one folded network: `params.h` (weights packed as
//! FINN packs them: row `h` of a matrix to PE `h % PE` at position `h / PE`, SIMD lanes from
//! the least significant bits; thresholds the same way), `top.cpp` (the dataflow function:
//! one kernel call per layer, width converters where neighbouring foldings differ, FIFOs
//! between them), `testbench.cpp` (reads the `.npy` input `trellis run` takes, applies the
//! host's transpose, streams each frame through `top`, applies the host's float tail and
//! writes the `.npy` `trellis run` writes), `build_hls.tcl` (C simulation, synthesis and IP
//! export for the board's part and clock) and `csim.sh IN.npy OUT.npy` (g++ against the
//! `ap_int.h` folder `AP_INCLUDE` names, with the project's own `hls_stream.h` model).
//!
//! Stream element types are exact: a threshold's output type, and for a product written
//! without thresholds the smallest type holding the interpreter's integer range of it (so
//! the simulation computes the interpreter's integers; FINN's own, possibly narrower,
//! accumulator types stay in the estimates). Accumulators are wide enough for every
//! partial sum.

use super::dataflow::{Dataflow, Kind, Layer, Thresholds};
use super::types::FinnType;
use std::fmt::Write;
use trellis_ir::{BinaryOp, DType, Graph, Op};

/// The kernel library.
pub const KERNELS: &str = include_str!("hls/finn_kernels.h");
/// The C-simulation model of `hls::stream`.
pub const HLS_STREAM: &str = include_str!("hls/hls_stream.h");
/// The testbench's `.npy` reader and writer.
pub const NPY: &str = include_str!("hls/npy.h");

/// A stream element: bits and signedness (`float` for the network's float input).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Elem {
    bits: u32,
    signed: bool,
    float: bool,
}

impl Elem {
    fn of(dt: FinnType) -> Elem {
        Elem {
            bits: dt.bits(),
            signed: dt.signed() && !matches!(dt, FinnType::Float32),
            float: matches!(dt, FinnType::Float32),
        }
    }

    fn covering(lo: i64, hi: i64) -> Elem {
        if lo >= 0 {
            Elem {
                bits: (64 - (hi.max(1) as u64).leading_zeros()).max(1),
                signed: false,
                float: false,
            }
        } else {
            Elem {
                bits: signed_bits(lo, hi),
                signed: true,
                float: false,
            }
        }
    }

    fn s(self) -> &'static str {
        if self.signed { "true" } else { "false" }
    }
}

/// The fewest bits of a two's complement integer holding `lo..=hi`.
fn signed_bits(lo: i64, hi: i64) -> u32 {
    let m = (-(lo.min(0) + 1)).max(hi.max(0)) as u64;
    64 - m.leading_zeros() + 1
}

/// A host step after the accelerator (elementwise with a constant, in float32).
struct TailOp {
    op: &'static str,
    constant: Vec<f32>,
}

/// Why no HLS project is written.
#[derive(Debug, thiserror::Error)]
#[error("no HLS project: {0}")]
pub struct HlsError(String);

/// Lanes of a layer's input and output words.
fn lanes(l: &Layer) -> (usize, usize) {
    match &l.kind {
        Kind::Mvau { .. } => (l.simd, l.pe),
        Kind::Vvau { .. }
        | Kind::Thresholding { .. }
        | Kind::Pool { .. }
        | Kind::GlobalAccPool { .. } => (l.pe, l.pe),
        Kind::Swg { .. } | Kind::FmPadding { .. } => (l.simd, l.simd),
        Kind::LabelSelect { .. } => (l.pe, 1),
        Kind::DuplicateStreams { .. } | Kind::ElementwiseAdd { .. } => (l.pe, l.pe),
    }
}

/// Elements of one frame a layer writes.
fn out_elems(l: &Layer) -> usize {
    l.out_shape().iter().product()
}

/// The 64-bit limbs (least significant first) of `values` packed as lanes of `bits` bits,
/// lane 0 lowest, for a word of `width` bits.
fn limbs(values: impl Iterator<Item = i64>, bits: u32, width: usize) -> Vec<u64> {
    let mut limbs = vec![0u64; width.div_ceil(64).max(1)];
    let mut pos = 0usize;
    for v in values {
        let masked = (v as u64)
            & if bits == 64 {
                u64::MAX
            } else {
                (1u64 << bits) - 1
            };
        for b in 0..bits as usize {
            if masked >> b & 1 == 1 {
                let p = pos + b;
                limbs[p / 64] |= 1 << (p % 64);
            }
        }
        pos += bits as usize;
    }
    limbs
}

/// A word's limbs as a C initialiser: `{0x…ull, …}`.
fn limbs_init(l: &[u64]) -> String {
    let parts: Vec<String> = l.iter().map(|x| format!("0x{x:x}ull")).collect();
    format!("{{{}}}", parts.join(", "))
}

fn ident(name: &str) -> String {
    name.replace(|c: char| !c.is_ascii_alphanumeric(), "_")
}

fn threshold_array(out: &mut String, name: &str, t: &Thresholds, pe: usize) {
    let nf = t.channels / pe;
    if t.float.is_empty() {
        let _ = writeln!(
            out,
            "static const int64_t {name}_thresholds[{pe}][{nf}][{}] = {{",
            t.steps.max(1)
        );
    } else {
        let _ = writeln!(
            out,
            "static const uint32_t {name}_thresholds[{pe}][{nf}][{}] = {{",
            t.steps.max(1)
        );
    }
    for p in 0..pe {
        out.push_str("  {");
        for f in 0..nf {
            let ch = f * pe + p;
            let row: Vec<String> = (0..t.steps)
                .map(|k| {
                    if t.float.is_empty() {
                        format!("{}LL", t.int[ch * t.steps + k])
                    } else {
                        format!("0x{:08x}u", t.float[ch * t.steps + k].to_bits())
                    }
                })
                .collect();
            let _ = write!(out, "{{{}}}", row.join(", "));
            if f + 1 < nf {
                out.push_str(", ");
            }
        }
        out.push_str(if p + 1 < pe { "},\n" } else { "}\n" });
    }
    out.push_str("};\n");
}

/// Accumulator and threshold widths of a matrix or depthwise unit whose partial sums stay
/// within `±bound`.
fn unit_widths(bound: i64) -> (u32, u32) {
    let acc = signed_bits(-bound, bound) + 1;
    (acc, acc + 1)
}

/// A unit's threshold array (an empty one of a step for a unit without thresholds);
/// returns the thresholds per channel and the output below all of them.
fn unit_thresholds(
    params: &mut String,
    id: &str,
    thresholds: Option<&Thresholds>,
    pe: usize,
    folds: usize,
) -> (usize, i64) {
    match thresholds {
        Some(t) => {
            threshold_array(params, id, t, pe);
            (t.steps, t.act_val)
        }
        None => {
            let _ = writeln!(
                params,
                "static const int64_t {id}_thresholds[{pe}][{folds}][1] = {{}};"
            );
            (0, 0)
        }
    }
}

/// The host's float tail after the accelerator as constant elementwise steps.
fn tail_ops(g: &Graph, names: &[String]) -> Result<Vec<TailOp>, HlsError> {
    let mut ops = Vec::new();
    for name in names {
        let Some(n) = g
            .topo_order()
            .unwrap_or_default()
            .into_iter()
            .find(|&n| &g.node(n).name == name)
        else {
            continue;
        };
        let node = g.node(n);
        let op = match node.op {
            Op::Binary(BinaryOp::Mul) => "*",
            Op::Binary(BinaryOp::Add) => "+",
            Op::Binary(BinaryOp::Sub) => "-",
            Op::Binary(BinaryOp::Div) => "/",
            _ => {
                return Err(HlsError(format!(
                    "the host step {name} ({}) after the accelerator is not an elementwise operation with a constant",
                    node.op.kind()
                )));
            }
        };
        let constant = g
            .const_of(node.inputs[1])
            .and_then(|t| t.as_f32().map(<[f32]>::to_vec))
            .ok_or_else(|| {
                HlsError(format!(
                    "the host step {name} does not take a float constant as its second input"
                ))
            })?;
        ops.push(TailOp { op, constant });
    }
    Ok(ops)
}

/// The project's files (paths under `hls/`), or why there is none.
pub fn project(
    df: &Dataflow,
    g: &Graph,
    part: &str,
    clock_ns: f64,
) -> Result<Vec<(String, Vec<u8>)>, HlsError> {
    let tail = tail_ops(g, &df.host_tail)?;
    let layers = &df.layers;
    // stream element types, each what its producer writes (exact types for products
    // without thresholds)
    let mut elems: Vec<(Elem, Elem)> = Vec::new();
    for l in layers {
        let input = match l.inputs.first() {
            Some(&(p, _)) => elems[p].1,
            None => Elem::of(l.input_dt),
        };
        let output = match &l.kind {
            Kind::Mvau {
                thresholds: None,
                exact,
                ..
            }
            | Kind::Vvau {
                thresholds: None,
                exact,
                ..
            }
            | Kind::ElementwiseAdd { exact, .. } => Elem::covering(exact.0, exact.1),
            Kind::Swg { .. }
            | Kind::FmPadding { .. }
            | Kind::Pool { .. }
            | Kind::DuplicateStreams { .. } => input,
            _ => Elem::of(l.output_dt),
        };
        elems.push((input, output));
    }
    // each layer's output stream (an array of them for a fork; the last layer writes the
    // top's out0)
    let out_names: Vec<String> = layers
        .iter()
        .enumerate()
        .map(|(i, l)| {
            if i + 1 == layers.len() {
                "out0".to_string()
            } else {
                format!("{}_out", ident(&l.name))
            }
        })
        .collect();
    let mut params = String::from(
        "// Weights and thresholds of each layer, packed as FINN packs them (generated by Trellis).\n#ifndef TRELLIS_PARAMS_H\n#define TRELLIS_PARAMS_H\n#include \"finn_kernels.h\"\n\n",
    );
    let mut body = String::new();
    let mut decls = String::new();
    let width = |l: &Layer, e: (Elem, Elem)| {
        let (li, lo) = lanes(l);
        (li * e.0.bits as usize, lo * e.1.bits as usize)
    };
    for (i, l) in layers.iter().enumerate() {
        let (ie, oe) = elems[i];
        let (in_w, out_w) = width(l, elems[i]);
        let id = ident(&l.name);
        // each input: the producer's stream, through a width converter where the
        // producer's words differ from this layer's
        let mut ins: Vec<String> = Vec::new();
        for (slot, &(p, port)) in l.inputs.iter().enumerate() {
            let producer = &layers[p];
            let (_, prev_out) = width(producer, elems[p]);
            let stream = match producer.output_ports() {
                1 => out_names[p].clone(),
                _ => format!("{}[{port}]", out_names[p]),
            };
            let want = match (&l.kind, slot) {
                (Kind::ElementwiseAdd { .. }, 1) => l.pe * elems[p].1.bits as usize,
                _ => in_w,
            };
            if prev_out == want {
                ins.push(stream);
                continue;
            }
            let words = out_elems(producer) / lanes(producer).1;
            let s = if slot == 0 {
                format!("{id}_in")
            } else {
                format!("{id}_in{slot}")
            };
            let _ = writeln!(decls, "  hls::stream<ap_uint<{want}> > {s}(\"{s}\");");
            let _ = writeln!(decls, "#pragma HLS STREAM variable = {s} depth = 2");
            let _ = writeln!(
                body,
                "  trellis::dwc<{prev_out}, {want}>({stream}, {s}, {words});"
            );
            ins.push(s);
        }
        let prev_stream = ins.first().cloned().unwrap_or_else(|| "in0".to_string());
        let out_s = out_names[i].clone();
        if i + 1 < layers.len() {
            match l.output_ports() {
                1 => {
                    let _ = writeln!(
                        decls,
                        "  hls::stream<ap_uint<{out_w}> > {out_s}(\"{out_s}\");"
                    );
                    let _ = writeln!(decls, "#pragma HLS STREAM variable = {out_s} depth = 2");
                }
                n => {
                    // a fork's copies wait for the longer branch: each holds a whole
                    // frame, so the shorter branch never stalls the fork
                    let words = out_elems(l) / lanes(l).1;
                    let _ = writeln!(decls, "  hls::stream<ap_uint<{out_w}> > {out_s}[{n}];");
                    let _ = writeln!(
                        decls,
                        "#pragma HLS STREAM variable = {out_s} depth = {words}"
                    );
                }
            }
        }
        let _ = writeln!(params, "// {} ({}): {}", l.name, l.op_type(), l.source);
        match &l.kind {
            Kind::Mvau {
                mw,
                mh,
                num_input_vectors,
                weights,
                weight_dt,
                thresholds,
                bound,
                binary_xnor,
                ..
            } => {
                let (p, q) = (l.pe, l.simd);
                let w = weight_dt.bits().max(1);
                let we = Elem::of(*weight_dt);
                let wmem = (mh / p) * (mw / q);
                let word = q * w as usize;
                let _ = writeln!(
                    params,
                    "static const uint64_t {id}_weights[{p}][{wmem}][{}] = {{",
                    word.div_ceil(64)
                );
                for pe in 0..p {
                    params.push_str("  {");
                    let mut words = Vec::with_capacity(wmem);
                    for nf in 0..mh / p {
                        for sf in 0..mw / q {
                            let row = nf * p + pe;
                            let vals = (0..q).map(|s| weights[(sf * q + s) * mh + row]);
                            words.push(limbs_init(&limbs(vals, w, word)));
                        }
                    }
                    params.push_str(&words.join(", "));
                    params.push_str(if pe + 1 < p { "},\n" } else { "}\n" });
                }
                params.push_str("};\n");
                let (acc, tb) = unit_widths(*bound);
                let (nt, act) = unit_thresholds(&mut params, &id, thresholds.as_ref(), p, mh / p);
                let vectors: usize = num_input_vectors.iter().product();
                let _ = writeln!(
                    body,
                    "  trellis::mvau<{mw}, {mh}, {q}, {p}, {}, {}, {w}, {}, {}, {acc}, {}, {nt}, {tb}>({prev_stream}, {out_s}, {id}_weights, {id}_thresholds, {act}, {vectors});",
                    ie.bits,
                    ie.s(),
                    we.s(),
                    oe.bits,
                    if *binary_xnor { "true" } else { "false" },
                );
            }
            Kind::Vvau {
                channels,
                kernel,
                dim,
                weights,
                weight_dt,
                thresholds,
                bound,
                ..
            } => {
                let p = l.pe;
                let k = kernel[0] * kernel[1];
                let w = weight_dt.bits().max(1);
                let we = Elem::of(*weight_dt);
                let cf = channels / p;
                let _ = writeln!(
                    params,
                    "static const uint64_t {id}_weights[{p}][{}] = {{",
                    cf * k
                );
                for pe in 0..p {
                    params.push_str("  {");
                    let mut words = Vec::new();
                    for f in 0..cf {
                        for kk in 0..k {
                            let ch = f * p + pe;
                            let l = limbs(std::iter::once(weights[ch * k + kk]), w, w as usize);
                            words.push(format!("0x{:x}ull", l[0]));
                        }
                    }
                    params.push_str(&words.join(", "));
                    params.push_str(if pe + 1 < p { "},\n" } else { "}\n" });
                }
                params.push_str("};\n");
                let (acc, tb) = unit_widths(*bound);
                let (nt, act) = unit_thresholds(&mut params, &id, thresholds.as_ref(), p, cf);
                let _ = writeln!(
                    body,
                    "  trellis::vvau<{channels}, {k}, {p}, {}, {}, {w}, {}, {}, {acc}, {nt}, {tb}>({prev_stream}, {out_s}, {id}_weights, {id}_thresholds, {act}, {});",
                    ie.bits,
                    ie.s(),
                    we.s(),
                    oe.bits,
                    dim[0] * dim[1]
                );
            }
            Kind::Thresholding {
                num_input_vectors,
                thresholds,
            } => {
                let p = l.pe;
                let tb = ie.bits + 2;
                threshold_array(&mut params, &id, thresholds, p);
                let vectors: usize = num_input_vectors.iter().product();
                if ie.float {
                    let _ = writeln!(
                        body,
                        "  trellis::thresholding_float<{}, {p}, {}, {}>({prev_stream}, {out_s}, {id}_thresholds, {}, {vectors});",
                        thresholds.channels, oe.bits, thresholds.steps, thresholds.act_val
                    );
                } else {
                    let _ = writeln!(
                        body,
                        "  trellis::thresholding<{}, {p}, {}, {}, {}, {}, {tb}>({prev_stream}, {out_s}, {id}_thresholds, {}, {vectors});",
                        thresholds.channels,
                        ie.bits,
                        ie.s(),
                        oe.bits,
                        thresholds.steps,
                        thresholds.act_val
                    );
                }
            }
            Kind::Swg {
                ifm_ch,
                ifm_dim,
                ofm_dim,
                kernel,
                stride,
                dilation,
                depthwise,
                ..
            } => {
                let _ = writeln!(
                    body,
                    "  trellis::swg<{}, {}, {ifm_ch}, {}, {}, {}, {}, {}, {}, {}, {}, {}, {}, {}>({prev_stream}, {out_s});",
                    ifm_dim[0],
                    ifm_dim[1],
                    l.simd,
                    ie.bits,
                    ofm_dim[0],
                    ofm_dim[1],
                    kernel[0],
                    kernel[1],
                    stride[0],
                    stride[1],
                    dilation[0],
                    dilation[1],
                    if *depthwise { "true" } else { "false" }
                );
            }
            Kind::FmPadding {
                img_dim,
                padding,
                channels,
            } => {
                let _ = writeln!(
                    body,
                    "  trellis::fmpadding<{}, {}, {channels}, {}, {}, {}, {}, {}, {}>({prev_stream}, {out_s});",
                    img_dim[0],
                    img_dim[1],
                    l.simd,
                    ie.bits,
                    padding[0],
                    padding[1],
                    padding[2],
                    padding[3]
                );
            }
            Kind::Pool {
                channels,
                kernel,
                out_dims,
            } => {
                let _ = writeln!(
                    body,
                    "  trellis::maxpool<{channels}, {}, {}, {}, {}>({prev_stream}, {out_s}, {});",
                    l.pe,
                    kernel[0] * kernel[1],
                    ie.bits,
                    ie.s(),
                    out_dims[0] * out_dims[1]
                );
            }
            Kind::GlobalAccPool { channels, dims } => {
                let pixels = dims[0] * dims[1];
                // the accumulator: the output type's bits and one, so no sum wraps
                let _ = writeln!(
                    body,
                    "  trellis::global_acc_pool<{channels}, {}, {}, {}, {}, {}>({prev_stream}, {out_s}, {pixels});",
                    l.pe,
                    ie.bits,
                    ie.s(),
                    oe.bits,
                    oe.bits + 1
                );
            }
            Kind::DuplicateStreams { outputs, .. } => {
                let words = out_elems(l) / l.pe;
                let _ = writeln!(
                    body,
                    "  trellis::duplicate_streams<{outputs}, {in_w}>({prev_stream}, {out_s}, {words});"
                );
            }
            Kind::ElementwiseAdd { .. } => {
                let (p, _) = l.inputs[1];
                let re = elems[p].1;
                let words = out_elems(l) / l.pe;
                let _ = writeln!(
                    body,
                    "  trellis::add_streams<{}, {}, {}, {}, {}, {}>({prev_stream}, {}, {out_s}, {words});",
                    l.pe,
                    ie.bits,
                    ie.s(),
                    re.bits,
                    re.s(),
                    oe.bits,
                    ins[1]
                );
            }
            Kind::LabelSelect { labels, k } => {
                if *k != 1 {
                    return Err(HlsError(format!(
                        "{}: a label select of k = {k} (the kernel keeps the top one)",
                        l.name
                    )));
                }
                let _ = writeln!(
                    body,
                    "  trellis::label_select<{labels}, {}, {}, {}, {}>({prev_stream}, {out_s});",
                    l.pe,
                    ie.bits,
                    ie.s(),
                    oe.bits
                );
            }
        }
        params.push('\n');
    }
    params.push_str("#endif\n");
    let first = &layers[0];
    let last = layers.last().expect("a dataflow has layers");
    let (in_w, _) = width(first, elems[0]);
    let (_, out_w) = width(last, elems[layers.len() - 1]);
    let mut top = String::from(
        "// The accelerator's dataflow: one kernel per hardware layer, one frame per call\n// (generated by Trellis).\n#include \"finn_kernels.h\"\n#include \"params.h\"\n\n",
    );
    let _ = writeln!(
        top,
        "void top(hls::stream<ap_uint<{in_w}> > &in0, hls::stream<ap_uint<{out_w}> > &out0) {{"
    );
    top.push_str("#pragma HLS INTERFACE mode = axis port = in0\n#pragma HLS INTERFACE mode = axis port = out0\n#pragma HLS INTERFACE mode = s_axilite port = return\n#pragma HLS DATAFLOW\n");
    top += &decls;
    top += &body;
    top.push_str("}\n");

    let testbench = testbench(df, g, &elems, in_w, out_w, &tail)?;
    let tcl = format!(
        "# Vitis HLS: C simulation (when given IN.npy OUT.npy), synthesis and IP export of the\n# accelerator (generated by Trellis).\n#   vitis_hls -f build_hls.tcl [-tclargs IN.npy OUT.npy]\nopen_project -reset trellis_hls\nset_top top\nadd_files top.cpp -cflags \"-std=c++14 -I.\"\nadd_files -tb testbench.cpp -cflags \"-std=c++14 -I.\"\nopen_solution -reset solution1 -flow_target vivado\nset_part {part}\ncreate_clock -period {clock_ns} -name default\nif {{$argc >= 2}} {{\n  csim_design -argv \"[lindex $argv 0] [lindex $argv 1]\"\n}}\ncsynth_design\nexport_design -format ip_catalog -rtl verilog\nexit\n"
    );
    let csim = "#!/bin/sh\n# C simulation of the accelerator with g++: csim.sh IN.npy OUT.npy\n# IN.npy is what `trellis run` takes; OUT.npy gets what it writes. AP_INCLUDE names the\n# folder holding ap_int.h (Xilinx' open HLS_arbitrary_Precision_Types, or the copy in\n# hls4ml's wheel: hls4ml/templates/vivado/ap_types).\nset -eu\nif [ $# -ne 2 ]; then echo \"usage: $0 IN.npy OUT.npy\" >&2; exit 2; fi\nif [ -z \"${AP_INCLUDE:-}\" ] || [ ! -f \"$AP_INCLUDE/ap_int.h\" ]; then\n  echo \"error: set AP_INCLUDE to the folder holding ap_int.h\" >&2; exit 2\nfi\nhere=$(cd \"$(dirname \"$0\")\" && pwd)\nexe=\"$here/csim_top\"\nif [ ! -x \"$exe\" ] || [ \"$here/params.h\" -nt \"$exe\" ]; then\n  ${CXX:-g++} -std=c++14 -O1 -w -I\"$here/csim\" -I\"$AP_INCLUDE\" -I\"$here\" \\\n    \"$here/testbench.cpp\" \"$here/top.cpp\" -o \"$exe.tmp\"\n  mv \"$exe.tmp\" \"$exe\"\nfi\n\"$exe\" \"$1\" \"$2\"\n";
    Ok(vec![
        ("hls/finn_kernels.h".into(), KERNELS.as_bytes().to_vec()),
        ("hls/params.h".into(), params.into_bytes()),
        ("hls/top.cpp".into(), top.into_bytes()),
        ("hls/testbench.cpp".into(), testbench.into_bytes()),
        ("hls/npy.h".into(), NPY.as_bytes().to_vec()),
        (
            "hls/csim/hls_stream.h".into(),
            HLS_STREAM.as_bytes().to_vec(),
        ),
        ("hls/build_hls.tcl".into(), tcl.into_bytes()),
        ("hls/csim.sh".into(), csim.as_bytes().to_vec()),
    ])
}

fn testbench(
    df: &Dataflow,
    g: &Graph,
    elems: &[(Elem, Elem)],
    in_w: usize,
    out_w: usize,
    tail: &[TailOp],
) -> Result<String, HlsError> {
    let (_, in_shape, perm) = &df.input;
    let (_, out_shape) = &df.output;
    let first = &df.layers[0];
    let last = df.layers.last().expect("a dataflow has layers");
    let (in_lanes, _) = lanes(first);
    let (_, out_lanes) = lanes(last);
    let (ie, _) = elems[0];
    let (_, oe) = elems[elems.len() - 1];
    let frame_in: usize = in_shape.iter().product();
    let frame_out: usize = out_shape.iter().product();
    let out_dtype = g
        .outputs()
        .first()
        .map(|&o| g.value(o).ty.dtype)
        .unwrap_or(DType::F32);
    let (descr, ctype) = match out_dtype {
        DType::I64 => ("<i8", "int64_t"),
        DType::F32 => ("<f4", "float"),
        d => {
            return Err(HlsError(format!(
                "the graph output is {d:?}; the testbench writes float32 or int64"
            )));
        }
    };
    let mut s = String::from(
        "// Testbench: IN.npy (what `trellis run` takes) through the accelerator to OUT.npy\n// (what `trellis run` writes), frame by frame (generated by Trellis).\n#include <vector>\n#include \"finn_kernels.h\"\n#include \"npy.h\"\n\n",
    );
    let _ = writeln!(
        s,
        "void top(hls::stream<ap_uint<{in_w}> > &in0, hls::stream<ap_uint<{out_w}> > &out0);\n"
    );
    let dims = |v: &[usize]| {
        v.iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let _ = writeln!(
        s,
        "static const size_t IN_SHAPE[] = {{{}}};",
        dims(in_shape)
    );
    let _ = writeln!(s, "static const size_t RANK = {};", in_shape.len());
    let perm_v: Vec<usize> = perm
        .clone()
        .unwrap_or_else(|| (0..in_shape.len()).collect());
    let _ = writeln!(s, "static const size_t PERM[] = {{{}}};", dims(&perm_v));
    for (k, t) in tail.iter().enumerate() {
        let bits: Vec<String> = t
            .constant
            .iter()
            .map(|c| format!("0x{:08x}u", c.to_bits()))
            .collect();
        let _ = writeln!(
            s,
            "static const uint32_t TAIL{k}[{}] = {{{}}};",
            t.constant.len(),
            bits.join(", ")
        );
    }
    let _ = write!(
        s,
        r#"
static float bits_to_float(uint32_t b) {{
  float f;
  memcpy(&f, &b, 4);
  return f;
}}

int main(int argc, char **argv) {{
  if (argc != 3) npy::fail("usage: csim IN.npy OUT.npy");
  npy::Array x = npy::read_f32(argv[1]);
  const size_t frame_in = {frame_in}, frame_out = {frame_out};
  if (x.data.empty() || x.data.size() % frame_in != 0)
    npy::fail("the input does not hold whole frames of {in_desc}");
  const size_t frames = x.data.size() / frame_in;
  std::vector<{ctype}> y;
  for (size_t f = 0; f < frames; f++) {{
    const float *frame = &x.data[f * frame_in];
    // the host's transpose into the order the accelerator streams
    std::vector<float> t(frame_in);
    size_t out_shape[8], in_stride[8];
    in_stride[RANK - 1] = 1;
    for (size_t d = RANK - 1; d > 0; d--) in_stride[d - 1] = in_stride[d] * IN_SHAPE[d];
    for (size_t d = 0; d < RANK; d++) out_shape[d] = IN_SHAPE[PERM[d]];
    for (size_t i = 0; i < frame_in; i++) {{
      size_t rem = i, src = 0;
      for (size_t d = RANK; d > 0; d--) {{
        const size_t c = rem % out_shape[d - 1];
        rem /= out_shape[d - 1];
        src += c * in_stride[PERM[d - 1]];
      }}
      t[i] = frame[src];
    }}
    hls::stream<ap_uint<{in_w}> > in0("in0");
    hls::stream<ap_uint<{out_w}> > out0("out0");
    for (size_t i = 0; i < frame_in; i += {in_lanes}) {{
      ap_uint<{in_w}> word = 0;
      for (size_t l = 0; l < {in_lanes}; l++) {{
{pack_lane}
      }}
      in0.write(word);
    }}
    top(in0, out0);
    std::vector<float> v;
    for (size_t i = 0; i < frame_out; i += {out_lanes}) {{
      const ap_uint<{out_w}> word = out0.read();
      for (size_t l = 0; l < {out_lanes} && i + l < frame_out; l++)
        v.push_back((float)(long long)trellis::lane<{ob}, {os}>(word, l));
    }}
    if (!out0.empty()) npy::fail("the accelerator wrote more than one frame's output");
"#,
        in_desc = dims(in_shape),
        pack_lane = if ie.float {
            format!(
                "        uint32_t b;\n        memcpy(&b, &t[i + l], 4);\n        word(({l1}) * 32 - 1, l * 32) = b;",
                l1 = "l + 1"
            )
        } else {
            format!(
                "        trellis::set_lane<{}>(word, l, (long long)t[i + l]);",
                ie.bits
            )
        },
        ob = oe.bits,
        os = oe.s(),
    );
    for (k, t) in tail.iter().enumerate() {
        let n = t.constant.len();
        let _ = writeln!(
            s,
            "    for (size_t i = 0; i < v.size(); i++) v[i] = v[i] {} bits_to_float(TAIL{k}[{}]);",
            t.op,
            if n == 1 {
                "0".to_string()
            } else {
                format!("i % {n}")
            }
        );
    }
    let _ = write!(
        s,
        r#"    for (size_t i = 0; i < v.size(); i++) y.push_back(({ctype})v[i]);
  }}
  std::vector<size_t> shape;
  {{
    const size_t out[] = {{{out_dims}}};
    for (size_t d = 0; d < sizeof(out) / sizeof(out[0]); d++) shape.push_back(out[d]);
    shape[0] *= frames;
  }}
  npy::write(argv[2], "{descr}", shape, y.data(), y.size() * sizeof({ctype}));
  return 0;
}}
"#,
        out_dims = dims(out_shape),
    );
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::{limbs, limbs_init, signed_bits};

    #[test]
    fn lanes_pack_from_the_least_significant_bit() {
        // lanes 1, -1 (0b11), 0, 2 (0b10) of 2 bits: 0b10_00_11_01
        assert_eq!(limbs([1, -1, 0, 2].into_iter(), 2, 8), vec![0x8d]);
        // a word wider than 64 bits: lane 15 of 8 bits is bits 120..128, in the second limb
        let mut v = vec![0i64; 16];
        v[15] = 1;
        v[0] = -1;
        let l = limbs(v.into_iter(), 8, 128);
        assert_eq!(l, vec![0xff, 1 << 56]);
        assert_eq!(limbs_init(&l), "{0xffull, 0x100000000000000ull}");
    }

    #[test]
    fn signed_widths_hold_their_range() {
        assert_eq!(signed_bits(-1, 0), 1);
        assert_eq!(signed_bits(-2, 1), 2);
        assert_eq!(signed_bits(-128, 127), 8);
        assert_eq!(signed_bits(-129, 0), 9);
        assert_eq!(signed_bits(0, 128), 9);
        assert_eq!(signed_bits(-576, 576), 11);
    }
}
