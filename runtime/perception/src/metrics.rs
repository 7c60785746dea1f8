//! Pascal VOC detection metrics (thesis §3.2.5): annotation and detection readers, IoU ≥
//! threshold matching, all-point average precision, and the totals the thesis reports.
//!
//! Matching follows the VOC devkit without its +1 pixel: detections of a class are taken
//! highest score first (ties in input order); each takes the ground truth of its class and
//! image with the highest IoU. It is a true positive if that IoU reaches the threshold and
//! the ground truth is not yet taken, a false positive otherwise; one whose best match is a
//! `difficult` ground truth (above the threshold) counts neither way. AP is the area under
//! the precision envelope at every recall step (all-point interpolation); mAP averages the
//! classes that have ground truth. Totals (precision, recall, F1, tp, fp, fn) are summed over
//! classes, over every detection given.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// A metrics input problem, naming the file (and line) at fault.
#[derive(Debug, Error)]
pub enum MetricsError {
    /// A file could not be read.
    #[error("cannot read {path}: {reason}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        reason: String,
    },
    /// A file is malformed.
    #[error("{path}{}: {reason}", line.map(|l| format!(":{l}")).unwrap_or_default())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// 1-based line, where one applies.
        line: Option<usize>,
        /// What is wrong.
        reason: String,
    },
}

fn malformed(path: &Path, line: Option<usize>, reason: impl Into<String>) -> MetricsError {
    MetricsError::Malformed {
        path: path.to_path_buf(),
        line,
        reason: reason.into(),
    }
}

/// A ground-truth box.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Class name.
    pub label: String,
    /// `[xmin, ymin, xmax, ymax]`, pixels.
    pub bbox: [f64; 4],
    /// The VOC `difficult` flag.
    pub difficult: bool,
}

/// A detection.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// Class name.
    pub label: String,
    /// Confidence.
    pub score: f64,
    /// `[xmin, ymin, xmax, ymax]`, pixels.
    pub bbox: [f64; 4],
}

fn child<'a, 'i>(n: roxmltree::Node<'a, 'i>, tag: &str) -> Option<roxmltree::Node<'a, 'i>> {
    n.children().find(|c| c.has_tag_name(tag))
}

fn read(path: &Path) -> Result<String, MetricsError> {
    std::fs::read_to_string(path).map_err(|e| MetricsError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

fn check_box(b: [f64; 4], path: &Path, line: Option<usize>) -> Result<[f64; 4], MetricsError> {
    if b.iter().any(|v| !v.is_finite()) || b[2] < b[0] || b[3] < b[1] {
        return Err(malformed(
            path,
            line,
            format!("{b:?} is not a box (need xmin ≤ xmax, ymin ≤ ymax)"),
        ));
    }
    Ok(b)
}

/// Reads a Pascal VOC annotation file.
pub fn read_voc(path: &Path) -> Result<Vec<GroundTruth>, MetricsError> {
    parse_voc(&read(path)?, path)
}

/// Parses the text of a Pascal VOC annotation file; `path` names it in errors.
pub fn parse_voc(text: &str, path: &Path) -> Result<Vec<GroundTruth>, MetricsError> {
    let doc = roxmltree::Document::parse(text)
        .map_err(|e| malformed(path, Some(e.pos().row as usize), e.to_string()))?;
    let root = doc.root_element();
    if root.tag_name().name() != "annotation" {
        return Err(malformed(
            path,
            None,
            format!(
                "root element is <{}>, not <annotation>",
                root.tag_name().name()
            ),
        ));
    }
    let mut out = Vec::new();
    for obj in root.children().filter(|n| n.has_tag_name("object")) {
        let line = Some(doc.text_pos_at(obj.range().start).row as usize);
        let label = child(obj, "name")
            .and_then(|n| n.text())
            .map(|t| t.trim().to_string())
            .filter(|t| !t.is_empty())
            .ok_or_else(|| malformed(path, line, "<object> without a <name>"))?;
        let difficult = match child(obj, "difficult")
            .and_then(|n| n.text())
            .map(str::trim)
        {
            None | Some("0") | Some("") => false,
            Some("1") => true,
            Some(other) => {
                return Err(malformed(
                    path,
                    line,
                    format!("<difficult> is {other:?}, not 0 or 1"),
                ));
            }
        };
        let bb = child(obj, "bndbox")
            .ok_or_else(|| malformed(path, line, "<object> without a <bndbox>"))?;
        let mut b = [0f64; 4];
        for (i, tag) in ["xmin", "ymin", "xmax", "ymax"].iter().enumerate() {
            let t = child(bb, tag)
                .and_then(|n| n.text())
                .map(str::trim)
                .unwrap_or("");
            b[i] = t
                .parse()
                .map_err(|_| malformed(path, line, format!("<{tag}> is {t:?}, not a number")))?;
        }
        out.push(GroundTruth {
            label,
            bbox: check_box(b, path, line)?,
            difficult,
        });
    }
    Ok(out)
}

/// Reads a detection file: one `label score xmin ymin xmax ymax` per line (blank lines
/// allowed; the label may not contain spaces).
pub fn read_detections(path: &Path) -> Result<Vec<Detection>, MetricsError> {
    let text = read(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let n = Some(i + 1);
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.is_empty() {
            continue;
        }
        if f.len() != 6 {
            return Err(malformed(
                path,
                n,
                format!(
                    "expected `label score xmin ymin xmax ymax`, got {} fields",
                    f.len()
                ),
            ));
        }
        let num = |k: usize, what: &str| {
            f[k].parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| malformed(path, n, format!("{what} {:?} is not a number", f[k])))
        };
        let score = num(1, "score")?;
        let b = [
            num(2, "xmin")?,
            num(3, "ymin")?,
            num(4, "xmax")?,
            num(5, "ymax")?,
        ];
        out.push(Detection {
            label: f[0].to_string(),
            score,
            bbox: check_box(b, path, n)?,
        });
    }
    Ok(out)
}

/// Intersection over union on continuous coordinates.
pub fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// One class's results.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassReport {
    /// All-point AP.
    pub ap: f64,
    /// tp / (tp + fp).
    pub precision: f64,
    /// tp / (tp + fn).
    pub recall: f64,
    /// True positives.
    pub tp: usize,
    /// False positives.
    pub fp: usize,
    /// Non-difficult ground truths not found.
    pub fn_: usize,
    /// Non-difficult ground truths.
    pub positives: usize,
    /// Precision–recall curve, one point per counted detection (score descending).
    pub curve: Vec<(f64, f64)>,
}

