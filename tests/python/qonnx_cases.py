"""QONNX conformance cases for Trellis, executed by qonnx's own executor.

Usage:
  qonnx_cases.py make OUT     writes OUT/<case>.onnx, OUT/<case>.in.npy, OUT/<case>.out.npy
                              and OUT/cases.json (the case names)
  qonnx_cases.py networks OUT
                              writes the streamlining networks (three CNVs, a ReLU net,
                              a MobileNet-style net, a residual block): OUT/<net>.onnx, .in.npy,
                              .out.npy and OUT/networks.json
  qonnx_cases.py run DIR [TAG]
                              executes every DIR/<case>.<TAG>.onnx (a model Trellis wrote;
                              TAG defaults to "trellis") on DIR/<case>.in.npy, writing
                              DIR/<case>.<TAG>.out.npy
  qonnx_cases.py exec MODEL.onnx OUT IN.npy...
                              executes MODEL on each input, writing OUT/<k>.npy

`make` also writes models Trellis must refuse (OUT/refused.json: case → a phrase of the
error). It builds every QONNX node form Trellis imports (Quant/IntQuant with each rounding mode,
signedness, narrow range, 1-, 2-, 4- and 8-bit widths, per-channel scales and a zero point;
BipolarQuant; Trunc v1 and v2; MultiThreshold in NCHW, NHWC, NC and rank-3 without a layout,
per-channel and global thresholds, scale and bias) plus a small Brevitas-style network, with
inputs chosen to land on rounding ties, and records what
`qonnx.core.onnx_exec.execute_onnx` (qonnx 1.0.0) returns. `run` lets the test execute a
model Trellis wrote (its QONNX export) with the same executor.

"""

import json
import os
import sys

import numpy as np
from onnx import TensorProto as TP
from onnx import helper as oh
from onnx import numpy_helper
from qonnx.core.modelwrapper import ModelWrapper
from qonnx.core.onnx_exec import execute_onnx
from qonnx.transformation.infer_shapes import InferShapes

import qonnx.core.onnx_exec as _exec

# qonnx runs each standard node in onnxruntime inside a model from onnx.helper.make_model,
# which onnx 1.23 stamps with IR version 14; onnxruntime 1.31 reads up to 13. The node
# models get IR version 8 (onnx 1.13's, enough for every opset used here); nothing else
# about the execution changes.
_make = _exec.qonnx_make_model
_exec.qonnx_make_model = lambda graph, **kw: _make(graph, ir_version=8, **kw)

QONNX = "qonnx.custom_op.general"
ROUNDINGS = ["ROUND", "HALF_EVEN", "CEIL", "FLOOR", "UP", "DOWN", "HALF_UP", "HALF_DOWN"]


def execute(model, x):
    """qonnx's output for input x; for x of one rank more than the model's input, the
    outputs of each x[k], stacked (the streamlining networks run one image at a time, as a
    FINN accelerator does: qonnx's Im2Col assumes a batch of one)."""
    m = ModelWrapper(model).transform(InferShapes())
    name = m.graph.input[0].name
    rank = len(m.get_tensor_shape(name))
    if x.ndim == rank + 1:
        return np.stack([execute(model, xk) for xk in x])
    out = execute_onnx(m, {name: x})
    return np.asarray(out[m.graph.output[0].name], dtype=np.float32)


def model(nodes, x_shape, y_shape, inits, domain=QONNX, domain_opset=1):
    x = oh.make_tensor_value_info("x", TP.FLOAT, list(x_shape))
    y = oh.make_tensor_value_info("y", TP.FLOAT, list(y_shape))
    tensors = [numpy_helper.from_array(np.asarray(v, dtype=np.float32), k) for k, v in inits.items()]
    g = oh.make_graph(nodes, "case", [x], [y], initializer=tensors)
    return oh.make_model(
        g,
        ir_version=8,
        opset_imports=[oh.make_opsetid("", 13), oh.make_opsetid(domain, domain_opset)],
    )


