"""Runs a Q/DQ ONNX model written by `trellis quantize --format qdq` in onnxruntime.

Usage: qdq_run.py MODEL.onnx OUT INPUT.npy

Checks the model the way a consumer reads it, independently of Trellis' code: it passes
onnx.checker (full check, shapes inferred), imports only the default domain, and every
QuantizeLinear/DequantizeLinear has a float32 scale that is positive and finite and a
zero point of the stored type. onnxruntime then runs it with every graph optimisation
off (so the pairs run as written, not fused into integer kernels) and the outputs are
written as OUT/<k>.npy. Prints one JSON object: op counts and the outputs' names.
"""

import collections
import json
import os
import sys

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper


def fail(msg):
    raise SystemExit(f"qdq_run: {msg}")


def main():
    path, out, inp = sys.argv[1:4]
    m = onnx.load(path)
    onnx.checker.check_model(m, full_check=True)
    for o in m.opset_import:
        if o.domain not in ("", "ai.onnx"):
            fail(f"imports domain {o.domain!r}")
    inits = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    ops = collections.Counter(n.op_type for n in m.graph.node)
    for n in m.graph.node:
        if n.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            continue
        if len(n.input) != 3:
            fail(f"{n.name}: no zero point (ONNX would read uint8)")
        scale = inits.get(n.input[1])
        if scale is None or scale.dtype != np.float32:
            fail(f"{n.name}: the scale is not a float32 initialiser")
        if not np.all(np.isfinite(scale)) or not np.all(scale > 0):
            fail(f"{n.name}: a scale is not positive and finite")
        zp = inits.get(n.input[2])
        if zp is None or zp.dtype not in (np.int8, np.uint8, np.int32):
            fail(f"{n.name}: the zero point is not an int8, uint8 or int32 initialiser")
        if zp.dtype == np.int32 and (n.op_type != "DequantizeLinear" or np.any(zp != 0)):
            fail(f"{n.name}: an int32 zero point must be 0 on a DequantizeLinear")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    x = np.load(inp)
    name = sess.get_inputs()[0].name
    outs = sess.run(None, {name: x})
    os.makedirs(out, exist_ok=True)
    for k, y in enumerate(outs):
        np.save(os.path.join(out, f"{k}.npy"), y.astype(np.float32))
    print(json.dumps({
        "ops": dict(sorted(ops.items())),
        "outputs": [o.name for o in sess.get_outputs()],
    }))


if __name__ == "__main__":
    main()
