//! Cycle and resource estimates of the hardware layers, with FINN's published analytical
//! models (finn-plus 1.6.1's `get_exp_cycles`, `lut_estimation`, `bram_estimation`,
//! `uram_estimation`, `dsp_estimation` of each layer, and `dataflow_performance` for the
//! network), so that a folding's frame rate and its LUT/BRAM/URAM/DSP cost are known
//! before synthesis. The formulas are FINN's (FINN-R's memory and LUT models), evaluated
//! in the same order; where FINN divides in floating point, so does this file.
//!
//! Data-width converters and FIFOs have no cycle model in FINN and are not counted here
//! either (FINN's estimate reports come before it inserts them).

use super::dataflow::{Kind, Layer, Thresholds};
use serde::Serialize;
use std::collections::BTreeMap;

/// One layer's resources (FINN's `res_estimation` keys).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Resources {
    /// 18 Kb block RAMs.
    #[serde(rename = "BRAM_18K")]
    pub bram_18k: f64,
    /// LUTs.
    #[serde(rename = "LUT")]
    pub lut: f64,
    /// UltraRAMs.
    #[serde(rename = "URAM")]
    pub uram: f64,
    /// DSP slices.
    #[serde(rename = "DSP")]
    pub dsp: f64,
}

impl Resources {
    /// The sum of two.
    pub fn plus(self, o: Resources) -> Resources {
        Resources {
            bram_18k: self.bram_18k + o.bram_18k,
            lut: self.lut + o.lut,
            uram: self.uram + o.uram,
            dsp: self.dsp + o.dsp,
        }
    }
}

/// The network's performance (FINN's `estimate_network_performance.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NetworkPerformance {
    /// Cycles along the longest path (the sum of the chain's layers).
    pub critical_path_cycles: u64,
    /// The slowest layer's cycles per frame.
    pub max_cycles: u64,
    /// The slowest layer (the first of equals).
    pub max_cycles_node_name: String,
    /// Frames per second at the clock: `1e9 / clock_ns / max_cycles`.
    pub estimated_throughput_fps: f64,
    /// One frame through the whole pipeline: `clock_ns · critical_path_cycles`.
    pub estimated_latency_ns: f64,
}

/// Expected cycles per frame of a layer at its folding.
pub fn cycles(l: &Layer) -> u64 {
    let (pe, simd) = (l.pe as f64, l.simd as f64);
    let c = match &l.kind {
        Kind::Mvau {
            mw,
            mh,
            num_input_vectors,
            ..
        } => {
            let nv: usize = num_input_vectors.iter().product();
            (*mh as f64 / pe) * (*mw as f64 / simd) * nv as f64
        }
        Kind::Vvau {
            channels,
            kernel,
            dim,
            ..
        } => ((*channels * kernel[0] * kernel[1]) as f64 / pe / simd) * (dim[0] * dim[1]) as f64,
        Kind::Thresholding {
            num_input_vectors,
            thresholds,
        } => {
            let nv: usize = num_input_vectors.iter().product();
            (nv * (thresholds.channels / l.pe)) as f64
        }
        Kind::Swg { .. } => swg_cycles(l) as f64,
        Kind::FmPadding {
            img_dim,
            padding,
            channels,
        } => {
            let oh = img_dim[0] + padding[0] + padding[2];
            let ow = img_dim[1] + padding[1] + padding[3];
            (*channels as f64 / simd) * (oh * ow) as f64
        }
        Kind::Pool {
            channels,
            kernel,
            out_dims,
        } => ((*channels * kernel[0] * kernel[1]) as f64 / pe) * (out_dims[0] * out_dims[1]) as f64,
        Kind::LabelSelect { labels, .. } => *labels as f64 / pe,
        // every pixel's folds read, then each fold written
        Kind::GlobalAccPool { channels, dims } => {
            let folds = (channels / l.pe) as f64;
            (dims[0] * dims[1]) as f64 * folds + folds
        }
        // one folded vector per cycle (the folded output shape but its PE axis)
        Kind::DuplicateStreams { .. } | Kind::ElementwiseAdd { .. } => {
            let shape = l.out_shape();
            let (vectors, c) = shape.split_at(shape.len() - 1);
            (vectors.iter().product::<usize>() * (c[0] / l.pe)) as f64
        }
    };
    c as u64
}

