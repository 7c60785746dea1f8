//! Detector output decoding driven by a model card's `decoding` section (never hard-coded per
//! model), and non-maximum suppression.
//!
//! - `retinanet` / `ssd`: anchors described per level (feature size, stride, centre offset,
//!   boxes about a centre; anchor k of location (y, x) is box_k shifted by
//!   ((x + offset)·stride_x, (y + offset)·stride_y), locations row-major, boxes fastest) and
//!   the box coder (dx, dy, dw, dh divided by the weights, dw and dh clamped, centre–size
//!   decoding as torchvision's `BoxCoder`); scores by sigmoid, or softmax with a background
//!   column.
//! - `yolo`: per head a (1, A·(5 + C), G, G) tensor, channel a·(5 + C) + k: tx, ty, tw, th,
//!   objectness, classes; cx = (σ(tx) + x)·stride, w = exp(min(tw, clamp))·anchor_w, score =
//!   σ(objectness)·σ(class).
//!
//! Boxes are mapped from the network input to the image by the stretch factors, clipped to
//! the image, and suppressed per class (or across classes) by greedy NMS, highest score first.
//! Exponentials come from the pure-Rust `libm`, so the boxes are the same bits on every CPU.

use serde::Deserialize;
use thiserror::Error;

/// A decoding problem.
#[derive(Debug, Error)]
pub enum DecodeError {
    /// The card's decoding section is inconsistent with itself or with the outputs.
    #[error("decoding: {0}")]
    Invalid(String),
}

/// One anchor level of a card.
#[derive(Debug, Clone, Deserialize)]
pub struct AnchorLevel {
    /// Feature map (height, width).
    pub feature_size: [usize; 2],
    /// Stride (y, x) in input pixels.
    pub stride: [f64; 2],
    /// Centre offset in cells (0 for torchvision's RetinaNet, 0.5 for SSD).
    pub offset: f64,
    /// Boxes about a centre, `[x0, y0, x1, y1]`.
    pub boxes: Vec<[f64; 4]>,
}

/// The box coder.
#[derive(Debug, Clone, Deserialize)]
pub struct BoxCoder {
    /// (wx, wy, ww, wh).
    pub weights: [f64; 4],
    /// Upper clamp of dw and dh.
    pub dwh_clamp: f64,
}

/// A YOLO head.
#[derive(Debug, Clone, Deserialize)]
pub struct YoloHead {
    /// Output tensor name.
    pub output: String,
    /// Stride in input pixels.
    pub stride: f64,
    /// Anchor (w, h) in input pixels.
    pub anchors: Vec<[f64; 2]>,
}

/// NMS settings.
#[derive(Debug, Clone, Copy, Deserialize)]
pub struct NmsConfig {
    /// Suppress boxes overlapping a kept one by more than this IoU.
    pub iou: f64,
    /// Drop scores at or below this.
    pub score_threshold: f64,
    /// Keep at most this many detections per image.
    pub top_k: usize,
    /// Suppress within each class (true) or across classes.
    pub per_class: bool,
}

/// Output names of anchor-based detectors.
#[derive(Debug, Clone, Deserialize)]
pub struct AnchorOutputs {
    /// (1, N, C) scores tensor.
    pub scores: String,
    /// (1, N, 4) box deltas tensor.
    pub boxes: String,
}

/// The `decoding` section of a model card.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Decoding {
    /// RetinaNet: sigmoid scores over anchors.
    Retinanet {
        /// Output names.
        outputs: AnchorOutputs,
        /// Anchor levels.
        anchors: Vec<AnchorLevel>,
        /// Box coder.
        box_coder: BoxCoder,
        /// NMS.
        nms: NmsConfig,
    },
    /// SSD: softmax scores with a background column.
    Ssd {
        /// Output names.
        outputs: AnchorOutputs,
        /// Index of the background column.
        background_class: usize,
        /// Anchor levels.
        anchors: Vec<AnchorLevel>,
        /// Box coder.
        box_coder: BoxCoder,
        /// NMS.
        nms: NmsConfig,
    },
    /// YOLO grid heads.
    Yolo {
        /// Heads.
        heads: Vec<YoloHead>,
        /// Upper clamp of tw and th (default 10).
        #[serde(default = "default_wh_clamp")]
        wh_clamp: f64,
        /// NMS.
        nms: NmsConfig,
    },
}

