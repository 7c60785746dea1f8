//! Random valid ONNX graphs, built from a stream of bytes (`arbitrary::Unstructured`), each
//! value's shape computed here by the ONNX specification's formulas, independently of
//! Trellis' shape inference.
//!
//! A graph starts from one or two float inputs (`[N, C, H, W]` or `[N, F]`) and grows by up
//! to 14 nodes, each reading values already made: element-wise unary and binary ops (with
//! broadcast constants), Clip, LeakyRelu, HardSigmoid, Elu, Conv (grouped, depthwise,
//! strided, dilated, padded), MaxPool and AveragePool, the global pools, BatchNorm, Concat,
//! Transpose, Softmax, Flatten, Gemm, MatMul, Reshape, Pad, ReduceMean/ReduceMax, Slice,
//! nearest Resize and Sum. Its outputs are the last value and sometimes another.
//!
//! [`RandomGraph::check`] is the property both the `random_graph` fuzz target and the
//! property tests assert: the model imports; every value has the generator's shape; the
//! interpreter's actual output of every node has the inferred shape; canonicalisation
//! verifies; export → import gives the same printed graph; one and two threads give the
//! same bits.

use arbitrary::{Result, Unstructured};
use prost::Message;
use std::collections::BTreeMap;
use trellis_onnx::pb;
use trellis_onnx::tensor::dt;
use trellis_passes::NoObserver;

/// The opset the generated models import.
const OPSET: i64 = 14;

/// A generated model and the shape of every value it names.
pub struct RandomGraph {
    /// The model.
    pub model: pb::ModelProto,
    /// The shape the ONNX specification gives each named value.
    pub shapes: BTreeMap<String, Vec<usize>>,
}

/// A value made so far.
#[derive(Clone)]
struct Val {
    name: String,
    shape: Vec<usize>,
}