/// The sliding window's line-buffer depth (FINN's RTL generator, default style).
fn swg_buffer_depth(l: &Layer) -> usize {
    let Kind::Swg {
        ifm_ch,
        ifm_dim,
        kernel,
        stride,
        dilation,
        ..
    } = &l.kind
    else {
        return 0;
    };
    let [k_h, k_w] = *kernel;
    let w = ifm_dim[1];
    let cf = ifm_ch / l.simd;
    let min = ((k_h - 1) * dilation[0] * w + (k_w - 1) * dilation[1] + 1) * cf;
    let kk = (k_h * k_w) as i64;
    min + (((stride[1] as i64 - 1) - kk).max(0) as usize) * cf
        + ((((stride[0] as i64 - 1) * w as i64) - kk).max(0) as usize) * cf
}

fn swg_cycles(l: &Layer) -> u64 {
    let Kind::Swg {
        ifm_ch,
        ifm_dim,
        ofm_dim,
        kernel,
        stride,
        dilation,
        depthwise,
        ..
    } = &l.kind
    else {
        return 0;
    };
    let cf = ifm_ch / l.simd;
    if kernel == &[1, 1] {
        // FINN's "parallel" style for a 1x1 window: every input value once, plus two
        let n = ifm_dim[0] * ifm_dim[1] * ifm_ch / l.simd;
        return n as u64 + 2;
    }
    if ifm_dim[0] == 1 || ifm_dim[1] == 1 {
        // 1-D: normalised to a row
        let (ifm_w, ofm_w, k_w, s_w) = if ifm_dim[1] == 1 {
            (ifm_dim[0], ofm_dim[0], kernel[0], stride[0])
        } else {
            (ifm_dim[1], ofm_dim[1], kernel[1], stride[1])
        };
        return if *depthwise {
            let out = ofm_w * k_w * cf + (cf - 1) * k_w;
            let inp = ifm_w * cf + cf * (k_w - 1) * (s_w.saturating_sub(1));
            (out.max(inp) + 2) as u64
        } else {
            (ofm_w * k_w * cf + 2) as u64
        };
    }
    let [k_h, k_w] = *kernel;
    let ifm_w = ifm_dim[1];
    let min = ((k_h - 1) * dilation[0] * ifm_w + (k_w - 1) * dilation[1] + 1) * cf;
    let write = ofm_dim[1] * k_w * k_h * cf;
    let read = stride[1] * ifm_w * cf;
    let mut max = write.max(read);
    if *depthwise {
        max += ofm_dim[1] * (stride[1] - 1) * (cf - 1);
    }
    let mut c = min + ofm_dim[0] * max;
    if *depthwise {
        c += (stride[0] - 1) * ifm_w * cf;
    }
    c as u64
}

/// FINN-R's block-RAM count for a weight memory of `omega` words of `width` bits (the
/// matrix-vector unit's table; `vvau` uses the vector unit's divisors).
fn weight_brams(omega: f64, width: usize, vvau: bool) -> f64 {
    let w = width as f64;
    let (d9, d18, d36) = if vvau {
        (8.0, 16.0, 32.0)
    } else {
        (9.0, 18.0, 36.0)
    };
    if width == 1 {
        (omega / 16384.0).ceil()
    } else if width == 2 {
        (omega / 8192.0).ceil()
    } else if width <= 4 {
        (omega / 4096.0).ceil() * (w / 4.0).ceil()
    } else if width <= 9 {
        (omega / 2048.0).ceil() * (w / d9).ceil()
    } else if width <= 18 || omega > 512.0 {
        (omega / 1024.0).ceil() * (w / d18).ceil()
    } else {
        (omega / 512.0).ceil() * (w / d36).ceil()
    }
}

/// The LUT model of FINN-R for a matrix or vector unit: `c0 + c1·P·(mult + adder tree +
/// accumulator + thresholds + comparators) + c2`.
#[allow(clippy::too_many_arguments)]
fn unit_luts(
    p: usize,
    q: usize,
    w: u32,
    a: u32,
    dot: usize,
    acc_bits: u32,
    signed_input: bool,
    res_type: &str,
    c2: f64,
    thresholds: Option<(u32, f64)>,
) -> f64 {
    let (w, a) = (w as f64, a as f64);
    let q_f = q as f64;
    let mult = if res_type == "dsp" {
        0.0
    } else {
        q_f * (2.0 * ((w + a) / 6.0).ceil() - 1.0) * (w + a)
    };
    let adder = (w + a) * (2.0 * q_f - 1.0);
    let alpha = (dot as f64).log2() + w + a - 1.0 - f64::from(u8::from(signed_input));
    let acc = (acc_bits as f64).min((alpha + (1.0 + 2f64.powf(-alpha)).log2() + 1.0).ceil());
    let (thr, comp) = match thresholds {
        Some((b, tmem_blocks)) => {
            let steps = 2f64.powi(b as i32) - 1.0;
            (steps * acc * tmem_blocks, steps * acc)
        }
        None => (0.0, 0.0),
    };
    (300.0 + 1.1 * (p as f64 * (mult + adder + acc + thr + comp)) + c2).trunc()
}

