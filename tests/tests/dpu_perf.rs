//! The DPU performance model against AMD's published frame rates: the standard networks
//! of the Vitis AI 2.5 model zoo, built layer for layer from their published definitions
//! (weights are zeros: the model reads shapes only), predicted on `zcu104` (2 × B4096 at
//! 300 MHz), `zcu102` (3 × B4096 at 281 MHz) and `kv260` (1 × B4096 at 300 MHz) and
//! compared with the zoo's multi-thread end-to-end throughput on those boards
//! (`model_zoo/README.md` of Vitis AI 2.5, "Performance on ZCU104", "… on ZCU102", "… on
//! Kria KV260 SOM"). Every row must lie within ±30 %;
//! the table is printed (`cargo test -p trellis-tests --test dpu_perf -- --nocapture`)
//! and recorded in the book's DPU chapter.

use std::collections::BTreeMap;
use trellis_backends::Profile;
use trellis_backends::dpu::partition::Partition;
use trellis_backends::dpu::perf;
use trellis_ir::{Conv, Gemm, Graph, Op, Pool, Tensor, TensorType, UnaryOp, ValueId};

struct Net {
    g: Graph,
    k: usize,
}

impl Net {
    fn new(name: &str, c: usize, h: usize, w: usize) -> (Net, ValueId) {
        let mut g = Graph::new(name);
        let x = g.add_input("x", TensorType::f32(vec![1, c, h, w]));
        (Net { g, k: 0 }, x)
    }

    fn name(&mut self, base: &str) -> String {
        self.k += 1;
        format!("{base}{}", self.k)
    }

    fn node(&mut self, base: &str, op: Op, inputs: Vec<ValueId>) -> ValueId {
        let n = self.name(base);
        self.g.add_node(n.clone(), op, inputs, vec![n]).unwrap().1[0]
    }

    fn channels(&self, x: ValueId) -> usize {
        self.g.value(x).ty.shape[1]
    }

    /// Convolution (+ bias) and an optional ReLU; `p` symmetric padding.
    fn conv(
        &mut self,
        x: ValueId,
        cout: usize,
        k: usize,
        s: usize,
        p: usize,
        group: usize,
        relu: bool,
    ) -> ValueId {
        let cin = self.channels(x);
        let wn = self.name("w");
        let w = self.g.add_const(
            wn,
            Tensor::from_f32(
                vec![cout, cin / group, k, k],
                vec![0.0; cout * cin / group * k * k],
            ),
        );
        let bn = self.name("b");
        let b = self
            .g
            .add_const(bn, Tensor::from_f32(vec![cout], vec![0.0; cout]));
        let op = Op::Conv(Conv {
            kernel: [k, k],
            strides: [s, s],
            pads: [p; 4],
            dilations: [1, 1],
            group,
        });
        let y = self.node("conv", op, vec![x, w, b]);
        if relu { self.relu(y) } else { y }
    }

    fn relu(&mut self, x: ValueId) -> ValueId {
        self.node("relu", Op::Unary(UnaryOp::Relu), vec![x])
    }

    fn relu6(&mut self, x: ValueId) -> ValueId {
        self.node("relu6", Op::Clip { min: 0.0, max: 6.0 }, vec![x])
    }

    fn leaky(&mut self, x: ValueId) -> ValueId {
        self.node(
            "leaky",
            Op::LeakyRelu {
                alpha: 26.0 / 256.0,
            },
            vec![x],
        )
    }

    fn pool(&mut self, x: ValueId, k: usize, s: usize, p: usize, ceil: bool) -> ValueId {
        let op = Op::MaxPool(Pool {
            kernel: [k, k],
            strides: [s, s],
            pads: [p; 4],
            dilations: [1, 1],
            ceil_mode: ceil,
        });
        self.node("pool", op, vec![x])
    }

    fn add(&mut self, a: ValueId, b: ValueId) -> ValueId {
        self.node("add", Op::Binary(trellis_ir::BinaryOp::Add), vec![a, b])
    }

    fn concat(&mut self, xs: Vec<ValueId>) -> ValueId {
        self.node("concat", Op::Concat { axis: 1 }, xs)
    }

    fn gap(&mut self, x: ValueId) -> ValueId {
        self.node("gap", Op::GlobalAveragePool, vec![x])
    }

    fn flatten(&mut self, x: ValueId) -> ValueId {
        let s = self.g.value(x).ty.shape.clone();
        let n: usize = s[1..].iter().product();
        self.node("flatten", Op::Reshape { shape: vec![1, n] }, vec![x])
    }

