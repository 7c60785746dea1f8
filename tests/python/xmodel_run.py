"""Decodes a quantised xmodel with the serial_v2 schema (compiled here by grpcio-tools'
protoc into Python protobuf classes) and executes it with NumPy, written from XIR's op
definitions, independently of Trellis:

* fix: round(x * 2^fix_point) with the op's round mode (DPU_ROUND: half toward +inf,
  STD_ROUND: half away from zero, PY3_ROUND: half to even), clamped to [-128, 127], times
  2^-fix_point;
* conv2d / depthwise-conv2d: NHWC input, OHWI (depthwise [1, kh, kw, C]) weights, kernel,
  stride and dilation as {w, h}, pad as {left, right, top, bottom}; computed in float64,
  which is exact for 8-bit fixed-point operands;
* add, sub, mul, div, max, min (broadcast), concat, maxpool2d, avgpool2d (global or
  windowed; mean of the window, padding counted as count_include_pad says), resize
  (nearest with floor(dst * in / out), bilinear), reshape, flatten, transpose,
  strided_slice, pad, relu, relu6, leaky-relu, hard-sigmoid (relu6(x + 3) / 6),
  hard-swish, sigmoid, softmax, identity.

Float activations (hard-sigmoid, hard-swish, sigmoid) are evaluated in float32, as the
interpreter's float path does, before the fix that follows them.

Usage: xmodel_run.py MODEL.xmodel OUT_DIR NAME=INPUT.npy...  Writes OUT_DIR/<k>.npy per
graph output (the graph_attr trellis_outputs order, else the ops nobody reads) and prints
a JSON line {"ops": N, "types": {...}, "outputs": [...]}.
"""

import json
import os
import shutil
import sys
import tempfile

import numpy as np
from grpc_tools import protoc

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PROTO_DIR = os.path.join(ROOT, "backends", "proto")


def load_schema():
    out = tempfile.mkdtemp(prefix="xir_pb_")
    rc = protoc.main(["protoc", f"-I{PROTO_DIR}", f"--python_out={out}", os.path.join(PROTO_DIR, "xir_graph_v2.proto")])
    if rc != 0:
        sys.exit(f"protoc failed on xir_graph_v2.proto ({rc})")
    sys.path.insert(0, out)
    try:
        import xir_graph_v2_pb2  # noqa: E402
    finally:
        # the module is loaded; its generated file is no longer needed (one run per test
        # used to leave a folder in /tmp)
        sys.path.remove(out)
        shutil.rmtree(out, ignore_errors=True)

    return xir_graph_v2_pb2


def attr(op, key, default=None):
    if key not in op.op_attr:
        return default
    v = op.op_attr[key]
    kind = v.WhichOneof("value")
    x = getattr(v, kind)
    if kind.endswith("_vec_value"):
        return list(x.value)
    if kind == "bytes_value":
        return x.value
    return x


def fix(x, fp, mode):
    s = np.float64(2.0) ** fp
    y = np.asarray(x, dtype=np.float64) * s
    if mode == "DPU_ROUND":
        r = np.floor(y + 0.5)
    elif mode == "STD_ROUND":
        r = np.sign(y) * np.floor(np.abs(y) + 0.5)
    elif mode == "PY3_ROUND":
        r = np.round(y)
    else:
        raise SystemExit(f"round_mode {mode}")
    return np.clip(r, -128, 127) / s