fn default_wh_clamp() -> f64 {
    10.0
}

impl Decoding {
    /// The card's NMS settings.
    pub fn nms(&self) -> &NmsConfig {
        match self {
            Decoding::Retinanet { nms, .. }
            | Decoding::Ssd { nms, .. }
            | Decoding::Yolo { nms, .. } => nms,
        }
    }
}

/// A decoded detection, in image pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Class index (without the background).
    pub class: usize,
    /// Score.
    pub score: f64,
    /// `[x0, y0, x1, y1]`.
    pub bbox: [f64; 4],
}

/// The anchors of a card, in the order the network emits them.
pub fn anchors(levels: &[AnchorLevel]) -> Vec<[f64; 4]> {
    let mut out = Vec::new();
    for lv in levels {
        let [fh, fw] = lv.feature_size;
        for y in 0..fh {
            let cy = (y as f64 + lv.offset) * lv.stride[0];
            for x in 0..fw {
                let cx = (x as f64 + lv.offset) * lv.stride[1];
                for b in &lv.boxes {
                    out.push([b[0] + cx, b[1] + cy, b[2] + cx, b[3] + cy]);
                }
            }
        }
    }
    out
}

/// torchvision's `BoxCoder.decode_single` for one anchor.
pub fn decode_box(d: &[f32], a: &[f64; 4], c: &BoxCoder) -> [f64; 4] {
    let (w, h) = (a[2] - a[0], a[3] - a[1]);
    let (cx, cy) = (a[0] + 0.5 * w, a[1] + 0.5 * h);
    let dx = d[0] as f64 / c.weights[0];
    let dy = d[1] as f64 / c.weights[1];
    let dw = (d[2] as f64 / c.weights[2]).min(c.dwh_clamp);
    let dh = (d[3] as f64 / c.weights[3]).min(c.dwh_clamp);
    let (pcx, pcy) = (dx * w + cx, dy * h + cy);
    let (pw, ph) = (libm::exp(dw) * w, libm::exp(dh) * h);
    [
        pcx - 0.5 * pw,
        pcy - 0.5 * ph,
        pcx + 0.5 * pw,
        pcy + 0.5 * ph,
    ]
}

fn sigmoid(v: f64) -> f64 {
    1.0 / (1.0 + libm::exp(-v))
}

/// IoU of two boxes (continuous coordinates).
pub fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    crate::metrics::iou(a, b)
}

/// Greedy NMS: candidates sorted by score (ties: lower index first); each kept box removes
/// the later ones of its class (or all, when not per class) that overlap it by more than
/// `cfg.iou`; at most `cfg.top_k` are kept, highest score first.
pub fn nms(mut cands: Vec<Detection>, cfg: &NmsConfig) -> Vec<Detection> {
    cands.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    let mut removed = vec![false; cands.len()];
    for i in 0..cands.len() {
        if removed[i] {
            continue;
        }
        let d = cands[i];
        kept.push(d);
        for j in i + 1..cands.len() {
            if !removed[j]
                && (!cfg.per_class || cands[j].class == d.class)
                && iou(&d.bbox, &cands[j].bbox) > cfg.iou
            {
                removed[j] = true;
            }
        }
    }
    // per-class suppression then a global top-k by score, as the evaluation script does
    kept.truncate(cfg.top_k);
    kept
}

/// A named output tensor: shape and f32 data.
pub struct Output<'a> {
    /// Tensor name.
    pub name: &'a str,
    /// Shape.
    pub shape: &'a [usize],
    /// Row-major data.
    pub data: &'a [f32],
}

fn find<'a>(outs: &'a [Output<'a>], name: &str) -> Result<&'a Output<'a>, DecodeError> {
    outs.iter()
        .find(|o| o.name == name)
        .ok_or_else(|| DecodeError::Invalid(format!("the model has no output {name:?}")))
}