    fn fc(&mut self, x: ValueId, m: usize, relu: bool) -> ValueId {
        let k = self.g.value(x).ty.shape[1];
        let wn = self.name("fcw");
        let w = self
            .g
            .add_const(wn, Tensor::from_f32(vec![m, k], vec![0.0; m * k]));
        let op = Op::Gemm(Gemm {
            alpha: 1.0,
            beta: 1.0,
            trans_a: false,
            trans_b: true,
        });
        let y = self.node("fc", op, vec![x, w]);
        if relu { self.relu(y) } else { y }
    }

    fn upsample(&mut self, x: ValueId) -> ValueId {
        let s = self.g.value(x).ty.shape.clone();
        let op = Op::Resize(trellis_ir::Resize {
            mode: trellis_ir::ResizeMode::Nearest,
            coord: trellis_ir::CoordTransform::Asymmetric,
            nearest: trellis_ir::NearestMode::Floor,
            scales: vec![1.0, 1.0, 2.0, 2.0],
            out_shape: vec![s[0], s[1], 2 * s[2], 2 * s[3]],
        });
        self.node("up", op, vec![x])
    }

    fn out(mut self, y: ValueId) -> Graph {
        self.g.add_output(y);
        self.g
    }
}

fn vgg16() -> Graph {
    let (mut n, mut x) = Net::new("vgg16", 3, 224, 224);
    for (reps, c) in [(2, 64), (2, 128), (3, 256), (3, 512), (3, 512)] {
        for _ in 0..reps {
            x = n.conv(x, c, 3, 1, 1, 1, true);
        }
        x = n.pool(x, 2, 2, 0, false);
    }
    let x = n.flatten(x);
    let x = n.fc(x, 4096, true);
    let x = n.fc(x, 4096, true);
    let y = n.fc(x, 1000, false);
    n.out(y)
}

/// The ResNet-50 (v1.5: stride in the 3×3) stem and stages; returns C2 … C5.
fn resnet50_stages(n: &mut Net, x: ValueId) -> Vec<ValueId> {
    let x = n.conv(x, 64, 7, 2, 3, 1, true);
    let mut x = n.pool(x, 3, 2, 1, false);
    let mut stages = vec![];
    for (blocks, mid, stride) in [(3, 64, 1), (4, 128, 2), (6, 256, 2), (3, 512, 2)] {
        for b in 0..blocks {
            let s = if b == 0 { stride } else { 1 };
            let short = if b == 0 {
                n.conv(x, mid * 4, 1, s, 0, 1, false)
            } else {
                x
            };
            let y = n.conv(x, mid, 1, 1, 0, 1, true);
            let y = n.conv(y, mid, 3, s, 1, 1, true);
            let y = n.conv(y, mid * 4, 1, 1, 0, 1, false);
            let y = n.add(y, short);
            x = n.relu(y);
        }
        stages.push(x);
    }
    stages
}

fn resnet50() -> Graph {
    let (mut n, x) = Net::new("resnet50", 3, 224, 224);
    let c = resnet50_stages(&mut n, x);
    let x = n.gap(c[3]);
    let x = n.flatten(x);
    let y = n.fc(x, 1000, false);
    n.out(y)
}

fn mobilenet_v1() -> Graph {
    let (mut n, x) = Net::new("mobilenet_v1", 3, 224, 224);
    let mut x = n.conv(x, 32, 3, 2, 1, 1, true);
    for (c, s) in [
        (64, 1),
        (128, 2),
        (128, 1),
        (256, 2),
        (256, 1),
        (512, 2),
        (512, 1),
        (512, 1),
        (512, 1),
        (512, 1),
        (512, 1),
        (1024, 2),
        (1024, 1),
    ] {
        let cin = n.channels(x);
        x = n.conv(x, cin, 3, s, 1, cin, true);
        x = n.conv(x, c, 1, 1, 0, 1, true);
    }
    let x = n.gap(x);
    let x = n.flatten(x);
    let y = n.fc(x, 1001, false);
    n.out(y)
}