/// qonnx's memory primitives of the Versal table that FINN's RTL thresholding model uses
/// (name, width, depth), in FINN's order.
const MEM_PRIMITIVES: [(&str, usize, usize); 8] = [
    ("URAM_72x4096", 72, 4096),
    ("URAM_36x8192", 36, 8192),
    ("URAM_18x16384", 18, 16384),
    ("URAM_9x32768", 9, 32768),
    ("BRAM18_36x512", 36, 512),
    ("BRAM18_18x1024", 18, 1024),
    ("BRAM18_9x2048", 9, 2048),
    ("LUTRAM", 1, 64),
];

/// The RTL thresholding unit's memories: for each output bit, `PE` memories of
/// `channels/PE · 2^bit` thresholds, each built from the primitive wasting fewest bits.
fn threshold_memories(t: &Thresholds, pe: usize, out_bits: u32) -> Resources {
    let cf = t.channels as f64 / pe as f64;
    let width = t.dt.bits() as f64;
    let mut r = Resources::default();
    for x in 0..out_bits {
        let depth = cf * 2f64.powi(x as i32);
        let best = MEM_PRIMITIVES
            .iter()
            .map(|&(name, pw, pd)| {
                let (pw, pd) = (pw as f64, pd as f64);
                let count = (width / pw).ceil() * (depth / pd).ceil();
                let waste = count * pw * pd - width * depth;
                (name, count, waste)
            })
            // a stable sort by waste: the first primitive of least waste
            .fold(None, |best: Option<(&str, f64, f64)>, c| match best {
                Some(b) if b.2 <= c.2 => Some(b),
                _ => Some(c),
            });
        if let Some((name, count, _)) = best {
            let n = pe as f64 * count;
            if name.starts_with("BRAM") {
                r.bram_18k += n;
            } else if name.starts_with("URAM") {
                r.uram += n;
            } else {
                r.lut += n;
            }
        }
    }
    r
}