/// The whole evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// Mean AP over the classes with ground truth.
    pub map: f64,
    /// Total precision.
    pub precision: f64,
    /// Total recall.
    pub recall: f64,
    /// Total F1.
    pub f1: f64,
    /// Per class, sorted by name.
    pub classes: BTreeMap<String, ClassReport>,
}

/// Per detection of one class: (score, image, index) matched into (score, tp?, counted?).
fn match_class(
    images: &[(&[GroundTruth], &[Detection])],
    label: &str,
    thr: f64,
) -> (Vec<(f64, bool)>, usize) {
    let mut dets: Vec<(f64, usize, &[f64; 4])> = Vec::new();
    let mut positives = 0;
    for (i, (gts, ds)) in images.iter().enumerate() {
        positives += gts
            .iter()
            .filter(|g| g.label == label && !g.difficult)
            .count();
        for d in ds.iter().filter(|d| d.label == label) {
            dets.push((d.score, i, &d.bbox));
        }
    }
    // highest score first; the sort is stable, so ties keep the input order
    dets.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut taken: Vec<Vec<bool>> = images.iter().map(|(g, _)| vec![false; g.len()]).collect();
    let mut out = Vec::with_capacity(dets.len());
    for (score, img, bb) in dets {
        let gts = images[img].0;
        let mut best = (-1.0f64, usize::MAX);
        for (j, g) in gts.iter().enumerate() {
            if g.label == label {
                let o = iou(bb, &g.bbox);
                if o > best.0 {
                    best = (o, j);
                }
            }
        }
        if best.1 != usize::MAX && best.0 >= thr {
            let g = &gts[best.1];
            if g.difficult {
                continue; // neither way
            }
            if !taken[img][best.1] {
                taken[img][best.1] = true;
                out.push((score, true));
                continue;
            }
        }
        out.push((score, false));
    }
    (out, positives)
}

/// Every label of the ground truth and the detections, sorted, once each.
fn labels<'a>(images: &[(&'a [GroundTruth], &'a [Detection])]) -> Vec<&'a str> {
    let mut labels: Vec<&str> = images
        .iter()
        .flat_map(|(g, d)| {
            g.iter()
                .map(|x| x.label.as_str())
                .chain(d.iter().map(|x| x.label.as_str()))
        })
        .collect();
    labels.sort_unstable();
    labels.dedup();
    labels
}