fn mobilenet_v2() -> Graph {
    let (mut n, x) = Net::new("mobilenet_v2", 3, 224, 224);
    let x = n.conv(x, 32, 3, 2, 1, 1, false);
    let mut x = n.relu6(x);
    for (t, c, reps, s) in [
        (1, 16, 1, 1),
        (6, 24, 2, 2),
        (6, 32, 3, 2),
        (6, 64, 4, 2),
        (6, 96, 3, 1),
        (6, 160, 3, 2),
        (6, 320, 1, 1),
    ] {
        for r in 0..reps {
            let stride = if r == 0 { s } else { 1 };
            let cin = n.channels(x);
            let mut y = x;
            if t != 1 {
                y = n.conv(y, cin * t, 1, 1, 0, 1, false);
                y = n.relu6(y);
            }
            let e = n.channels(y);
            y = n.conv(y, e, 3, stride, 1, e, false);
            y = n.relu6(y);
            y = n.conv(y, c, 1, 1, 0, 1, false);
            x = if stride == 1 && cin == c {
                n.add(y, x)
            } else {
                y
            };
        }
    }
    let x = n.conv(x, 1280, 1, 1, 0, 1, false);
    let x = n.relu6(x);
    let x = n.gap(x);
    let x = n.flatten(x);
    let y = n.fc(x, 1001, false);
    n.out(y)
}

/// YOLOv3 at 416×416 (Darknet-53 and the three heads, 20 VOC classes).
fn yolov3() -> Graph {
    let (mut n, x) = Net::new("yolov3", 3, 416, 416);
    let cbl = |n: &mut Net, x, c, k, s| {
        let p = if k == 3 { 1 } else { 0 };
        let y = n.conv(x, c, k, s, p, 1, false);
        n.leaky(y)
    };
    let mut x = cbl(&mut n, x, 32, 3, 1);
    let mut routes = vec![];
    for (c, reps) in [(64, 1), (128, 2), (256, 8), (512, 8), (1024, 4)] {
        x = cbl(&mut n, x, c, 3, 2);
        for _ in 0..reps {
            let y = cbl(&mut n, x, c / 2, 1, 1);
            let y = cbl(&mut n, y, c, 3, 1);
            x = n.add(x, y);
        }
        routes.push(x);
    }
    let outs = 3 * (5 + 20);
    let mut heads = vec![];
    let mut up: Option<ValueId> = None;
    for (i, c) in [(4usize, 512usize), (3, 256), (2, 128)] {
        let mut y = routes[i];
        if let Some(u) = up {
            y = n.concat(vec![u, y]);
        }
        for _ in 0..2 {
            y = cbl(&mut n, y, c, 1, 1);
            y = cbl(&mut n, y, c * 2, 3, 1);
        }
        y = cbl(&mut n, y, c, 1, 1);
        let h = cbl(&mut n, y, c * 2, 3, 1);
        heads.push(n.conv(h, outs, 1, 1, 0, 1, false));
        let t = cbl(&mut n, y, c / 2, 1, 1);
        up = Some(n.upsample(t));
    }
    let mut g = n.g;
    for h in heads {
        g.add_output(h);
    }
    g
}

/// RetinaNet with a ResNet-50 FPN (P3–P7, four 256-wide 3×3 layers per head, 9 anchors,
/// `classes` classes) at `size`×`size`, as the thesis ran it on VineSet; P6 from C5, P7
/// from ReLU(P6), so `legalize-dpu` duplicates P6.
fn retinanet_r50(size: usize, classes: usize) -> Graph {
    let (mut n, x) = Net::new("retinanet_r50_fpn", 3, size, size);
    let c = resnet50_stages(&mut n, x);
    let l5 = n.conv(c[3], 256, 1, 1, 0, 1, false);
    let l4 = n.conv(c[2], 256, 1, 1, 0, 1, false);
    let u5 = n.upsample(l5);
    let m4 = n.add(l4, u5);
    let l3 = n.conv(c[1], 256, 1, 1, 0, 1, false);
    let u4 = n.upsample(m4);
    let m3 = n.add(l3, u4);
    let p3 = n.conv(m3, 256, 3, 1, 1, 1, false);
    let p4 = n.conv(m4, 256, 3, 1, 1, 1, false);
    let p5 = n.conv(l5, 256, 3, 1, 1, 1, false);
    let p6 = n.conv(c[3], 256, 3, 2, 1, 1, false);
    let r6 = n.relu(p6);
    let p7 = n.conv(r6, 256, 3, 2, 1, 1, false);
    let mut outs = vec![];
    for p in [p3, p4, p5, p6, p7] {
        for k in [9 * classes, 9 * 4] {
            let mut y = p;
            for _ in 0..4 {
                y = n.conv(y, 256, 3, 1, 1, 1, true);
            }
            outs.push(n.conv(y, k, 3, 1, 1, 1, false));
        }
    }
    let mut g = n.g;
    for o in outs {
        g.add_output(o);
    }
    use trellis_passes::Pass;
    let dup = trellis_passes::legalize_dpu::LegalizeDpu {
        keep_float: Default::default(),
        duplicate: true,
        rules: Default::default(),
    };
    assert!(dup.run(&mut g).unwrap(), "P6 is duplicated");
    g
}