def conv(x, w, b, op, depthwise):
    kw, kh = attr(op, "kernel", [1, 1])
    sw, sh = attr(op, "stride", [1, 1])
    dw, dh = attr(op, "dilation", [1, 1])
    pl, pr, pt, pb = attr(op, "pad", [0, 0, 0, 0])
    group = attr(op, "group", 1)
    x = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    n, hp, wp, cin = x.shape
    ho = (hp - dh * (kh - 1) - 1) // sh + 1
    wo = (wp - dw * (kw - 1) - 1) // sw + 1
    # patches [n, ho, wo, kh, kw, cin]
    patches = np.empty((n, ho, wo, kh, kw, cin), dtype=np.float64)
    for i in range(kh):
        for j in range(kw):
            patches[:, :, :, i, j, :] = x[:, i * dh : i * dh + sh * (ho - 1) + 1 : sh, j * dw : j * dw + sw * (wo - 1) + 1 : sw, :]
    if depthwise:
        # w [1, kh, kw, C]
        y = np.einsum("nhwijc,ijc->nhwc", patches, w[0])
    elif group == 1:
        y = np.einsum("nhwijc,oijc->nhwo", patches, w)
    else:
        cg = cin // group
        og = w.shape[0] // group
        parts = [
            np.einsum("nhwijc,oijc->nhwo", patches[..., k * cg : (k + 1) * cg], w[k * og : (k + 1) * og])
            for k in range(group)
        ]
        y = np.concatenate(parts, axis=-1)
    if b is not None:
        y = y + b
    return y