/// A layer's resources at its folding.
pub fn resources(l: &Layer) -> Resources {
    let (p, q) = (l.pe, l.simd);
    match &l.kind {
        Kind::Mvau {
            mw,
            mh,
            weight_dt,
            acc_dt,
            thresholds,
            mem_mode,
            ram_style,
            res_type,
            ..
        } => {
            let w = weight_dt.bits();
            let a = l.input_dt.bits();
            let omega = (mw * mh) as f64 / (q * p) as f64;
            let width = q * w as usize * p;
            let wmem = mw * mh / (p * q);
            let decoupled = mem_mode == "internal_decoupled";
            let embedded_small = mem_mode == "internal_embedded" && wmem <= 128;
            let bram = if (decoupled && (ram_style == "distributed" || ram_style == "ultra"))
                || embedded_small
                || mem_mode == "external"
            {
                0.0
            } else {
                weight_brams(omega, width, false)
            };
            let uram = if (decoupled && ram_style != "ultra")
                || embedded_small
                || mem_mode == "external"
            {
                0.0
            } else {
                (width as f64 / 72.0).ceil() * (omega / 4096.0).ceil()
            };
            let c2 = if (decoupled && ram_style == "distributed") || embedded_small {
                (p * q * w as usize) as f64 * (wmem as f64 / 64.0).ceil()
            } else {
                0.0
            };
            // threshold memories count only in LUTs (FINN: ram_style_thresholds
            // "distributed"); they are "auto" here, as FINN's default
            let _ = thresholds;
            let lut = unit_luts(
                p,
                q,
                w,
                a,
                *mw,
                acc_dt.bits(),
                l.input_dt.signed(),
                res_type,
                c2,
                None,
            );
            let dsp = if res_type == "dsp" {
                (p * q) as f64 * ((w + a) as f64 / 48.0).ceil()
            } else {
                0.0
            };
            Resources {
                bram_18k: bram,
                lut,
                uram,
                dsp,
            }
        }
        Kind::Vvau {
            channels,
            kernel,
            weight_dt,
            acc_dt,
            thresholds,
            mem_mode,
            ram_style,
            res_type,
            ..
        } => {
            let w = weight_dt.bits();
            let a = l.input_dt.bits();
            let k = kernel[0] * kernel[1];
            let wmem = (k * channels / p) / q;
            let omega = wmem as f64;
            let width = q * w as usize * p;
            let decoupled = mem_mode == "internal_decoupled";
            let bram = if (decoupled && (ram_style == "distributed" || ram_style == "ultra"))
                || (ram_style == "auto" && wmem <= 128)
                || (mem_mode == "internal_embedded" && wmem <= 128)
                || mem_mode == "external"
            {
                0.0
            } else {
                weight_brams(omega, width, true)
            };
            let uram = if (decoupled && ram_style != "ultra")
                || mem_mode == "internal_embedded"
                || mem_mode == "external"
            {
                0.0
            } else {
                (width as f64 / 72.0).ceil() * (omega / 4096.0).ceil()
            };
            let c2 = if (decoupled && ram_style == "distributed")
                || (mem_mode == "internal_embedded" && wmem <= 128)
            {
                (p * q * w as usize) as f64 * (wmem as f64 / 64.0).ceil()
            } else {
                0.0
            };
            let thr = thresholds
                .as_ref()
                .map(|_| (l.output_dt.bits(), (channels / p) as f64 / 64.0));
            let lut = unit_luts(
                p,
                q,
                w,
                a,
                k,
                acc_dt.bits(),
                l.input_dt.signed(),
                res_type,
                c2,
                thr,
            );
            let dsp = if res_type == "dsp" {
                p as f64 * ((w + a) as f64 / 48.0).ceil()
            } else {
                0.0
            };
            Resources {
                bram_18k: bram,
                lut,
                uram,
                dsp,
            }
        }
        Kind::Thresholding { thresholds, .. } => {
            threshold_memories(thresholds, p, l.output_dt.bits())
        }
        Kind::Swg { ram_style, .. } => {
            let width = (q * l.input_dt.bits() as usize) as f64;
            let depth = swg_buffer_depth(l) as f64;
            let lut = if ram_style == "distributed" {
                (width * (depth / 38.0).ceil()).trunc()
            } else {
                0.0
            };
            Resources {
                lut: 300.0 + lut,
                ..Default::default()
            }
        }
        // FINN has no resource model for these (zero in its reports)
        Kind::FmPadding { .. }
        | Kind::Pool { .. }
        | Kind::LabelSelect { .. }
        | Kind::GlobalAccPool { .. }
        | Kind::DuplicateStreams { .. } => Resources::default(),
        // FINN counts only the memory of a constant operand, and both are streams here
        Kind::ElementwiseAdd { .. } => Resources::default(),
    }
}

/// Per-layer cycles, per-layer resources (and their total) and the network's performance
/// at `clock_ns`.
pub fn estimate(
    layers: &[Layer],
    clock_ns: f64,
) -> (
    BTreeMap<String, u64>,
    BTreeMap<String, Resources>,
    Resources,
    NetworkPerformance,
) {
    let mut cyc = BTreeMap::new();
    let mut res = BTreeMap::new();
    let mut total = Resources::default();
    let (mut max, mut max_name) = (0u64, String::new());
    // FINN's dataflow_performance: a layer's latency is its cycles after the slowest of
    // its inputs' (the layers are in topological order)
    let mut at_output: Vec<u64> = Vec::with_capacity(layers.len());
    for l in layers {
        let c = cycles(l);
        let r = resources(l);
        let before = l
            .inputs
            .iter()
            .map(|&(p, _)| at_output[p])
            .max()
            .unwrap_or(0);
        at_output.push(before + c);
        if c > max {
            max = c;
            max_name = l.name.clone();
        }
        total = total.plus(r);
        cyc.insert(l.name.clone(), c);
        res.insert(l.name.clone(), r);
    }
    let critical = at_output.iter().copied().max().unwrap_or(0);
    let perf = NetworkPerformance {
        critical_path_cycles: critical,
        max_cycles: max,
        max_cycles_node_name: max_name,
        estimated_throughput_fps: if max > 0 {
            1e9 / clock_ns / max as f64
        } else {
            0.0
        },
        estimated_latency_ns: clock_ns * critical as f64,
    };
    (cyc, res, total, perf)
}