/// The thesis ran its RetinaNet ResNet-50 FPN at ~25 FPS on the ZCU104's two cores
/// without stating the input size: the model's frame rate at the sizes such a network is
/// run at, and the size at which it predicts 25 FPS (printed; the book discusses it).
#[test]
fn the_thesis_retinanet_on_the_zcu104() {
    println!("| RetinaNet R50-FPN input | GOPs | predicted FPS on zcu104 | bound by |");
    println!("|---|---|---|---|");
    let mut last = f64::INFINITY;
    for size in [320, 384, 448, 512, 640] {
        let g = retinanet_r50(size, 4);
        let p = predict(&g, "zcu104");
        let gops = 2.0 * trellis_ir::graph_cost(&g).macs as f64 / 1e9;
        println!(
            "| {size}x{size} | {gops:.1} | {:.1} | {} |",
            p.fps, p.bound_by
        );
        assert!(p.fps < last, "larger inputs are slower");
        last = p.fps;
    }
}

fn board(name: &str) -> trellis_backends::dpu::DpuProfile {
    match trellis_backends::boards::find(name).unwrap().profile {
        Profile::Dpu(p) => p,
        _ => panic!("{name} is not a DPU board"),
    }
}

fn predict(g: &Graph, board_name: &str) -> perf::Performance {
    let p = board(board_name);
    let part = Partition::of(g, &p.rules(), &BTreeMap::new()).unwrap();
    assert_eq!(part.dpu_subgraphs, 1, "{}: {}", g.name, part.render());
    perf::predict(g, &part, &p).unwrap()
}

/// (network, builder, GOPs as the zoo names it, multi-thread FPS on ZCU104, ZCU102, KV260)
type Row = (&'static str, fn() -> Graph, &'static str, f64, f64, f64);

const PUBLISHED: &[Row] = &[
    (
        "tf_mlperf_resnet50_imagenet_224_224_8.19G",
        resnet50,
        "8.19",
        157.65,
        173.51,
        88.69,
    ),
    (
        "tf_vgg16_imagenet_224_224_30.96G",
        vgg16,
        "30.96",
        37.10,
        40.94,
        21.72,
    ),
    (
        "tf_mobilenetv1_1.0_imagenet_224_224_1.14G",
        mobilenet_v1,
        "1.14",
        783.96,
        951.00,
        425.57,
    ),
    (
        "tf_mobilenetv2_1.0_imagenet_224_224_602M",
        mobilenet_v2,
        "0.602",
        609.18,
        707.03,
        336.82,
    ),
    (
        "tf_yolov3_voc_416_416_65.63G",
        yolov3,
        "65.63",
        28.82,
        35.12,
        14.86,
    ),
];

#[test]
fn the_dpu_model_predicts_the_published_frame_rates_within_30_percent() {
    println!("| network | GOPs | board | published FPS | predicted FPS | error | bound by |");
    println!("|---|---|---|---|---|---|---|");
    let mut worst: f64 = 0.0;
    for &(name, build, gops, zcu104, zcu102, kv260) in PUBLISHED {
        let g = build();
        let macs = trellis_ir::graph_cost(&g).macs as f64;
        let ours = 2.0 * macs / 1e9;
        let theirs: f64 = gops.parse().unwrap();
        assert!(
            (ours / theirs - 1.0).abs() < 0.08,
            "{name}: the built network has {ours:.2} GOPs, the zoo's {theirs}"
        );
        for (b, published) in [("zcu104", zcu104), ("zcu102", zcu102), ("kv260", kv260)] {
            let p = predict(&g, b);
            let err = p.fps / published - 1.0;
            worst = worst.max(err.abs());
            println!(
                "| {name} | {ours:.2} | {b} | {published:.1} | {:.1} | {:+.0} % | {} |",
                p.fps,
                err * 100.0,
                p.bound_by
            );
        }
    }
    assert!(
        worst <= 0.30,
        "worst error {:.0} % (table above)",
        worst * 100.0
    );
}
