//! Streamlining against qonnx's executor.
//!
//! `tests/python/qonnx_cases.py networks` builds QONNX networks in the shapes Brevitas
//! exports for FINN — CNV-style stacks at 1/1, 2/2 and 4/3 bits (8-bit unsigned input
//! quantiser, quantised weights per output channel, BatchNorm with negative scales on
//! some channels, signed narrow or bipolar activations, a max pool, Gemm heads with
//! `transB`), a ReLU stack (padded convolutions with biases, unsigned 4-bit
//! activations, a MatMul head with a float bias) and a MobileNet-style stack (depthwise and
//! pointwise convolutions, Brevitas' truncating average pool, a quantised ReLU on the
//! logits) and a residual block (a fork into a convolution branch and a skip, joined by an
//! add of two quantisers on one scale) — and records qonnx's outputs on 16
//! random images each, one at a time (batch 1, as a FINN accelerator streams them). For
//! every network:
//!
//! * Trellis' import runs to qonnx's logits (to 4 ulps of the peak: onnxruntime sums the
//!   float head in its own order) with the same class for every image;
//! * the streamlining passes leave only multi-thresholds, products of integers with
//!   integer weights, pools, reshapes and the float tail of the logits;
//! * the streamlined graph gives qonnx's logits of the original model to within the
//!   re-association of the tail's one float product (4 ulps of the peak) and the same
//!   class for every image — a single quantised value that differed inside would move a
//!   logit by a whole activation step times a weight, far beyond that;
//! * written as FINN-ONNX and executed by qonnx, the streamlined graph gives Trellis'
//!   streamlined outputs bit for bit (integer products are exact in any summation order).
//!
//! The IR before and after each pass on the 1/1- and 2/2-bit CNVs (the first shows
//! `bipolar-to-xnor` at work), on the MobileNet-style stack and on the residual block (the
//! scale moved past the fork and the join, the transposes past the join) is an insta
//! snapshot (the book's Streamlining chapter shows the 2/2-bit one).

use std::path::Path;
use trellis_frontend::{ImportOptions, load_file};
use trellis_ir::{Graph, Op, Tensor};
use trellis_onnx::export::{ExportOptions, export};
use trellis_passes::{NoObserver, PassManager, PassObserver};
use trellis_tests::{qonnx_cases, read_npy, same_bits};

fn argmax(row: &[f32]) -> usize {
    (0..row.len())
        .max_by(|&a, &b| row[a].total_cmp(&row[b]).then(b.cmp(&a)))
        .unwrap()
}

/// Records the printed IR after every pass.
struct Record(String);

impl PassObserver for Record {
    fn after(&mut self, pass: &str, g: &Graph) {
        self.0 += &format!("// after {pass}\n{}\n", trellis_ir::print(g));
    }
}

/// The images of a `[images, 1, …]` array, each `[1, …]`.
fn images(x: &Tensor) -> Vec<Tensor> {
    let per = x.numel() / x.shape[0];
    let v = x.as_f32().unwrap();
    v.chunks(per)
        .map(|c| Tensor::from_f32(x.shape[1..].to_vec(), c.to_vec()))
        .collect()
}

/// The graph run on every image, the outputs stacked as qonnx_cases.py stacks them.
fn run_images(g: &Graph, x: &Tensor) -> Tensor {
    let mut v = Vec::new();
    let mut shape = vec![x.shape[0]];
    for xi in images(x) {
        let y = trellis_interp::run(g, &[xi]).unwrap().remove(0);
        if shape.len() == 1 {
            shape.extend(y.shape.iter().copied());
        }
        v.extend_from_slice(y.as_f32().unwrap());
    }
    Tensor::from_f32(shape, v)
}

/// `got` equals qonnx's logits `want` to 4 ulps of the peak (the float tail's one product
/// rounds in another order) and gives every image the same class.
fn close(name: &str, what: &str, got: &Tensor, want: &Tensor) {
    let (gv, wv) = (got.as_f32().unwrap(), want.as_f32().unwrap());
    let peak = wv.iter().fold(0f32, |m, v| m.max(v.abs()));
    let tol = 4.0 * f32::EPSILON * peak;
    for (i, (a, b)) in gv.iter().zip(wv).enumerate() {
        assert!(
            (a - b).abs() <= tol,
            "{name}: {what}'s logit {i}: {a} vs qonnx {b} (tolerance {tol:e})"
        );
    }
    let classes = *want.shape.last().unwrap();
    for (r, (a, b)) in gv.chunks(classes).zip(wv.chunks(classes)).enumerate() {
        assert_eq!(
            argmax(a),
            argmax(b),
            "{name}: {what} changes image {r}'s class"
        );
    }
}