def ties(rng, shape, step):
    """Values on a half-step grid (every rounding tie) plus a few random reals and extremes."""
    n = int(np.prod(shape))
    v = rng.integers(-40, 41, size=n).astype(np.float32) * np.float32(step / 2)
    v[: n // 4] = rng.normal(0, 8 * step, size=n // 4).astype(np.float32)
    v[0], v[1], v[2] = 1e6, -1e6, 0.0
    return v.reshape(shape)


def quant_cases(rng):
    cases = {}
    shape = (1, 3, 4, 5)
    for bits in (1, 2, 4, 8):
        for signed in (0, 1):
            for narrow in (0, 1):
                for mode in ROUNDINGS:
                    if bits == 1 and narrow:
                        continue
                    name = f"quant_b{bits}_s{signed}_n{narrow}_{mode.lower()}"
                    node = oh.make_node(
                        "Quant", ["x", "s", "z", "b"], ["y"], domain=QONNX,
                        signed=signed, narrow=narrow, rounding_mode=mode,
                    )
                    inits = {"s": 0.25, "z": 0.0, "b": float(bits)}
                    cases[name] = (model([node], shape, shape, inits), ties(rng, shape, 0.25))
    # per-channel scale, a zero point, IntQuant spelling, Brevitas' old domain name
    s = np.array([0.5, 0.125, 0.3], dtype=np.float32).reshape(1, 3, 1, 1)
    node = oh.make_node("IntQuant", ["x", "s", "z", "b"], ["y"], domain=QONNX,
                        signed=0, narrow=0, rounding_mode="ROUND")
    cases["intquant_per_channel_zero_point"] = (
        model([node], shape, shape, {"s": s, "z": 3.0, "b": 4.0}), ties(rng, shape, 0.125))
    node = oh.make_node("Quant", ["x", "s", "z", "b"], ["y"], domain="onnx.brevitas",
                        signed=1, narrow=1, rounding_mode="ROUND")
    cases["quant_brevitas_domain"] = (
        model([node], shape, shape, {"s": 0.1, "z": 0.0, "b": 3.0}, domain="onnx.brevitas"),
        ties(rng, shape, 0.1))
    node = oh.make_node("BipolarQuant", ["x", "s"], ["y"], domain=QONNX)
    cases["bipolar_quant"] = (model([node], shape, shape, {"s": s}), ties(rng, shape, 0.5))
    return cases


def trunc_cases(rng):
    cases = {}
    shape = (1, 2, 3, 3)
    for mode in ROUNDINGS:
        node = oh.make_node("Trunc", ["x", "s", "z", "ib", "ob"], ["y"], domain=QONNX,
                            rounding_mode=mode)
        inits = {"s": 0.0625, "z": 0.0, "ib": 8.0, "ob": 4.0}
        cases[f"trunc_v1_{mode.lower()}"] = (model([node], shape, shape, inits),
                                             ties(rng, shape, 0.0625))
        node = oh.make_node("Trunc", ["x", "s", "z", "ib", "os", "ob"], ["y"], domain=QONNX,
                            rounding_mode=mode, signed=1, narrow=0)
        inits = {"s": 0.0625, "z": 0.0, "ib": 8.0, "os": 0.5, "ob": 4.0}
        cases[f"trunc_v2_{mode.lower()}"] = (
            model([node], shape, shape, inits, domain_opset=2), ties(rng, shape, 0.0625))
    node = oh.make_node("Trunc", ["x", "s", "z", "ib", "os", "ob"], ["y"], domain=QONNX,
                        rounding_mode="FLOOR", signed=0, narrow=1)
    inits = {"s": 0.25, "z": 2.0, "ib": 8.0, "os": 1.0, "ob": 3.0}
    cases["trunc_v2_unsigned_narrow_zero_point"] = (
        model([node], shape, shape, inits, domain_opset=2), ties(rng, shape, 0.25))
    return cases


def thresholds(rng, c, n):
    t = np.sort(rng.integers(-12, 13, size=(c, n)).astype(np.float32) / 2, axis=1)
    return t


def multithreshold_cases(rng):
    cases = {}
    forms = [
        ("nchw", (1, 3, 4, 4), 3, {"data_layout": "NCHW"}),
        ("nhwc", (1, 4, 4, 3), 3, {"data_layout": "NHWC"}),
        ("nc", (2, 6), 6, {"data_layout": "NC"}),
        ("rank3_guess", (1, 5, 3), 3, {}),
        ("global", (1, 3, 4, 4), 1, {"data_layout": "NCHW"}),
    ]
    for tag, shape, c, layout in forms:
        for out, scale, bias in (("UINT3", 1.0, 0.0), ("INT4", 0.5, -3.5), ("BIPOLAR", 2.0, -1.0)):
            n = {"UINT3": 7, "INT4": 15, "BIPOLAR": 1}[out]
            node = oh.make_node("MultiThreshold", ["x", "t"], ["y"], domain=QONNX,
                                out_dtype=out, out_scale=scale, out_bias=bias, **layout)
            x = rng.integers(-14, 15, size=shape).astype(np.float32) / 2
            cases[f"multithreshold_{tag}_{out.lower()}"] = (
                model([node], shape, shape, {"t": thresholds(rng, c, n)}), x)
    return cases


def annotate(m, name, dtype):
    """Annotates tensor `name` with a FINN data type (qonnx's Im2Col reads its input's)."""
    ta = m.graph.quantization_annotation.add()
    ta.tensor_name = name
    kv = ta.quant_parameter_tensor_names.add()
    kv.key, kv.value = "finn_datatype", dtype
    return m


def lowering_cases(rng):
    """The ops FINN's convolution lowering writes: Im2Col (NHWC; strides, pads, dilations,
    a pad value), MaxPoolNHWC, XnorPopcountMatMul, and the standard TopK."""
    cases = {}
    forms = [
        ("k3", [3, 3], [1, 1], [0, 0, 0, 0], [1, 1], 0),
        ("k3_s2_pad", [3, 3], [2, 2], [1, 1, 1, 1], [1, 1], 0),
        ("k2x3_asym_pad_value", [2, 3], [1, 2], [0, 1, 2, 0], [1, 1], -1),
        ("k3_dilated", [3, 3], [1, 1], [2, 2, 2, 2], [2, 2], 0),
        ("k1", [1, 1], [1, 1], [0, 0, 0, 0], [1, 1], 0),
    ]
    for tag, k, st, pad, dil, pv in forms:
        shape = (1, 7, 6, 3)  # qonnx's Im2Col handles a batch of one (FINN's form)
        x = rng.integers(-8, 8, size=shape).astype(np.float32)
        node = oh.make_node("Im2Col", ["x"], ["y"], domain=QONNX, kernel_size=k, stride=st,
                            pad_amount=pad, dilations=dil, pad_value=pv,
                            input_shape="(%d,%d,%d,%d)" % shape)
        oh_ = (shape[1] + pad[0] + pad[2] - dil[0] * (k[0] - 1) - 1) // st[0] + 1
        ow_ = (shape[2] + pad[1] + pad[3] - dil[1] * (k[1] - 1) - 1) // st[1] + 1
        out = (shape[0], oh_, ow_, k[0] * k[1] * shape[3])
        cases[f"im2col_{tag}"] = (annotate(model([node], shape, out, {}), "x", "INT4"), x)
    shape = (1, 6, 7, 4)
    for tag, k, st, pad in [("k2", [2, 2], [2, 2], [0, 0, 0, 0]), ("k3_pad", [3, 3], [2, 2], [1, 1, 1, 1])]:
        node = oh.make_node("MaxPoolNHWC", ["x"], ["y"], domain=QONNX, kernel_shape=k,
                            strides=st, pads=pad)
        oh_ = (shape[1] + pad[0] + pad[2] - k[0]) // st[0] + 1
        ow_ = (shape[2] + pad[1] + pad[3] - k[1]) // st[1] + 1
        cases[f"maxpool_nhwc_{tag}"] = (
            model([node], shape, (1, oh_, ow_, 4), {}), rng.normal(0, 3, shape).astype(np.float32))
    node = oh.make_node("XnorPopcountMatMul", ["x", "w"], ["y"], domain=QONNX)
    w = rng.integers(0, 2, size=(12, 5)).astype(np.float32)
    cases["xnor_popcount"] = (
        model([node], (3, 12), (3, 5), {"w": w}), rng.integers(0, 2, size=(3, 12)).astype(np.float32))
    for tag, k, largest in (("top1", 1, 1), ("top3_smallest", 3, 0)):
        node = oh.make_node("TopK", ["x", "k"], ["y", "i"], axis=-1, largest=largest)
        m = model([node], (4, 9), (4, k), {})
        m.graph.initializer.append(numpy_helper.from_array(np.array([k], dtype=np.int64), "k"))
        # ties: integer values repeat
        cases[f"topk_{tag}"] = (m, rng.integers(-3, 4, size=(4, 9)).astype(np.float32))
    return cases


def network_case(rng):
    """A Brevitas-style export: 8-bit input quantiser, Quant weights per output channel,
    BatchNorm, ReLU and a 4-bit unsigned activation quantiser, max pool, a bipolar layer and
    a quantised fully connected layer."""
    nodes = [
        oh.make_node("Quant", ["x", "in_s", "zero", "b8"], ["xq"], domain=QONNX,
                     signed=0, narrow=0, rounding_mode="ROUND"),
        oh.make_node("Quant", ["w1", "w1_s", "zero", "b4"], ["w1q"], domain=QONNX,
                     signed=1, narrow=1, rounding_mode="ROUND"),
        oh.make_node("Conv", ["xq", "w1q"], ["c1"], kernel_shape=[3, 3], pads=[0, 0, 0, 0]),
        oh.make_node("BatchNormalization", ["c1", "g", "beta", "mu", "var"], ["bn1"]),
        oh.make_node("Relu", ["bn1"], ["r1"]),
        oh.make_node("Quant", ["r1", "a_s", "zero", "b4"], ["a1"], domain=QONNX,
                     signed=0, narrow=0, rounding_mode="ROUND"),
        oh.make_node("MaxPool", ["a1"], ["p1"], kernel_shape=[2, 2], strides=[2, 2]),
        oh.make_node("BipolarQuant", ["w2", "one"], ["w2q"], domain=QONNX),
        oh.make_node("Conv", ["p1", "w2q"], ["c2"], kernel_shape=[1, 1]),
        oh.make_node("BipolarQuant", ["c2", "one"], ["a2"], domain=QONNX),
        oh.make_node("Flatten", ["a2"], ["f"]),
        oh.make_node("Quant", ["w3", "w3_s", "zero", "b2"], ["w3q"], domain=QONNX,
                     signed=1, narrow=0, rounding_mode="ROUND"),
        oh.make_node("MatMul", ["f", "w3q"], ["y"]),
    ]
    c1, c2 = 6, 8
    inits = {
        "in_s": 1.0 / 255, "zero": 0.0, "b8": 8.0, "b4": 4.0, "b2": 2.0, "one": 1.0,
        "w1": rng.normal(0, 0.3, (c1, 3, 3, 3)),
        "w1_s": rng.uniform(0.05, 0.1, (c1, 1, 1, 1)),
        "g": rng.uniform(0.5, 1.5, c1), "beta": rng.normal(0, 0.2, c1),
        "mu": rng.normal(0, 0.2, c1), "var": rng.uniform(0.5, 2.0, c1),
        "a_s": 0.125,
        "w2": rng.normal(0, 1, (c2, c1, 1, 1)),
        "w3": rng.normal(0, 1, (c2 * 3 * 3, 5)),
        "w3_s": 0.5,
    }
    x = rng.uniform(0, 1, (1, 3, 8, 8)).astype(np.float32)
    return {"network_cnv_style": (model(nodes, (1, 3, 8, 8), (1, 5), inits), x)}


def bad_cases():
    """Models Trellis must refuse, each with a phrase its error must contain."""
    shape = (1, 2, 2, 2)
    q = lambda **a: oh.make_node("Quant", ["x", "s", "z", "b"], ["y"], domain=QONNX, **a)
    inits = {"s": 0.5, "z": 0.0, "b": 4.0}
    mt = lambda **a: oh.make_node("MultiThreshold", ["x", "t"], ["y"], domain=QONNX, **a)
    t = {"t": np.zeros((2, 3))}
    return {
        "bad_rounding": (model([q(signed=1, narrow=0, rounding_mode="STOCHASTIC")], shape, shape, inits),
                         "rounding_mode \"STOCHASTIC\""),
        "bad_missing_narrow": (model([q(signed=1)], shape, shape, inits), "attribute narrow is required"),
        "bad_signed_value": (model([q(signed=3, narrow=0)], shape, shape, inits), "signed is 3"),
        "bad_width": (model([q(signed=1, narrow=0)], shape, shape, {"s": 0.5, "z": 0.0, "b": [4.0, 2.0]}),
                      "bit width (input 3) must be one number"),
        "bad_width_value": (model([q(signed=1, narrow=0)], shape, shape, {"s": 0.5, "z": 0.0, "b": 40.0}),
                            "bit width 40 (input 3) is not a whole number of bits"),
        "bad_out_dtype": (model([mt(out_dtype="TERNARY", data_layout="NCHW")], shape, shape, t),
                          "out_dtype \"TERNARY\""),
        "bad_layout": (model([mt(out_dtype="UINT2", data_layout="NC")], shape, shape, t),
                       "data_layout \"NC\" has 2 letters"),
        "bad_threshold_channels": (model([mt(out_dtype="UINT2", data_layout="NCHW")], shape, shape,
                                         {"t": np.zeros((3, 3))}), "thresholds f32[3,3] give 3 channels"),
        "bad_op": (model([oh.make_node("FloatQuant", ["x", "t"], ["y"], domain=QONNX)],
                         shape, shape, t), "Supported ops of that domain: BipolarQuant"),
        "bad_domain": (model([oh.make_node("Quant", ["x", "s", "z", "b"], ["y"], domain="acme.ops",
                                           signed=1, narrow=0)], shape, shape, inits, domain="acme.ops"),
                       "Trellis reads the default domain and the QONNX/FINN domains"),
    }


def make(out):
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(0)
    cases = {}
    for part in (quant_cases, trunc_cases, multithreshold_cases, lowering_cases, network_case):
        cases.update(part(rng))
    for name, (m, x) in cases.items():
        with open(os.path.join(out, f"{name}.onnx"), "wb") as f:
            f.write(m.SerializeToString())
        np.save(os.path.join(out, f"{name}.in.npy"), x)
        np.save(os.path.join(out, f"{name}.out.npy"), execute(m, x))
    with open(os.path.join(out, "cases.json"), "w") as f:
        json.dump(sorted(cases), f)
    refused = {}
    for name, (m, phrase) in bad_cases().items():
        with open(os.path.join(out, f"{name}.onnx"), "wb") as f:
            f.write(m.SerializeToString())
        refused[name] = phrase
    with open(os.path.join(out, "refused.json"), "w") as f:
        json.dump(refused, f, indent=1, sort_keys=True)
    print(len(cases))


def run(folder, tag="trellis"):
    import onnx

    done = 0
    suffix = f".{tag}.onnx"
    for f in sorted(os.listdir(folder)):
        if not f.endswith(suffix):
            continue
        case = f[: -len(suffix)]
        x = np.load(os.path.join(folder, f"{case}.in.npy"))
        y = execute(onnx.load(os.path.join(folder, f)), x)
        np.save(os.path.join(folder, f"{case}.{tag}.out.npy"), y)
        done += 1
    print(done)


def q(x, s, b, signed, narrow, out=None):
    """A Quant node on x with initialisers named after it."""
    out = out or f"{x}_q"
    return oh.make_node("Quant", [x, s, "zero", b], [out], domain=QONNX,
                        signed=signed, narrow=narrow, rounding_mode="ROUND"), out


def bn(x, c, rng, inits, name, negative=False):
    g = rng.uniform(0.5, 1.5, c)
    if negative:
        g[::3] *= -1  # some channels flip sign (streamlining moves the sign into the weights)
    inits.update({f"{name}_g": g, f"{name}_b": rng.normal(0, 0.3, c),
                  f"{name}_m": rng.normal(0, 0.3, c), f"{name}_v": rng.uniform(0.5, 2.0, c)})
    return oh.make_node("BatchNormalization", [x, f"{name}_g", f"{name}_b", f"{name}_m", f"{name}_v"],
                        [f"{name}_out"]), f"{name}_out"


def cnv_net(rng, wbits, abits, size=12, batch=1, images=16):
    """FINN's CNV conventions at toy size (every attribute written out, as torch's
    exporter does; FINN's transforms read them): 8-bit unsigned input quantiser, no padding, max
    pool after the second convolution, BatchNorm after every layer, signed narrow (or
    bipolar) activations, a Gemm head with transB and a BatchNorm, float logits."""
    inits = {"zero": 0.0, "in_s": 1.0 / 255, "b8": 8.0, "bw": float(wbits), "ba": float(abits),
             "one": 1.0}
    nodes = []
    n, x = q("x", "in_s", "b8", 0, 0)
    nodes.append(n)
    chans = [3, 8, 8, 16]
    for i in range(3):
        cin, cout = chans[i], chans[i + 1]
        inits[f"w{i}"] = rng.normal(0, 0.5, (cout, cin, 3, 3))
        inits[f"w{i}_s"] = rng.uniform(0.05, 0.2, (cout, 1, 1, 1))
        n, w = q(f"w{i}", f"w{i}_s", "bw", 1, 1)
        nodes.append(n)
        nodes.append(oh.make_node("Conv", [x, w], [f"c{i}"], kernel_shape=[3, 3], pads=[0, 0, 0, 0],
                                  strides=[1, 1], dilations=[1, 1], group=1))
        n, y = bn(f"c{i}", cout, rng, inits, f"bn{i}", negative=(i == 1))
        nodes.append(n)
        inits[f"a{i}_s"] = 0.5 if abits > 1 else 1.0
        n, x = q(y, f"a{i}_s", "ba", 1, 1 if abits > 1 else 0)
        nodes.append(n)
        if i == 1:
            nodes.append(oh.make_node("MaxPool", [x], [f"p{i}"], kernel_shape=[2, 2], strides=[2, 2],
                                      pads=[0, 0, 0, 0]))
            x = f"p{i}"
    nodes.append(oh.make_node("Flatten", [x], ["flat"]))
    side = ((size - 4) // 2) - 2
    k = 16 * side * side
    inits["fc0"] = rng.normal(0, 0.5, (10, k))
    inits["fc0_s"] = rng.uniform(0.05, 0.2, (10, 1))
    n, w = q("fc0", "fc0_s", "bw", 1, 1)
    nodes.append(n)
    nodes.append(oh.make_node("Gemm", ["flat", w], ["g0"], transB=1))
    n, y = bn("g0", 10, rng, inits, "bnf")
    nodes.append(n)
    inits["af_s"] = 0.5 if abits > 1 else 1.0
    n, x = q(y, "af_s", "ba", 1, 1 if abits > 1 else 0)
    nodes.append(n)
    inits["fc1"] = rng.normal(0, 0.5, (4, 10))
    inits["fc1_s"] = 0.25
    n, w = q("fc1", "fc1_s", "bw", 1, 1)
    nodes.append(n)
    inits["fc1_b"] = rng.normal(0, 0.1, 4)
    nodes.append(oh.make_node("Gemm", [x, w, "fc1_b"], ["y"], transB=1))
    x_in = rng.uniform(0, 1, (images, batch, 3, size, size)).astype(np.float32)
    return model(nodes, (batch, 3, size, size), (batch, 4), inits), x_in


def relu_net(rng, batch=1, images=16):
    """ReLU + unsigned 4-bit activations after padded convolutions with biases and per
    channel weight scales, a MatMul head with a float bias."""
    inits = {"zero": 0.0, "in_s": 1.0 / 255, "b8": 8.0, "b4": 4.0, "a_s": 0.25}
    nodes = []
    n, x = q("x", "in_s", "b8", 0, 0)
    nodes.append(n)
    chans = [3, 6, 8]
    for i in range(2):
        cin, cout = chans[i], chans[i + 1]
        inits[f"w{i}"] = rng.normal(0, 0.4, (cout, cin, 3, 3))
        inits[f"w{i}_s"] = rng.uniform(0.05, 0.15, (cout, 1, 1, 1))
        inits[f"b{i}"] = rng.normal(0, 0.2, cout)
        n, w = q(f"w{i}", f"w{i}_s", "b4", 1, 0)
        nodes.append(n)
        nodes.append(oh.make_node("Conv", [x, w, f"b{i}"], [f"c{i}"], kernel_shape=[3, 3], pads=[1, 1, 1, 1],
                                  strides=[1, 1], dilations=[1, 1], group=1))
        n, y = bn(f"c{i}", cout, rng, inits, f"bn{i}", negative=(i == 0))
        nodes.append(n)
        nodes.append(oh.make_node("Relu", [y], [f"r{i}"]))
        n, x = q(f"r{i}", "a_s", "b4", 0, 0)
        nodes.append(n)
        nodes.append(oh.make_node("MaxPool", [x], [f"p{i}"], kernel_shape=[2, 2], strides=[2, 2],
                                  pads=[0, 0, 0, 0]))
        x = f"p{i}"
    nodes.append(oh.make_node("Reshape", [x, "shape"], ["flat"]))
    inits["shape"] = None
    k = 8 * 2 * 2
    inits["fc"] = rng.normal(0, 0.5, (k, 3))
    inits["fc_s"] = rng.uniform(0.1, 0.3, (1, 3))
    n, w = q("fc", "fc_s", "b4", 1, 0)
    nodes.append(n)
    nodes.append(oh.make_node("MatMul", ["flat", w], ["mm"]))
    inits["fc_b"] = rng.normal(0, 0.1, 3)
    nodes.append(oh.make_node("Add", ["mm", "fc_b"], ["y"]))
    x_in = rng.uniform(0, 1, (images, batch, 3, 8, 8)).astype(np.float32)
    m = model(nodes, (batch, 3, 8, 8), (batch, 3), {k: v for k, v in inits.items() if v is not None})
    m.graph.initializer.append(numpy_helper.from_array(np.array([batch, k], dtype=np.int64), "shape"))
    return m, x_in


def mobilenet_net(rng, images=16):
    """Brevitas' MobileNet conventions at toy size: an 8-bit input quantiser, a 3×3
    convolution with 8-bit per-channel weights, a depthwise-separable block (depthwise 3×3
    padded, pointwise 1×1; 4-bit per-channel weights), BatchNorm and unsigned 4-bit ReLUs
    on power-of-two scales, Brevitas' truncating average pool (AveragePool, then a version-2
    `Trunc` shifting the sum of four back to 4 bits), a Gemm with a float bias and a 4-bit
    ReLU on the logits."""
    inits = {"zero": 0.0, "in_s": 1.0 / 128, "b8": 8.0, "b4": 4.0, "b6": 6.0, "a_s": 0.25, "a_s4": 0.0625}
    nodes = []
    n, x = q("x", "in_s", "b8", 1, 0)
    nodes.append(n)
    layers = [(3, 6, 3, 1, "b8"), (6, 6, 3, 6, "b4"), (6, 8, 1, 1, "b4")]  # cin, cout, k, groups
    for i, (cin, cout, k, groups, bits) in enumerate(layers):
        inits[f"w{i}"] = rng.normal(0, 0.5, (cout, cin // groups, k, k))
        inits[f"w{i}_s"] = rng.uniform(0.02, 0.1, (cout, 1, 1, 1))
        n, w = q(f"w{i}", f"w{i}_s", bits, 1, 1)
        nodes.append(n)
        nodes.append(oh.make_node("Conv", [x, w], [f"c{i}"], kernel_shape=[k, k], pads=[k // 2] * 4,
                                  strides=[1, 1], dilations=[1, 1], group=groups))
        n, y = bn(f"c{i}", cout, rng, inits, f"bn{i}", negative=(i == 1))
        nodes.append(n)
        nodes.append(oh.make_node("Relu", [y], [f"r{i}"]))
        n, x = q(f"r{i}", "a_s", "b4", 0, 0)
        nodes.append(n)
    nodes.append(oh.make_node("AveragePool", [x], ["avg"], kernel_shape=[2, 2], strides=[2, 2], pads=[0, 0, 0, 0],
                              ceil_mode=0, count_include_pad=1))
    nodes.append(oh.make_node("Trunc", ["avg", "a_s4", "zero", "b6", "a_s", "b4"], ["trunc"], domain=QONNX,
                              rounding_mode="ROUND", signed=0, narrow=0))
    nodes.append(oh.make_node("Flatten", ["trunc"], ["flat"], axis=1))
    inits["fc"] = rng.normal(0, 0.5, (3, 32))
    inits["fc_s"] = rng.uniform(0.05, 0.2, (3, 1))
    inits["fc_b"] = rng.normal(0, 0.2, 3)
    n, w = q("fc", "fc_s", "b4", 1, 1)
    nodes.append(n)
    nodes.append(oh.make_node("Gemm", ["flat", w, "fc_b"], ["logits"], alpha=1.0, beta=1.0, transB=1))
    nodes.append(oh.make_node("Relu", ["logits"], ["logits_r"]))
    nodes.append(q("logits_r", "a_s", "b4", 0, 0, out="y")[0])
    x_in = rng.uniform(-1, 1, (images, 1, 3, 4, 4)).astype(np.float32)
    return model(nodes, (1, 3, 4, 4), (1, 3), inits, domain_opset=2), x_in


def resnet_net(rng, images=16):
    """Brevitas' residual conventions at toy size: an 8-bit unsigned input quantiser, a
    padded 3×3 stem (4-bit per-channel weights, BatchNorm, unsigned 4-bit ReLU), a basic
    block whose second padded 3×3 convolution ends in a signed 4-bit identity quantiser on
    the skip's scale (Brevitas shares the quantiser of a residual add's inputs), the add
    and an unsigned 4-bit ReLU after it, a 2×2 max pool and a Gemm head to one logit with a
    float bias (the accelerator's integer sum, scaled and biased on the host)."""
    inits = {"zero": 0.0, "in_s": 1.0 / 255, "b8": 8.0, "b4": 4.0, "a_s": 0.25}
    nodes = []
    n, x = q("x", "in_s", "b8", 0, 0)
    nodes.append(n)

    def conv(x, i, cin, cout):
        inits[f"w{i}"] = rng.normal(0, 0.4, (cout, cin, 3, 3))
        inits[f"w{i}_s"] = rng.uniform(0.05, 0.15, (cout, 1, 1, 1))
        n, w = q(f"w{i}", f"w{i}_s", "b4", 1, 1)
        nodes.append(n)
        nodes.append(oh.make_node("Conv", [x, w], [f"c{i}"], kernel_shape=[3, 3], pads=[1, 1, 1, 1],
                                  strides=[1, 1], dilations=[1, 1], group=1))
        n, y = bn(f"c{i}", cout, rng, inits, f"bn{i}", negative=(i == 1))
        nodes.append(n)
        return y

    def relu_q(y, name):
        nodes.append(oh.make_node("Relu", [y], [f"{name}_r"]))
        n, x = q(f"{name}_r", "a_s", "b4", 0, 0)
        nodes.append(n)
        return x

    skip = relu_q(conv(x, 0, 3, 8), "stem")
    h = relu_q(conv(skip, 1, 8, 8), "b1")
    n, h = q(conv(h, 2, 8, 8), "a_s", "b4", 1, 0)
    nodes.append(n)
    nodes.append(oh.make_node("Add", [skip, h], ["res"]))
    x = relu_q("res", "res")
    nodes.append(oh.make_node("MaxPool", [x], ["pool"], kernel_shape=[2, 2], strides=[2, 2], pads=[0, 0, 0, 0]))
    nodes.append(oh.make_node("Flatten", ["pool"], ["flat"], axis=1))
    inits["fc"] = rng.normal(0, 0.5, (1, 8 * 4 * 4))
    inits["fc_s"] = 0.125
    inits["fc_b"] = rng.normal(0, 0.2, 1)
    n, w = q("fc", "fc_s", "b4", 1, 1)
    nodes.append(n)
    nodes.append(oh.make_node("Gemm", ["flat", w, "fc_b"], ["y"], alpha=1.0, beta=1.0, transB=1))
    x_in = rng.uniform(0, 1, (images, 1, 3, 8, 8)).astype(np.float32)
    return model(nodes, (1, 3, 8, 8), (1, 1), inits), x_in


def networks(out):
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(1)
    nets = {
        "cnv_w1a1": cnv_net(rng, 1, 1),
        "cnv_w2a2": cnv_net(rng, 2, 2),
        "cnv_w4a3": cnv_net(rng, 4, 3),
        "relu_w4a4": relu_net(rng),
        "mobilenet_w4a4": mobilenet_net(rng),
        "resnet_w4a4": resnet_net(rng),
    }
    for name, (m, x) in nets.items():
        with open(os.path.join(out, f"{name}.onnx"), "wb") as f:
            f.write(m.SerializeToString())
        np.save(os.path.join(out, f"{name}.in.npy"), x)
        np.save(os.path.join(out, f"{name}.out.npy"), execute(m, x))
    with open(os.path.join(out, "networks.json"), "w") as f:
        json.dump(sorted(nets), f)
    print(len(nets))


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(sys.argv[2])
    elif sys.argv[1] == "networks":
        networks(sys.argv[2])
    elif sys.argv[1] == "exec":
        import onnx

        m, out = onnx.load(sys.argv[2]), sys.argv[3]
        os.makedirs(out, exist_ok=True)
        for k, f in enumerate(sys.argv[4:]):
            np.save(os.path.join(out, f"{k}.npy"), execute(m, np.load(f)))
    elif sys.argv[1] == "run":
        run(*sys.argv[2:4])
    else:
        raise SystemExit(__doc__)