/// Decodes the outputs of one image. `input` is the network input (width, height), `image`
/// the original image (width, height); `classes` the number of classes (without background).
pub fn decode(
    dec: &Decoding,
    outs: &[Output<'_>],
    classes: usize,
    input: (f64, f64),
    image: (f64, f64),
) -> Result<Vec<Detection>, DecodeError> {
    let (sx, sy) = (image.0 / input.0, image.1 / input.1);
    let mut cands = Vec::new();
    let nms_cfg = match dec {
        Decoding::Retinanet {
            outputs,
            anchors: lv,
            box_coder,
            nms,
        }
        | Decoding::Ssd {
            outputs,
            anchors: lv,
            box_coder,
            nms,
            ..
        } => {
            let a = anchors(lv);
            let s = find(outs, &outputs.scores)?;
            let b = find(outs, &outputs.boxes)?;
            let bg = match dec {
                Decoding::Ssd {
                    background_class, ..
                } => Some(*background_class),
                _ => None,
            };
            let width = classes + usize::from(bg.is_some());
            if s.data.len() != a.len() * width || b.data.len() != a.len() * 4 {
                return Err(DecodeError::Invalid(format!(
                    "{} anchors × {width} scores and × 4 deltas expected, the outputs have {} and {}",
                    a.len(),
                    s.data.len(),
                    b.data.len()
                )));
            }
            for (i, anc) in a.iter().enumerate() {
                let row = &s.data[i * width..(i + 1) * width];
                let probs: Vec<f64> = match bg {
                    None => row.iter().map(|&v| sigmoid(v as f64)).collect(),
                    Some(bgc) => {
                        let m = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) as f64;
                        let e: Vec<f64> = row.iter().map(|&v| libm::exp(v as f64 - m)).collect();
                        let z: f64 = e.iter().sum();
                        e.iter()
                            .enumerate()
                            .filter(|(k, _)| *k != bgc)
                            .map(|(_, v)| v / z)
                            .collect()
                    }
                };
                let mut boxed = None;
                for (c, &p) in probs.iter().enumerate() {
                    if p > nms.score_threshold {
                        let bb = *boxed.get_or_insert_with(|| {
                            decode_box(&b.data[i * 4..i * 4 + 4], anc, box_coder)
                        });
                        cands.push(Detection {
                            class: c,
                            score: p,
                            bbox: bb,
                        });
                    }
                }
            }
            nms
        }
        Decoding::Yolo {
            heads,
            wh_clamp,
            nms,
        } => {
            for h in heads {
                let t = find(outs, &h.output)?;
                let na = h.anchors.len();
                if t.shape.len() != 4 || t.shape[1] != na * (5 + classes) {
                    return Err(DecodeError::Invalid(format!(
                        "head {:?}: expected (1, {}, G, G), got {:?}",
                        h.output,
                        na * (5 + classes),
                        t.shape
                    )));
                }
                let (gh, gw) = (t.shape[2], t.shape[3]);
                let at = |ch: usize, y: usize, x: usize| t.data[(ch * gh + y) * gw + x] as f64;
                for (a, [aw, ah]) in h.anchors.iter().enumerate() {
                    let base = a * (5 + classes);
                    for y in 0..gh {
                        for x in 0..gw {
                            let obj = sigmoid(at(base + 4, y, x));
                            let mut boxed = None;
                            for c in 0..classes {
                                let p = obj * sigmoid(at(base + 5 + c, y, x));
                                if p > nms.score_threshold {
                                    let bb = *boxed.get_or_insert_with(|| {
                                        let cx = (sigmoid(at(base, y, x)) + x as f64) * h.stride;
                                        let cy =
                                            (sigmoid(at(base + 1, y, x)) + y as f64) * h.stride;
                                        let w = libm::exp(at(base + 2, y, x).min(*wh_clamp)) * aw;
                                        let hh = libm::exp(at(base + 3, y, x).min(*wh_clamp)) * ah;
                                        [cx - w / 2.0, cy - hh / 2.0, cx + w / 2.0, cy + hh / 2.0]
                                    });
                                    cands.push(Detection {
                                        class: c,
                                        score: p,
                                        bbox: bb,
                                    });
                                }
                            }
                        }
                    }
                }
            }
            nms
        }
    };
    for d in &mut cands {
        d.bbox = [
            (d.bbox[0] * sx).clamp(0.0, image.0),
            (d.bbox[1] * sy).clamp(0.0, image.1),
            (d.bbox[2] * sx).clamp(0.0, image.0),
            (d.bbox[3] * sy).clamp(0.0, image.1),
        ];
    }
    Ok(nms(cands, nms_cfg))
}