fn import(dir: &Path, name: &str) -> Graph {
    let mut g = load_file(&dir.join(format!("{name}.onnx")), &ImportOptions::default())
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    trellis_passes::canonicalize()
        .run(&mut g, &mut NoObserver)
        .unwrap();
    g
}

#[test]
fn streamlined_networks_compute_what_qonnx_computes_on_the_originals() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("qonnx_networks");
    let _ = std::fs::remove_dir_all(&dir);
    qonnx_cases(&["networks", dir.to_str().unwrap()]);
    let names: Vec<String> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("networks.json")).unwrap()).unwrap();
    assert_eq!(names.len(), 6);
    let mut streamlined = Vec::new();
    for name in &names {
        let mut g = import(&dir, name);
        let x = read_npy(&dir.join(format!("{name}.in.npy")));
        let want = read_npy(&dir.join(format!("{name}.out.npy")));
        let before = run_images(&g, &x);
        close(name, "the import", &before, &want);
        let mut record = Record(String::new());
        PassManager::new(trellis_passes::streamline::streamline())
            .run(&mut g, &mut record)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        if ["cnv_w1a1", "cnv_w2a2", "mobilenet_w4a4", "resnet_w4a4"].contains(&name.as_str()) {
            insta::assert_snapshot!(format!("streamline_{name}"), record.0);
        }
        let mut kinds = std::collections::BTreeMap::new();
        for n in g.topo_order().unwrap() {
            let node = g.node(n);
            *kinds.entry(node.op.kind()).or_insert(0) += 1;
            match &node.op {
                Op::MatMul | Op::XnorPopcountMatMul => {
                    let w = g.value(node.inputs[1]);
                    assert!(
                        w.quant.is_some(),
                        "{name}: {} reads float weights",
                        node.name
                    );
                }
                Op::MultiThreshold(_)
                | Op::MaxPoolNhwc(_)
                | Op::Im2Col(_)
                | Op::Reshape { .. }
                | Op::Transpose { .. }
                | Op::Binary(_) => {}
                other => panic!(
                    "{name}: {} ({}) left after lowering",
                    node.name,
                    other.kind()
                ),
            }
        }
        let count = |k: &str| kinds.get(k).copied().unwrap_or(0);
        // one per convolution but a pointwise one (its MatMul reads the pixels): the CNVs'
        // three, the ReLU net's two, the MobileNet's first and depthwise ones plus its
        // average pool (a depthwise sum), the residual block's stem and two
        let im2col = if name == "relu_w4a4" { 2 } else { 3 };
        assert_eq!(count("Im2Col"), im2col, "{name}: {kinds:?}");
        // the residual join adds two integer streams; every other Binary is the float tail
        let joins = g
            .topo_order()
            .unwrap()
            .into_iter()
            .filter(|&n| {
                let node = g.node(n);
                node.op == Op::Binary(trellis_ir::BinaryOp::Add)
                    && node.inputs.iter().all(|&i| g.const_of(i).is_none())
            })
            .count();
        let want_joins = usize::from(name == "resnet_w4a4");
        assert_eq!(joins, want_joins, "{name}: {kinds:?}");
        // the layout transposes cancel but for the one after the input's threshold
        assert_eq!(count("Transpose"), 1, "{name}: {kinds:?}");
        // bipolar × bipolar products become XNOR-popcount (the first layer reads the 8-bit
        // input, so it stays a MatMul)
        let xnor = if name == "cnv_w1a1" { 4 } else { 0 };
        assert_eq!(count("XnorPopcountMatMul"), xnor, "{name}: {kinds:?}");
        let got = run_images(&g, &x);
        close(name, "the streamlined graph", &got, &want);
        let bytes = export(
            &g,
            &ExportOptions {
                opset: 13,
                finn_datatypes: true,
                ..Default::default()
            },
        )
        .unwrap();
        std::fs::write(dir.join(format!("{name}.streamlined.onnx")), bytes).unwrap();
        streamlined.push((name.clone(), got));
    }
    let ran: usize = qonnx_cases(&["run", dir.to_str().unwrap(), "streamlined"])
        .parse()
        .unwrap();
    assert_eq!(ran, names.len());
    for (name, ours) in streamlined {
        let theirs = read_npy(&dir.join(format!("{name}.streamlined.out.npy")));
        assert!(
            same_bits(&ours, &theirs),
            "{name}: qonnx executes the streamlined FINN-ONNX differently"
        );
    }
}
