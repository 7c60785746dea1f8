//! Folding: how many processing elements (PE) and input lanes (SIMD) each hardware layer
//! gets, every constraint FINN and its HLS library put on them checked by name, FINN's
//! `folding_config.json` read and written, and automatic folding for a frame rate within
//! the board's resources.
//!
//! The automatic folding is FINN's `SetFolding` heuristic for a target of cycles per
//! frame (the smallest divisor that meets it; a matrix unit's SIMD first, while a weight
//! word of one PE stays within 36 bits, then its PE; a depthwise layer's sliding window
//! gets the layer's PE as its SIMD). Without a frame-rate target, the fastest folding
//! whose estimated resources fit the board is searched for.

use super::dataflow::{Kind, Layer, readers};
use super::estimate;
use serde_json::{Map, Value};

/// The widest `ap_int` Vitis HLS builds (FINN's `MAX_ALLOWED_AP_INT_W`).
pub const AP_INT_MAX_W: usize = 8191;
/// FINN's `mvau_wwidth_max`: the widest weight word of one PE automatic folding allows.
pub const MVAU_WWIDTH_MAX: usize = 36;

/// A board's programmable-logic resources.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Capacity {
    /// LUTs.
    pub lut: u64,
    /// Flip-flops.
    pub ff: u64,
    /// 18 Kb block RAMs.
    pub bram18: u64,
    /// UltraRAMs.
    pub uram: u64,
    /// DSP slices.
    pub dsp: u64,
}

/// A folding that breaks a rule, or a folding file that cannot be applied.
#[derive(Debug, thiserror::Error)]
pub enum FoldingError {
    /// A layer's PE or SIMD violates a constraint.
    #[error("layer {layer}: {constraint}")]
    Constraint {
        /// The layer.
        layer: String,
        /// The violated constraint, with the numbers.
        constraint: String,
    },
    /// The folding file is not what FINN writes.
    #[error("folding file: {0}")]
    File(String),
}

fn divisors(n: usize) -> impl Iterator<Item = usize> {
    (1..=n).filter(move |d| n.is_multiple_of(*d))
}

fn violated(l: &Layer, constraint: String) -> FoldingError {
    FoldingError::Constraint {
        layer: l.name.clone(),
        constraint,
    }
}