fn attr_int(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn attr_float(name: &str, f: f32) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

fn attr_ints(name: &str, ints: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

fn attr_str(name: &str, s: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::String as i32,
        s: s.as_bytes().to_vec(),
        ..Default::default()
    }
}

fn value_info(name: &str, shape: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: dt::FLOAT,
                shape: Some(pb::TensorShapeProto {
                    dim: shape
                        .iter()
                        .map(|&d| Dimension {
                            value: Some(Value::DimValue(d as i64)),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The graph under construction.
struct Builder<'a, 'b> {
    u: &'a mut Unstructured<'b>,
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    vals: Vec<Val>,
    shapes: BTreeMap<String, Vec<usize>>,
    count: usize,
}

impl<'a, 'b> Builder<'a, 'b> {
    fn new(u: &'a mut Unstructured<'b>) -> Self {
        Builder {
            u,
            nodes: vec![],
            inits: vec![],
            vals: vec![],
            shapes: BTreeMap::new(),
            count: 0,
        }
    }

    /// The model of the nodes and initialisers made, at [`OPSET`].
    fn finish(
        self,
        name: &str,
        input: Vec<pb::ValueInfoProto>,
        output: Vec<pb::ValueInfoProto>,
    ) -> pb::ModelProto {
        pb::ModelProto {
            ir_version: 8,
            producer_name: "trellis-fuzz".into(),
            opset_import: vec![pb::OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            graph: Some(pb::GraphProto {
                name: name.into(),
                node: self.nodes,
                initializer: self.inits,
                input,
                output,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    fn fresh(&mut self, base: &str) -> String {
        self.count += 1;
        format!("{base}{}", self.count)
    }

    /// A float in [-2, 2) from one byte.
    fn float(&mut self) -> Result<f32> {
        Ok((self.u.arbitrary::<u8>()? as f32 - 128.0) / 64.0)
    }

    fn init_f32(&mut self, shape: &[usize], positive: bool) -> Result<String> {
        let n: usize = shape.iter().product();
        let mut data = Vec::with_capacity(n);
        for _ in 0..n {
            let f = self.float()?;
            data.push(if positive { f.abs() + 0.25 } else { f });
        }
        let name = self.fresh("w");
        self.inits.push(pb::TensorProto {
            name: name.clone(),
            dims: shape.iter().map(|&d| d as i64).collect(),
            data_type: dt::FLOAT,
            float_data: data,
            ..Default::default()
        });
        Ok(name)
    }

    fn init_i64(&mut self, data: &[i64]) -> String {
        let name = self.fresh("k");
        self.inits.push(pb::TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: dt::INT64,
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name
    }

    fn node(
        &mut self,
        op: &str,
        inputs: Vec<String>,
        attrs: Vec<pb::AttributeProto>,
        shape: Vec<usize>,
    ) -> Val {
        let out = self.fresh("v");
        let name = self.fresh("n");
        self.nodes.push(pb::NodeProto {
            op_type: op.into(),
            name,
            input: inputs,
            output: vec![out.clone()],
            attribute: attrs,
            ..Default::default()
        });
        self.shapes.insert(out.clone(), shape.clone());
        let v = Val { name: out, shape };
        self.vals.push(v.clone());
        v
    }

    fn pick(&mut self) -> Result<Val> {
        Ok(self.u.choose(&self.vals)?.clone())
    }

    fn small(&mut self, lo: usize, hi: usize) -> Result<usize> {
        self.u.int_in_range(lo..=hi)
    }

    /// One random node reading existing values; `false` if the chosen op does not fit
    /// the chosen value (nothing is added then).
    fn step(&mut self) -> Result<bool> {
        let x = self.pick()?;
        let s = x.shape.clone();
        let four = s.len() == 4;
        let kind = self.small(0, 19)?;
        match kind {
            0 => {
                let op = *self.u.choose(&[
                    "Relu",
                    "Sigmoid",
                    "Tanh",
                    "Abs",
                    "Neg",
                    "Softsign",
                    "HardSwish",
                    "Exp",
                    "Floor",
                    "Softplus",
                    "Sin",
                    "Erf",
                    "Identity",
                ])?;
                self.node(op, vec![x.name], vec![], s);
            }
            1 => {
                let (op, attrs) = match self.small(0, 2)? {
                    0 => (
                        "LeakyRelu",
                        vec![attr_float("alpha", self.float()?.abs() / 2.0)],
                    ),
                    1 => (
                        "HardSigmoid",
                        vec![
                            attr_float("alpha", self.float()?.abs() / 4.0 + 0.05),
                            attr_float("beta", 0.5),
                        ],
                    ),
                    _ => ("Elu", vec![attr_float("alpha", self.float()?.abs())]),
                };
                self.node(op, vec![x.name], attrs, s);
            }
            2 => {
                let lo = self.float()?;
                let hi = lo + self.float()?.abs();
                let a = self.init_f32(&[], false)?;
                let b = self.init_f32(&[], false)?;
                // the scalars' values are replaced by an ordered pair
                let n = self.inits.len();
                self.inits[n - 2].float_data = vec![lo];
                self.inits[n - 1].float_data = vec![hi];
                self.node("Clip", vec![x.name, a, b], vec![], s);
            }
            3..=5 => {
                let op = *self.u.choose(&["Add", "Sub", "Mul", "Max", "Min", "Div"])?;
                let same: Vec<Val> = self.vals.iter().filter(|v| v.shape == s).cloned().collect();
                let other = if self.u.arbitrary::<bool>()? && same.len() > 1 {
                    self.u.choose(&same)?.name.clone()
                } else {
                    let c = match (self.small(0, 2)?, four) {
                        (0, true) => vec![1, s[1], 1, 1],
                        (0, false) => vec![1, *s.last().expect("rank ≥ 2")],
                        (1, _) => vec![*s.last().expect("rank ≥ 2")],
                        _ => vec![],
                    };
                    self.init_f32(&c, op == "Div")?
                };
                let ins = if self.u.arbitrary::<bool>()? {
                    vec![x.name, other]
                } else {
                    vec![other, x.name]
                };
                self.node(op, ins, vec![], s);
            }
            6 if four => return self.conv(&x),
            7 if four => return self.pool(&x),
            8 if four => {
                let op = *self.u.choose(&["GlobalAveragePool", "GlobalMaxPool"])?;
                self.node(op, vec![x.name], vec![], vec![s[0], s[1], 1, 1]);
            }
            9 if four => {
                let c = s[1];
                let scale = self.init_f32(&[c], false)?;
                let bias = self.init_f32(&[c], false)?;
                let mean = self.init_f32(&[c], false)?;
                let var = self.init_f32(&[c], true)?;
                self.node(
                    "BatchNormalization",
                    vec![x.name, scale, bias, mean, var],
                    vec![attr_float("epsilon", 1e-3)],
                    s,
                );
            }
            10 => {
                let axis = 1;
                let fits: Vec<Val> = self
                    .vals
                    .iter()
                    .filter(|v| {
                        v.shape.len() == s.len()
                            && (0..s.len()).all(|a| a == axis || v.shape[a] == s[a])
                    })
                    .cloned()
                    .collect();
                let y = self.u.choose(&fits)?.clone();
                let mut out = s.clone();
                out[axis] += y.shape[axis];
                self.node(
                    "Concat",
                    vec![x.name, y.name],
                    vec![attr_int("axis", axis as i64)],
                    out,
                );
            }
            11 => {
                let mut perm: Vec<usize> = (0..s.len()).collect();
                for i in (1..perm.len()).rev() {
                    let j = self.small(0, i)?;
                    perm.swap(i, j);
                }
                let out = perm.iter().map(|&p| s[p]).collect();
                let perm: Vec<i64> = perm.iter().map(|&p| p as i64).collect();
                self.node(
                    "Transpose",
                    vec![x.name],
                    vec![attr_ints("perm", &perm)],
                    out,
                );
            }
            12 => {
                let r = s.len() as i64;
                let axis = self.u.int_in_range(-r..=r - 1)?;
                let op = *self.u.choose(&["Softmax", "LogSoftmax"])?;
                self.node(op, vec![x.name], vec![attr_int("axis", axis)], s);
            }
            13 => {
                let f = s[1..].iter().product();
                self.node(
                    "Flatten",
                    vec![x.name],
                    vec![attr_int("axis", 1)],
                    vec![s[0], f],
                );
            }
            14 if s.len() == 2 => {
                let (n, k) = (s[0], s[1]);
                let f = self.small(1, 8)?;
                if self.u.arbitrary::<bool>()? {
                    let trans_b = self.u.arbitrary::<bool>()?;
                    let w = if trans_b {
                        self.init_f32(&[f, k], false)?
                    } else {
                        self.init_f32(&[k, f], false)?
                    };
                    let mut ins = vec![x.name, w];
                    if self.u.arbitrary::<bool>()? {
                        ins.push(self.init_f32(&[f], false)?);
                    }
                    self.node(
                        "Gemm",
                        ins,
                        vec![attr_int("transB", trans_b as i64)],
                        vec![n, f],
                    );
                } else {
                    let w = self.init_f32(&[k, f], false)?;
                    self.node("MatMul", vec![x.name, w], vec![], vec![n, f]);
                }
            }
            15 => {
                let out = if four {
                    vec![s[0], s[2], s[3], s[1]]
                } else {
                    vec![s[0], s[1..].iter().product(), 1, 1]
                };
                let target: Vec<i64> = out.iter().map(|&d| d as i64).collect();
                let t = self.init_i64(&target);
                self.node("Reshape", vec![x.name, t], vec![], out);
            }
            16 if four => {
                let p: Vec<usize> = (0..4).map(|_| self.small(0, 2)).collect::<Result<_>>()?;
                let pads = [
                    0,
                    0,
                    p[0] as i64,
                    p[1] as i64,
                    0,
                    0,
                    p[2] as i64,
                    p[3] as i64,
                ];
                let t = self.init_i64(&pads);
                let v = self.init_f32(&[], false)?;
                let out = vec![s[0], s[1], s[2] + p[0] + p[2], s[3] + p[1] + p[3]];
                self.node(
                    "Pad",
                    vec![x.name, t, v],
                    vec![attr_str("mode", "constant")],
                    out,
                );
            }
            17 => {
                let axes: Vec<usize> = if four && self.u.arbitrary::<bool>()? {
                    vec![2, 3]
                } else {
                    vec![1]
                };
                // keeping the reduced axes unless dropping them leaves rank 2 or more
                let keep = s.len() - axes.len() < 2 || self.u.arbitrary::<bool>()?;
                let out: Vec<usize> = (0..s.len())
                    .filter_map(|a| match (axes.contains(&a), keep) {
                        (true, true) => Some(1),
                        (true, false) => None,
                        (false, _) => Some(s[a]),
                    })
                    .collect();
                let axes: Vec<i64> = axes.iter().map(|&a| a as i64).collect();
                let op = *self.u.choose(&["ReduceMean", "ReduceMax"])?;
                self.node(
                    op,
                    vec![x.name],
                    vec![attr_ints("axes", &axes), attr_int("keepdims", keep as i64)],
                    out,
                );
            }
            18 => {
                let axis = self.small(1, s.len() - 1)?;
                let dim = s[axis];
                let start = self.small(0, dim - 1)?;
                let end = self.small(start + 1, dim)?;
                let step = self.small(1, 2)?;
                let out_dim = (end - start).div_ceil(step);
                let mut out = s.clone();
                out[axis] = out_dim;
                let ins = vec![
                    x.name,
                    self.init_i64(&[start as i64]),
                    self.init_i64(&[end as i64]),
                    self.init_i64(&[axis as i64]),
                    self.init_i64(&[step as i64]),
                ];
                self.node("Slice", ins, vec![], out);
            }
            19 if four && s[2] * s[3] <= 64 => {
                let scales = self.init_f32(&[4], false)?;
                let n = self.inits.len();
                self.inits[n - 1].float_data = vec![1.0, 1.0, 2.0, 2.0];
                self.node(
                    "Resize",
                    vec![x.name, String::new(), scales],
                    vec![
                        attr_str("mode", "nearest"),
                        attr_str("coordinate_transformation_mode", "asymmetric"),
                        attr_str("nearest_mode", "floor"),
                    ],
                    vec![s[0], s[1], s[2] * 2, s[3] * 2],
                );
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    fn conv(&mut self, x: &Val) -> Result<bool> {
        let s = &x.shape;
        let c = s[1];
        let depthwise = c > 1 && self.u.arbitrary::<bool>()?;
        let (group, m) = if depthwise {
            (c, c * self.small(1, 2)?)
        } else {
            (1, self.small(1, 8)?)
        };
        let k = [self.small(1, 3)?, self.small(1, 3)?];
        let stride = [self.small(1, 2)?, self.small(1, 2)?];
        let dil = [self.small(1, 2)?, self.small(1, 2)?];
        let mut pads = [0usize; 4];
        for (i, p) in pads.iter_mut().enumerate() {
            *p = self.small(0, k[i % 2] - 1)?;
        }
        let mut out = vec![s[0], m, 0, 0];
        for a in 0..2 {
            let span = dil[a] * (k[a] - 1) + 1;
            let padded = s[2 + a] + pads[a] + pads[a + 2];
            if padded < span {
                return Ok(false);
            }
            out[2 + a] = (padded - span) / stride[a] + 1;
        }
        let w = self.init_f32(&[m, c / group, k[0], k[1]], false)?;
        let mut ins = vec![x.name.clone(), w];
        if self.u.arbitrary::<bool>()? {
            ins.push(self.init_f32(&[m], false)?);
        }
        let i64s = |v: &[usize]| v.iter().map(|&d| d as i64).collect::<Vec<_>>();
        let attrs = vec![
            attr_ints("kernel_shape", &i64s(&k)),
            attr_ints("strides", &i64s(&stride)),
            attr_ints("dilations", &i64s(&dil)),
            attr_ints("pads", &i64s(&pads)),
            attr_int("group", group as i64),
        ];
        self.node("Conv", ins, attrs, out);
        Ok(true)
    }

    fn pool(&mut self, x: &Val) -> Result<bool> {
        let s = &x.shape;
        let k = [self.small(1, 3)?, self.small(1, 3)?];
        let stride = [self.small(1, 2)?, self.small(1, 2)?];
        let mut pads = [0usize; 4];
        for (i, p) in pads.iter_mut().enumerate() {
            *p = self.small(0, k[i % 2] - 1)?;
        }
        let mut out = vec![s[0], s[1], 0, 0];
        for a in 0..2 {
            let padded = s[2 + a] + pads[a] + pads[a + 2];
            if padded < k[a] {
                return Ok(false);
            }
            out[2 + a] = (padded - k[a]) / stride[a] + 1;
        }
        let i64s = |v: &[usize]| v.iter().map(|&d| d as i64).collect::<Vec<_>>();
        let mut attrs = vec![
            attr_ints("kernel_shape", &i64s(&k)),
            attr_ints("strides", &i64s(&stride)),
            attr_ints("pads", &i64s(&pads)),
        ];
        let op = if self.u.arbitrary::<bool>()? {
            "MaxPool"
        } else {
            attrs.push(attr_int(
                "count_include_pad",
                self.u.arbitrary::<bool>()? as i64,
            ));
            "AveragePool"
        };
        self.node(op, vec![x.name.clone()], attrs, out);
        Ok(true)
    }
}

impl RandomGraph {
    /// Builds a graph from `u`'s bytes (an exhausted `u` reads as zeros, so every byte
    /// string gives a graph).
    pub fn generate(u: &mut Unstructured<'_>) -> Result<RandomGraph> {
        let mut b = Builder::new(u);
        let mut inputs = vec![];
        for i in 0..b.small(1, 2)? {
            let shape = if b.u.arbitrary::<u8>()? < 200 {
                vec![
                    b.small(1, 2)?,
                    b.small(1, 6)?,
                    b.small(1, 9)?,
                    b.small(1, 9)?,
                ]
            } else {
                vec![b.small(1, 2)?, b.small(1, 16)?]
            };
            let name = format!("input{i}");
            inputs.push(value_info(&name, &shape));
            b.shapes.insert(name.clone(), shape.clone());
            b.vals.push(Val { name, shape });
        }
        let steps = b.small(1, 14)?;
        let mut made = 0;
        for _ in 0..steps * 3 {
            if made == steps {
                break;
            }
            if b.step()? {
                made += 1;
            }
        }
        if made == 0 {
            let x = b.vals[0].clone();
            b.node("Relu", vec![x.name], vec![], x.shape);
        }
        let last = b.vals.last().expect("a node was made").clone();
        let mut outputs = vec![value_info(&last.name, &last.shape)];
        let made_vals: Vec<Val> = b.vals[inputs.len()..b.vals.len() - 1].to_vec();
        if !made_vals.is_empty() && b.u.arbitrary::<bool>()? {
            let o = b.u.choose(&made_vals)?;
            outputs.push(value_info(&o.name, &o.shape));
        }
        let shapes = std::mem::take(&mut b.shapes);
        Ok(RandomGraph {
            model: b.finish("random", inputs, outputs),
            shapes,
        })
    }

    /// The model's bytes.
    pub fn bytes(&self) -> Vec<u8> {
        self.model.encode_to_vec()
    }

    /// Asserts the properties of the module documentation; panics naming the first that
    /// fails.
    pub fn check(&self) {
        let opts = trellis_frontend::ImportOptions::default();
        let g = trellis_frontend::load_bytes(&self.bytes(), None, &opts)
            .unwrap_or_else(|e| panic!("a valid random graph is refused: {e}"));
        for (_, v) in g.values() {
            if let Some(want) = self.shapes.get(&v.name) {
                assert_eq!(
                    &v.ty.shape, want,
                    "value {:?}: inferred shape differs from ONNX's",
                    v.name
                );
            }
        }
        let inputs = crate::inputs_for(&g, 3);
        trellis_interp::run_observed(&g, &inputs, &mut |id, t| {
            let v = g.value(id);
            assert_eq!(
                t.ty(),
                v.ty,
                "value {:?}: computed type differs from inferred",
                v.name
            );
        })
        .unwrap_or_else(|e| panic!("the interpreter refuses a valid random graph: {e}"));

        let mut c = g.clone();
        trellis_passes::canonicalize()
            .run(&mut c, &mut NoObserver)
            .unwrap_or_else(|e| panic!("canonicalisation fails: {e}"));
        let printed = trellis_ir::print(&c);
        let export = trellis_onnx::ExportOptions {
            opset: OPSET,
            ..Default::default()
        };
        let bytes =
            trellis_onnx::export(&c, &export).unwrap_or_else(|e| panic!("export fails: {e}"));
        let back = trellis_frontend::load_bytes(&bytes, None, &opts)
            .unwrap_or_else(|e| panic!("the exported graph does not import: {e}"));
        assert_eq!(
            trellis_ir::print(&back),
            printed,
            "export → import changed the graph"
        );

        let inputs = crate::inputs_for(&c, 5);
        let one = crate::run_on(&c, &inputs, 1).expect("runs at 1 thread");
        let two = crate::run_on(&c, &inputs, 2).expect("runs at 2 threads");
        assert!(
            crate::same_bits(&one, &two),
            "1 and 2 threads give different bits"
        );
    }
}

/// A small fixed network (input `[1, 3, 8, 8]`: Conv 3→4 3×3, ReLU, Conv 4→4 1×1, Add of
/// the two, MaxPool 2×2, Flatten, Gemm → 5), the graph `quantized.json` records apply to.
pub fn small_cnn() -> Vec<u8> {
    // A fixed byte stream is not needed: the network is written out directly.
    let mut u = Unstructured::new(&[]);
    let mut b = Builder::new(&mut u);
    let weights = |n: usize, seed: usize| -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7 + seed * 13) % 17) as f32 - 8.0) / 16.0)
            .collect()
    };
    let init = |b: &mut Builder, shape: &[usize], seed: usize| {
        let name = b.fresh("w");
        b.inits.push(pb::TensorProto {
            name: name.clone(),
            dims: shape.iter().map(|&d| d as i64).collect(),
            data_type: dt::FLOAT,
            float_data: weights(shape.iter().product(), seed),
            ..Default::default()
        });
        name
    };
    let conv_attrs = |k: i64, p: i64| {
        vec![
            attr_ints("kernel_shape", &[k, k]),
            attr_ints("pads", &[p, p, p, p]),
        ]
    };
    let w1 = init(&mut b, &[4, 3, 3, 3], 1);
    let b1 = init(&mut b, &[4], 2);
    let c1 = b.node(
        "Conv",
        vec!["x".into(), w1, b1],
        conv_attrs(3, 1),
        vec![1, 4, 8, 8],
    );
    let r1 = b.node("Relu", vec![c1.name], vec![], vec![1, 4, 8, 8]);
    let w2 = init(&mut b, &[4, 4, 1, 1], 3);
    let c2 = b.node(
        "Conv",
        vec![r1.name.clone(), w2],
        conv_attrs(1, 0),
        vec![1, 4, 8, 8],
    );
    let a = b.node("Add", vec![r1.name, c2.name], vec![], vec![1, 4, 8, 8]);
    let p = b.node(
        "MaxPool",
        vec![a.name],
        vec![
            attr_ints("kernel_shape", &[2, 2]),
            attr_ints("strides", &[2, 2]),
        ],
        vec![1, 4, 4, 4],
    );
    let f = b.node("Flatten", vec![p.name], vec![], vec![1, 64]);
    let wg = init(&mut b, &[5, 64], 4);
    let bg = init(&mut b, &[5], 5);
    let y = b.node(
        "Gemm",
        vec![f.name, wg, bg],
        vec![attr_int("transB", 1)],
        vec![1, 5],
    );
    b.finish(
        "small_cnn",
        vec![value_info("x", &[1, 3, 8, 8])],
        vec![value_info(&y.name, &y.shape)],
    )
    .encode_to_vec()
}