/// All-point interpolated AP of a precision–recall sequence.
pub fn average_precision(curve: &[(f64, f64)]) -> f64 {
    // curve: (recall, precision) in detection order
    let mut mrec = vec![0.0];
    let mut mpre = vec![0.0];
    for &(r, p) in curve {
        mrec.push(r);
        mpre.push(p);
    }
    mrec.push(1.0);
    mpre.push(0.0);
    for i in (0..mpre.len() - 1).rev() {
        mpre[i] = mpre[i].max(mpre[i + 1]);
    }
    (1..mrec.len())
        .filter(|&i| mrec[i] != mrec[i - 1])
        .map(|i| (mrec[i] - mrec[i - 1]) * mpre[i])
        .sum()
}

/// Evaluates detections against ground truth, image by image.
pub fn evaluate(images: &[(&[GroundTruth], &[Detection])], iou_threshold: f64) -> Report {
    let labels = labels(images);
    let mut classes = BTreeMap::new();
    let (mut tp_all, mut fp_all, mut fn_all) = (0, 0, 0);
    let mut aps = Vec::new();
    for label in labels {
        let (m, positives) = match_class(images, label, iou_threshold);
        let (mut tp, mut fp) = (0usize, 0usize);
        let mut curve = Vec::with_capacity(m.len());
        for &(_, hit) in &m {
            if hit {
                tp += 1;
            } else {
                fp += 1;
            }
            let r = if positives > 0 {
                tp as f64 / positives as f64
            } else {
                0.0
            };
            curve.push((r, tp as f64 / (tp + fp) as f64));
        }
        let ap = if positives > 0 {
            average_precision(&curve)
        } else {
            0.0
        };
        if positives > 0 {
            aps.push(ap);
        }
        let fn_ = positives - tp;
        tp_all += tp;
        fp_all += fp;
        fn_all += fn_;
        classes.insert(
            label.to_string(),
            ClassReport {
                ap,
                precision: ratio(tp, tp + fp),
                recall: ratio(tp, tp + fn_),
                tp,
                fp,
                fn_,
                positives,
                curve,
            },
        );
    }
    let precision = ratio(tp_all, tp_all + fp_all);
    let recall = ratio(tp_all, tp_all + fn_all);
    Report {
        map: if aps.is_empty() {
            0.0
        } else {
            aps.iter().sum::<f64>() / aps.len() as f64
        },
        precision,
        recall,
        f1: if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        },
        classes,
    }
}

/// 11-point interpolated AP (VOC 2007): the mean over recall levels 0, 0.1, …, 1 of the
/// highest precision at a recall at least that level.
pub fn average_precision_11(curve: &[(f64, f64)]) -> f64 {
    (0..=10)
        .map(|k| {
            let r = k as f64 / 10.0;
            curve
                .iter()
                .filter(|(rec, _)| *rec >= r - 1e-12)
                .map(|&(_, p)| p)
                .fold(0.0, f64::max)
        })
        .sum::<f64>()
        / 11.0
}

/// Totals at one confidence threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    /// Detections with a score at least this are kept.
    pub threshold: f64,
    /// Total precision.
    pub precision: f64,
    /// Total recall.
    pub recall: f64,
    /// Total F1.
    pub f1: f64,
    /// True positives.
    pub tp: usize,
    /// False positives.
    pub fp: usize,
    /// Ground truths missed.
    pub fn_: usize,
}

/// Every counted detection of every class as (score, true positive?), and the number of
/// non-difficult ground truths.
fn matched_rows(
    images: &[(&[GroundTruth], &[Detection])],
    iou_threshold: f64,
) -> (Vec<(f64, bool)>, usize) {
    let labels = labels(images);
    let mut rows: Vec<(f64, bool)> = Vec::new();
    let mut positives = 0;
    for label in labels {
        let (m, p) = match_class(images, label, iou_threshold);
        rows.extend(m);
        positives += p;
    }
    (rows, positives)
}

fn point(rows: &[(f64, bool)], positives: usize, threshold: f64) -> SweepPoint {
    let (tp, n) = rows
        .iter()
        .filter(|r| r.0 >= threshold)
        .fold((0, 0), |(tp, n), r| (tp + usize::from(r.1), n + 1));
    let fp = n - tp;
    let fn_ = positives - tp;
    let precision = ratio(tp, tp + fp);
    let recall = ratio(tp, tp + fn_);
    let f1 = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    SweepPoint {
        threshold,
        precision,
        recall,
        f1,
        tp,
        fp,
        fn_,
    }
}

/// Totals over the detections with a score of at least `threshold`.
pub fn at_threshold(
    images: &[(&[GroundTruth], &[Detection])],
    iou_threshold: f64,
    threshold: f64,
) -> SweepPoint {
    let (rows, positives) = matched_rows(images, iou_threshold);
    point(&rows, positives, threshold)
}