/// Checks every layer's folding against FINN's constraints (the notes' table, the HLS
/// library's static asserts and the `ap_int` width limit), naming the first violation.
pub fn check(layers: &[Layer]) -> Result<(), FoldingError> {
    for (i, l) in layers.iter().enumerate() {
        let (pe, simd) = (l.pe, l.simd);
        if pe == 0 || simd == 0 {
            return Err(violated(
                l,
                format!("PE = {pe}, SIMD = {simd}: both must be at least 1"),
            ));
        }
        let div = |what: &str, n: usize, by: &str, d: usize| {
            if !n.is_multiple_of(d) {
                Err(violated(
                    l,
                    format!("{what} ({n}) must be divisible by {by} ({d})"),
                ))
            } else {
                Ok(())
            }
        };
        match &l.kind {
            Kind::Mvau {
                mw, mh, weight_dt, ..
            } => {
                div(
                    "MH, the weight matrix height (output channels)",
                    *mh,
                    "PE",
                    pe,
                )?;
                div(
                    "MW, the weight matrix width (kernel x kernel x input channels)",
                    *mw,
                    "SIMD",
                    simd,
                )?;
                if simd * 1024 < *mw {
                    return Err(violated(
                        l,
                        format!(
                            "SIMD ({simd}) must be at least MW / 1024 ({mw} / 1024): the HLS unit's input buffer holds 1024 words"
                        ),
                    ));
                }
                let ww = pe * simd * weight_dt.bits() as usize;
                if ww > AP_INT_MAX_W {
                    return Err(violated(
                        l,
                        format!(
                            "the weight stream PE x SIMD x {} bits = {ww} bits exceeds AP_INT_MAX_W ({AP_INT_MAX_W})",
                            weight_dt.bits()
                        ),
                    ));
                }
            }
            Kind::Vvau {
                channels, kernel, ..
            } => {
                div("Channels", *channels, "PE", pe)?;
                div(
                    "the kernel size kh x kw",
                    kernel[0] * kernel[1],
                    "SIMD",
                    simd,
                )?;
                if simd != 1 {
                    return Err(violated(
                        l,
                        format!(
                            "SIMD = {simd}: a VVAU takes one kernel tap per cycle here (SIMD > 1 needs the sliding window's parallel_window mode, which this backend does not build)"
                        ),
                    ));
                }
            }
            Kind::Thresholding { thresholds, .. } => {
                div("NumChannels", thresholds.channels, "PE", pe)?;
            }
            Kind::Swg { ifm_ch, .. } => {
                div("IFMChannels", *ifm_ch, "SIMD", simd)?;
                let reader = readers(layers, i)
                    .concat()
                    .first()
                    .map(|&(r, _)| &layers[r]);
                if let Some(next) = reader
                    && matches!(next.kind, Kind::Vvau { .. } | Kind::Pool { .. })
                    && next.pe != simd
                {
                    return Err(violated(
                        l,
                        format!(
                            "a depthwise sliding window's SIMD ({simd}) must equal the PE of {} ({})",
                            next.name, next.pe
                        ),
                    ));
                }
            }
            Kind::FmPadding { channels, .. } => div("NumChannels", *channels, "SIMD", simd)?,
            Kind::Pool { channels, .. } => div("Channels", *channels, "PE", pe)?,
            Kind::LabelSelect { labels, .. } => div("Labels", *labels, "PE", pe)?,
            Kind::GlobalAccPool { channels, .. } | Kind::DuplicateStreams { channels, .. } => {
                div("NumChannels", *channels, "PE", pe)?
            }
            Kind::ElementwiseAdd { shape, .. } => {
                div("the channels", *shape.last().unwrap_or(&1), "PE", pe)?
            }
        }
        for (what, w) in [
            ("input", l.instream_width()),
            ("output", l.outstream_width()),
        ] {
            if w > AP_INT_MAX_W {
                return Err(violated(
                    l,
                    format!(
                        "its {what} stream is {w} bits wide, more than AP_INT_MAX_W ({AP_INT_MAX_W})"
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// The attributes of a layer `folding_config.json` carries.
fn attrs(l: &Layer) -> Map<String, Value> {
    let mut m = Map::new();
    let mut put = |k: &str, v: Value| {
        m.insert(k.into(), v);
    };
    match &l.kind {
        Kind::Mvau {
            mem_mode,
            ram_style,
            res_type,
            ..
        }
        | Kind::Vvau {
            mem_mode,
            ram_style,
            res_type,
            ..
        } => {
            put("PE", l.pe.into());
            put("SIMD", l.simd.into());
            put("mem_mode", mem_mode.clone().into());
            put("ram_style", ram_style.clone().into());
            put("resType", res_type.clone().into());
        }
        Kind::Swg { ram_style, .. } => {
            put("SIMD", l.simd.into());
            put("ram_style", ram_style.clone().into());
        }
        Kind::FmPadding { .. } => put("SIMD", l.simd.into()),
        Kind::Thresholding { .. }
        | Kind::Pool { .. }
        | Kind::LabelSelect { .. }
        | Kind::GlobalAccPool { .. }
        | Kind::DuplicateStreams { .. }
        | Kind::ElementwiseAdd { .. } => put("PE", l.pe.into()),
    }
    m
}

/// `folding_config.json` as FINN's `extract_model_config_to_json` writes it: `Defaults`,
/// then each layer by name in stream order with its folding attributes (keys sorted).
pub fn to_json(layers: &[Layer]) -> String {
    let mut v = vec![("Defaults".to_string(), Value::Object(Map::new()))];
    for l in layers {
        v.push((l.name.clone(), Value::Object(attrs(l))));
    }
    super::ordered_json(&v)
}

/// Applies a folding file (FINN's format) to the layers. Every layer named must exist;
/// a layer not named keeps its folding. `Defaults` may set an attribute for every layer
/// that has it.
pub fn apply(layers: &mut [Layer], text: &str) -> Result<(), FoldingError> {
    let v: Value = serde_json::from_str(text).map_err(|e| FoldingError::File(e.to_string()))?;
    let Value::Object(m) = v else {
        return Err(FoldingError::File(
            "not a JSON object of layer name → attributes".into(),
        ));
    };
    for (name, attrs) in &m {
        if name != "Defaults" && !layers.iter().any(|l| &l.name == name) {
            let known: Vec<&str> = layers.iter().map(|l| l.name.as_str()).collect();
            return Err(FoldingError::File(format!(
                "no layer {name} in this network (its layers: {})",
                known.join(", ")
            )));
        }
        if !attrs.is_object() {
            return Err(FoldingError::File(format!(
                "{name}: attributes must be a JSON object"
            )));
        }
    }
    let defaults = m.get("Defaults").and_then(Value::as_object).cloned();
    for l in layers.iter_mut() {
        let mut eff = Map::new();
        if let Some(d) = &defaults {
            let own = attrs(l);
            for (k, v) in d {
                // FINN's Defaults: [value, [op types]] or a plain value
                let value = match v {
                    Value::Array(a) if a.len() == 2 && a[1].is_array() => {
                        let applies = a[1]
                            .as_array()
                            .is_some_and(|ops| ops.iter().any(|o| o == l.op_type()));
                        if !applies {
                            continue;
                        }
                        a[0].clone()
                    }
                    v => v.clone(),
                };
                if own.contains_key(k) {
                    eff.insert(k.clone(), value);
                }
            }
        }
        if let Some(Value::Object(a)) = m.get(&l.name) {
            for (k, v) in a {
                eff.insert(k.clone(), v.clone());
            }
        }
        for (k, v) in &eff {
            set(l, k, v)?;
        }
    }
    Ok(())
}

fn set(l: &mut Layer, key: &str, v: &Value) -> Result<(), FoldingError> {
    let name = l.name.clone();
    let bad = |what: String| FoldingError::File(format!("{name}: {what}"));
    let has = attrs(l).contains_key(key);
    let int = || {
        v.as_u64()
            .map(|x| x as usize)
            .ok_or_else(|| bad(format!("{key} must be a positive integer, not {v}")))
    };
    let text = |allowed: &[&str]| -> Result<String, FoldingError> {
        let s = v
            .as_str()
            .ok_or_else(|| bad(format!("{key} must be a string, not {v}")))?;
        if allowed.contains(&s) {
            Ok(s.to_string())
        } else {
            Err(bad(format!(
                "{key} = \"{s}\" is not one of {}",
                allowed.join(", ")
            )))
        }
    };
    match key {
        "PE" if has => l.pe = int()?,
        "SIMD" if has => l.simd = int()?,
        "ram_style" | "mem_mode" | "resType" if has => match &mut l.kind {
            Kind::Mvau {
                mem_mode,
                ram_style,
                res_type,
                ..
            }
            | Kind::Vvau {
                mem_mode,
                ram_style,
                res_type,
                ..
            } => match key {
                "ram_style" => *ram_style = text(&["auto", "block", "distributed", "ultra"])?,
                "mem_mode" => *mem_mode = text(&["internal_embedded", "internal_decoupled"])?,
                _ => *res_type = text(&["auto", "lut", "dsp"])?,
            },
            Kind::Swg { ram_style, .. } => {
                *ram_style = text(&["auto", "block", "distributed", "ultra"])?
            }
            _ => {}
        },
        // what FINN also writes, accepted at the value this backend builds
        "parallel_window"
        | "depth_trigger_uram"
        | "depth_trigger_bram"
        | "runtime_writeable_weights"
            if v.as_u64() == Some(0) => {}
        "ram_style_thresholds" if v.as_str() == Some("auto") => {}
        "impl_style" if v.as_str().is_some_and(|s| l.op_type().ends_with(s)) => {}
        _ => {
            return Err(bad(format!(
                "{key} = {v} is not an attribute this backend sets on a {} (it takes {})",
                l.op_type(),
                attrs(l).keys().cloned().collect::<Vec<_>>().join(", ")
            )));
        }
    }
    Ok(())
}

/// FINN's `SetFolding` for `target` cycles per frame; returns the layers that missed it.
pub fn fold_for_cycles(layers: &mut [Layer], target: u64) -> Vec<String> {
    let mut missed = Vec::new();
    for i in 0..layers.len() {
        let l = &mut layers[i];
        let meets = |l: &Layer| estimate::cycles(l) <= target;
        match &l.kind {
            Kind::Mvau {
                mw, mh, weight_dt, ..
            } => {
                let (mw, mh, w) = (*mw, *mh, weight_dt.bits() as usize);
                // the HLS unit buffers at most 1024 input words: SIMD starts at the
                // smallest divisor of MW that keeps MW / SIMD within that (FINN's
                // SetFolding starts at 1 and leaves such a layer to fail at synthesis)
                let least = divisors(mw).find(|&d| d * 1024 >= mw).unwrap_or(mw);
                l.pe = 1;
                l.simd = least;
                for s in divisors(mw).filter(|&d| d >= least) {
                    let prev = l.simd;
                    l.simd = s;
                    if meets(l) {
                        break;
                    }
                    if w * s > MVAU_WWIDTH_MAX && s > least {
                        l.simd = prev;
                        break;
                    }
                }
                let mut prev = 1;
                for p in divisors(mh) {
                    l.pe = p;
                    if p * l.simd * w > AP_INT_MAX_W {
                        l.pe = prev;
                        break;
                    }
                    if meets(l) {
                        break;
                    }
                    prev = p;
                }
            }
            Kind::Thresholding { thresholds, .. } => {
                let c = thresholds.channels;
                fold_attr(l, c, true, &meets);
            }
            Kind::LabelSelect { labels, .. } => {
                let c = *labels;
                fold_attr(l, c, true, &meets);
            }
            Kind::GlobalAccPool { channels, .. } | Kind::DuplicateStreams { channels, .. } => {
                let c = *channels;
                fold_attr(l, c, true, &meets);
            }
            Kind::ElementwiseAdd { shape, .. } => {
                let c = *shape.last().unwrap_or(&1);
                fold_attr(l, c, true, &meets);
            }
            Kind::Vvau {
                channels, kernel, ..
            }
            | Kind::Pool {
                channels, kernel, ..
            } => {
                let (c, k) = (*channels, kernel[0] * kernel[1]);
                let vvau = matches!(l.kind, Kind::Vvau { .. });
                if vvau {
                    l.simd = 1;
                }
                // (FINN raises a VVAU's SIMD past PE = Channels with the window's
                // parallel_window mode, which this backend does not build)
                let _ = k;
                fold_attr(l, c, true, &meets);
                // the sliding window in front takes this PE as its SIMD, raised until it
                // meets the target too
                let mut pe = layers[i].pe;
                let window = layers[i].inputs.first().map(|&(p, _)| p);
                if let Some(w) = window.filter(|&w| matches!(layers[w].kind, Kind::Swg { .. })) {
                    layers[w].simd = pe;
                    if estimate::cycles(&layers[w]) > target {
                        let start = pe;
                        for d in divisors(c).filter(|&d| d > start) {
                            pe = d;
                            layers[i].pe = pe;
                            layers[w].simd = pe;
                            if estimate::cycles(&layers[w]) <= target {
                                break;
                            }
                        }
                    }
                }
            }
            Kind::Swg {
                ifm_ch, depthwise, ..
            } => {
                if !*depthwise {
                    let c = *ifm_ch;
                    fold_attr(l, c, false, &meets);
                }
                // a depthwise window is folded with the layer it feeds
            }
            Kind::FmPadding { channels, .. } => {
                let c = *channels;
                fold_attr(l, c, false, &meets);
            }
        }
    }
    for l in layers.iter() {
        if estimate::cycles(l) > target {
            missed.push(l.name.clone());
        }
    }
    missed
}

/// FINN's `optimize_attribute_val`: the smallest divisor of `max` that meets the target
/// (the largest if none does).
fn fold_attr(l: &mut Layer, max: usize, pe: bool, meets: &dyn Fn(&Layer) -> bool) {
    for d in divisors(max) {
        if pe {
            l.pe = d;
        } else {
            l.simd = d;
        }
        if meets(l) {
            return;
        }
    }
}

/// The outcome of automatic folding.
#[derive(Clone, Debug)]
pub struct AutoFolding {
    /// The target cycles per frame folded for.
    pub target_cycles: u64,
    /// Layers that could not meet it.
    pub missed: Vec<String>,
    /// Whether the estimated resources fit the board.
    pub fits: bool,
}

/// Whether estimated resources fit a capacity (LUT, BRAM18, URAM, DSP; FINN has no FF
/// model).
pub fn fits(r: &estimate::Resources, c: &Capacity) -> bool {
    r.lut <= c.lut as f64
        && r.bram_18k <= c.bram18 as f64
        && r.uram <= c.uram as f64
        && r.dsp <= c.dsp as f64
}

fn total(layers: &[Layer]) -> estimate::Resources {
    layers
        .iter()
        .map(estimate::resources)
        .fold(Default::default(), estimate::Resources::plus)
}

/// Folds for `target_fps` at `clock_ns` and reports whether it fits `cap`; without a
/// target, the fastest folding (fewest cycles per frame) that fits, by bisection over the
/// target.
pub fn auto(
    layers: &mut [Layer],
    target_fps: Option<f64>,
    clock_ns: f64,
    cap: &Capacity,
) -> AutoFolding {
    if let Some(fps) = target_fps {
        let target = (1e9 / clock_ns / fps).floor().max(1.0) as u64;
        let missed = fold_for_cycles(layers, target);
        // FINN's two-pass relaxation: a layer that cannot reach the target sets the frame
        // rate, and the others are folded once more just for it (no wider than helps)
        let reached = layers.iter().map(estimate::cycles).max().unwrap_or(target);
        if reached > target {
            fold_for_cycles(layers, reached);
        }
        let fits = fits(&total(layers), cap);
        return AutoFolding {
            target_cycles: target,
            missed,
            fits,
        };
    }
    // fold_for_cycles sets every layer's PE and SIMD from the target alone, so the layers
    // are folded in place for each candidate (no copies of their weights)
    // the slowest possible frame: everything unfolded
    fold_for_cycles(layers, u64::MAX);
    let mut hi = layers
        .iter()
        .map(estimate::cycles)
        .max()
        .unwrap_or(1)
        .max(1);
    let mut lo = 1u64;
    let mut best = hi;
    // the smallest target whose folding fits; folding is monotone enough in the target
    // that bisection finds it within a factor of the layers' divisor steps
    while lo < hi {
        let mid = lo + (hi - lo) / 2;
        fold_for_cycles(layers, mid);
        if fits(&total(layers), cap) {
            best = mid;
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    let mut missed = fold_for_cycles(layers, best);
    // a layer that cannot go faster sets the frame rate: fold the others just for it
    let reached = layers.iter().map(estimate::cycles).max().unwrap_or(best);
    if reached > best {
        best = reached;
        missed = fold_for_cycles(layers, best);
    }
    let fits = fits(&total(layers), cap);
    AutoFolding {
        target_cycles: best,
        missed,
        fits,
    }
}