def pool(x, op, kind):
    n, h, w, c = x.shape
    if attr(op, "global", False):
        return x.max(axis=(1, 2), keepdims=True) if kind == "max" else x.mean(axis=(1, 2), keepdims=True)
    kw, kh = attr(op, "kernel")
    sw, sh = attr(op, "stride", [kw, kh])
    pl, pr, pt, pb = attr(op, "pad", [0, 0, 0, 0])
    ceil = attr(op, "pad_mode", "FLOOR") == "CEIL"
    span_h, span_w = h + pt + pb - kh, w + pl + pr - kw
    ho = (-(-span_h // sh) if ceil else span_h // sh) + 1
    wo = (-(-span_w // sw) if ceil else span_w // sw) + 1
    if ceil:
        # a last window must start inside the input or its left/top padding
        if (ho - 1) * sh >= h + pt:
            ho -= 1
        if (wo - 1) * sw >= w + pl:
            wo -= 1
    include_pad = attr(op, "count_include_pad", True)
    y = np.empty((n, ho, wo, c), dtype=np.float64)
    for i in range(ho):
        for j in range(wo):
            h0, w0 = i * sh - pt, j * sw - pl
            h1, w1 = h0 + kh, w0 + kw
            a0, b0, a1, b1 = max(h0, 0), max(w0, 0), min(h1, h), min(w1, w)
            win = x[:, a0:a1, b0:b1, :]
            if kind == "max":
                y[:, i, j, :] = win.max(axis=(1, 2))
            else:
                count = (min(h1, h + pb) - h0) * (min(w1, w + pr) - w0) if include_pad else (a1 - a0) * (b1 - b0)
                y[:, i, j, :] = win.sum(axis=(1, 2)) / count
    return y


def resize(x, op, out_shape):
    n, h, w, c = x.shape
    _, ho, wo, _ = out_shape
    mode = attr(op, "mode", "NEAREST")
    scale = attr(op, "scale")
    sw, sh = (scale if scale else (wo / w, ho / h))
    if mode == "NEAREST":
        if attr(op, "align_corners", False) or attr(op, "half_pixel_centers", False):
            raise SystemExit("nearest resize with align_corners or half_pixel_centers")
        ri = np.minimum(np.floor(np.arange(ho, dtype=np.float32) / np.float32(sh)).astype(int), h - 1)
        ci = np.minimum(np.floor(np.arange(wo, dtype=np.float32) / np.float32(sw)).astype(int), w - 1)
        return x[:, ri][:, :, ci]
    raise SystemExit(f"resize mode {mode} is not in this executor")


def main():
    pb = load_schema()
    path, out_dir = sys.argv[1], sys.argv[2]
    g = pb.Graph()
    with open(path, "rb") as f:
        g.ParseFromString(f.read())
    feeds = {}
    for spec in sys.argv[3:]:
        name, file = spec.split("=", 1)
        feeds[name] = np.load(file).astype(np.float64)
    env = {}
    types = {}
    readers = set()
    for op in g.op_node:
        types[op.op_type] = types.get(op.op_type, 0) + 1
        args = {a.arg_name: [env[s] for s in a.arg_ops] for a in op.args}
        for a in op.args:
            readers.update(a.arg_ops)
        t = op.op_type
        x = args.get("input", [None])[0]
        shape = list(op.output_tensor.tensor_dim)
        if t == "data":
            y = feeds[op.op_name]
            assert list(y.shape) == shape, (op.op_name, y.shape, shape)
        elif t == "const":
            y = np.frombuffer(attr(op, "data"), dtype="<f4").astype(np.float64).reshape(attr(op, "shape"))
        elif t == "fix":
            assert attr(op, "bit_width", 8) == 8 and attr(op, "if_signed", True)
            y = fix(x, attr(op, "fix_point"), attr(op, "round_mode", "DPU_ROUND"))
        elif t in ("conv2d", "depthwise-conv2d"):
            b = args.get("bias", [None])[0]
            y = conv(x, args["weights"][0], b, op, t == "depthwise-conv2d")
        elif t == "relu":
            y = np.maximum(x, 0)
        elif t == "relu6":
            y = np.clip(x, 0, 6)
        elif t == "leaky-relu":
            a = np.float64(np.float32(attr(op, "alpha")))
            y = np.where(x >= 0, x, x * a)
        elif t == "hard-sigmoid":
            v = x.astype(np.float32)
            y = np.clip(np.float32(1.0 / 6.0) * v + np.float32(0.5), 0, 1).astype(np.float32).astype(np.float64)
        elif t == "hard-swish":
            v = x.astype(np.float32)
            y = ((v * np.clip(v + np.float32(3), 0, 6)) / np.float32(6)).astype(np.float64)
        elif t == "sigmoid":
            v = x.astype(np.float32)
            y = (np.float32(1) / (np.float32(1) + np.exp(-v))).astype(np.float64)
        elif t in ("add", "sub", "mul", "div", "max", "min"):
            a, c = args["input"]
            y = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide, "max": np.maximum, "min": np.minimum}[t](a, c)
        elif t == "concat":
            y = np.concatenate(args["input"], axis=attr(op, "axis"))
        elif t in ("maxpool2d", "avgpool2d"):
            y = pool(x, op, "max" if t == "maxpool2d" else "avg")
        elif t == "resize":
            y = resize(x, op, shape)
        elif t in ("reshape", "flatten", "squeeze"):
            y = x.reshape(shape)
        elif t == "transpose":
            y = np.transpose(x, attr(op, "order"))
        elif t == "strided_slice":
            b, e, s = attr(op, "begin"), attr(op, "end"), attr(op, "strides")
            y = x[tuple(slice(b[i], e[i], s[i]) for i in range(x.ndim))]
        elif t == "pad":
            p = attr(op, "paddings")
            cv = attr(op, "constant_values", [0.0])
            y = np.pad(x, [(p[2 * i], p[2 * i + 1]) for i in range(x.ndim)], constant_values=cv[0])
        elif t == "softmax":
            v = x.astype(np.float32)
            e = np.exp(v - v.max(axis=attr(op, "axis"), keepdims=True))
            y = (e / e.sum(axis=attr(op, "axis"), keepdims=True)).astype(np.float64)
        elif t == "identity":
            y = x
        else:
            raise SystemExit(f"op type {t} is not in this executor")
        assert list(y.shape) == shape, (op.op_name, t, y.shape, shape)
        env[op.op_name] = y
    outs = list(g.graph_attr["trellis_outputs"].string_vec_value.value) if "trellis_outputs" in g.graph_attr else [
        o.op_name for o in g.op_node if o.op_name not in readers and o.op_type != "const"
    ]
    os.makedirs(out_dir, exist_ok=True)
    for k, name in enumerate(outs):
        np.save(os.path.join(out_dir, f"{k}.npy"), env[name].astype(np.float32))
    print(json.dumps({"ops": len(g.op_node), "types": types, "outputs": outs}))


if __name__ == "__main__":
    main()