/// The thesis' confidence sweep: totals at every threshold 0, 0.01, …, 1 (detections with a
/// score ≥ the threshold kept; matching is greedy by score, so it does not change with
/// the threshold). Returns every point and the index of the first F1 maximum.
pub fn confidence_sweep(
    images: &[(&[GroundTruth], &[Detection])],
    iou_threshold: f64,
) -> (Vec<SweepPoint>, usize) {
    let (rows, positives) = matched_rows(images, iou_threshold);
    let points: Vec<SweepPoint> = (0..=100)
        .map(|t| point(&rows, positives, t as f64 / 100.0))
        .collect();
    let best = points
        .iter()
        .enumerate()
        .fold(0, |b, (i, p)| if p.f1 > points[b].f1 { i } else { b });
    (points, best)
}

/// Classification results from a confusion matrix (`confusion[truth][predicted]`).
#[derive(Debug, Clone, PartialEq)]
pub struct Classification {
    /// Correct / all.
    pub accuracy: f64,
    /// Mean per-class recall over the classes present.
    pub balanced_accuracy: f64,
    /// Mean per-class F1 over all classes.
    pub macro_f1: f64,
    /// The matrix itself.
    pub confusion: Vec<Vec<usize>>,
}

/// Accuracy, balanced accuracy and macro F1 of a confusion matrix.
pub fn classification(confusion: Vec<Vec<usize>>) -> Classification {
    let k = confusion.len();
    let total: usize = confusion.iter().flatten().sum();
    let correct: usize = (0..k).map(|i| confusion[i][i]).sum();
    let mut recalls = Vec::new();
    let mut f1s = Vec::new();
    for c in 0..k {
        let tp = confusion[c][c];
        let actual: usize = confusion[c].iter().sum();
        let predicted: usize = (0..k).map(|r| confusion[r][c]).sum();
        if actual > 0 {
            recalls.push(tp as f64 / actual as f64);
        }
        let p = ratio(tp, predicted);
        let r = ratio(tp, actual);
        f1s.push(if p + r > 0.0 {
            2.0 * p * r / (p + r)
        } else {
            0.0
        });
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    Classification {
        accuracy: ratio(correct, total),
        balanced_accuracy: mean(&recalls),
        macro_f1: mean(&f1s),
        confusion,
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

/// One image: its name (the annotation's file stem), ground truth and detections.
pub type Image = (String, Vec<GroundTruth>, Vec<Detection>);

/// Reads `annotations/*.xml` and the matching `detections/<stem>.txt` (absent: no
/// detections). A detection file with no annotation is an error.
pub fn load_dirs(detections: &Path, annotations: &Path) -> Result<Vec<Image>, MetricsError> {
    let list = |dir: &Path, ext: &str| -> Result<Vec<PathBuf>, MetricsError> {
        let rd = std::fs::read_dir(dir).map_err(|e| MetricsError::Io {
            path: dir.to_path_buf(),
            reason: e.to_string(),
        })?;
        let mut v: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == ext))
            .collect();
        v.sort();
        Ok(v)
    };
    let xmls = list(annotations, "xml")?;
    if xmls.is_empty() {
        return Err(malformed(annotations, None, "no .xml annotation files"));
    }
    let stems: std::collections::BTreeSet<String> = xmls
        .iter()
        .map(|p| {
            p.file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    for t in list(detections, "txt")? {
        let stem = t
            .file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        if !stems.contains(&stem) {
            return Err(malformed(
                &t,
                None,
                format!("no annotation {stem}.xml for this detection file"),
            ));
        }
    }
    let mut out = Vec::new();
    for x in xmls {
        let stem = x
            .file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        let gts = read_voc(&x)?;
        let txt = detections.join(format!("{stem}.txt"));
        let dets = if txt.exists() {
            read_detections(&txt)?
        } else {
            Vec::new()
        };
        out.push((stem, gts, dets));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt(label: &str, b: [f64; 4], difficult: bool) -> GroundTruth {
        GroundTruth {
            label: label.into(),
            bbox: b,
            difficult,
        }
    }
    fn det(label: &str, s: f64, b: [f64; 4]) -> Detection {
        Detection {
            label: label.into(),
            score: s,
            bbox: b,
        }
    }

    #[test]
    fn eleven_point_ap_and_the_confidence_sweep() {
        // Two positives; detections: hit (0.9), miss (0.6), hit (0.3).
        // Curve: (0.5, 1), (0.5, 0.5), (1, 2/3). 11-point: recall ≤ 0.5 → 1 (6 levels),
        // 0.6..1.0 → 2/3 (5 levels): (6 + 10/3) / 11.
        let curve = [(0.5, 1.0), (0.5, 0.5), (1.0, 2.0 / 3.0)];
        assert!((average_precision_11(&curve) - (6.0 + 10.0 / 3.0) / 11.0).abs() < 1e-12);
        let g = vec![
            gt("a", [0.0, 0.0, 10.0, 10.0], false),
            gt("a", [20.0, 20.0, 30.0, 30.0], false),
        ];
        let d = vec![
            det("a", 0.9, [0.0, 0.0, 10.0, 10.0]),
            det("a", 0.6, [40.0, 40.0, 50.0, 50.0]),
            det("a", 0.3, [20.0, 20.0, 30.0, 30.0]),
        ];
        let (points, best) = confidence_sweep(&[(&g, &d)], 0.5);
        assert_eq!(points.len(), 101);
        // Thresholds ≤ 0.30 keep all three: P 2/3, R 1, F1 0.8; up to 0.60: P 1/2, R 1/2;
        // up to 0.90: P 1, R 1/2, F1 2/3. The first maximum is at 0.
        assert_eq!(best, 0);
        assert!((points[30].f1 - 0.8).abs() < 1e-12);
        assert_eq!((points[31].tp, points[31].fp, points[31].fn_), (1, 1, 1));
        assert!((points[61].precision - 1.0).abs() < 1e-12);
        assert_eq!(points[91].tp, 0);
    }

    #[test]
    fn classification_metrics_from_a_confusion_matrix() {
        // truth × predicted: class 0: 8 right, 2 wrong; class 1: 1 wrong, 9 right;
        // class 2 never occurs but is predicted once (from class 1's row).
        let c = classification(vec![vec![8, 2, 0], vec![0, 9, 1], vec![0, 0, 0]]);
        assert!((c.accuracy - 17.0 / 20.0).abs() < 1e-12);
        assert!((c.balanced_accuracy - (0.8 + 0.9) / 2.0).abs() < 1e-12);
        // F1: class 0: P 1, R 0.8 → 8/9; class 1: P 9/11, R 0.9 → 0.857142…; class 2: 0.
        let f1_1 = 2.0 * (9.0 / 11.0) * 0.9 / (9.0 / 11.0 + 0.9);
        assert!((c.macro_f1 - (8.0 / 9.0 + f1_1) / 3.0).abs() < 1e-12);
    }

    #[test]
    fn hand_worked_example() {
        // two images; class a: 3 positives (one found twice → one FP), one FP elsewhere;
        // the difficult box is hit once and ignored
        let g1 = vec![
            gt("a", [0.0, 0.0, 10.0, 10.0], false),
            gt("a", [20.0, 20.0, 30.0, 30.0], false),
            gt("a", [50.0, 50.0, 60.0, 60.0], true),
        ];
        let d1 = vec![
            det("a", 0.9, [0.0, 0.0, 10.0, 10.0]),
            det("a", 0.8, [1.0, 1.0, 10.0, 10.0]), // duplicate → FP
            det("a", 0.7, [50.0, 50.0, 60.0, 60.0]), // difficult → ignored
            det("a", 0.6, [70.0, 70.0, 80.0, 80.0]), // FP
        ];
        let g2 = vec![gt("a", [0.0, 0.0, 10.0, 10.0], false)];
        let d2 = vec![det("a", 0.5, [0.0, 0.0, 10.0, 11.0])];
        let r = evaluate(&[(&g1, &d1), (&g2, &d2)], 0.5);
        let a = &r.classes["a"];
        assert_eq!((a.tp, a.fp, a.fn_, a.positives), (2, 2, 1, 3));
        // sequence: TP (r 1/3, p 1), FP (1/3, 1/2), FP (1/3, 1/3), TP (2/3, 1/2)
        // all-point AP = 1/3·1 + 1/3·1/2 = 0.5
        assert!((a.ap - 0.5).abs() < 1e-12, "{}", a.ap);
        assert!((r.precision - 0.5).abs() < 1e-12 && (r.recall - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn iou_is_continuous() {
        assert!((iou(&[0.0, 0.0, 2.0, 2.0], &[1.0, 1.0, 3.0, 3.0]) - 1.0 / 7.0).abs() < 1e-12);
        assert_eq!(iou(&[0.0, 0.0, 1.0, 1.0], &[1.0, 0.0, 2.0, 1.0]), 0.0);
    }
}
