#!/usr/bin/env python3
"""Median LiteRT CPU latency (ms) of a cpu-tflite bundle, one thread:
litert_latency.py BUNDLE INPUT.npy xnnpack|reference ITERS.

The input is the ONNX model's (NCHW); it is transposed as the bundle's report says
(`perm_from_onnx`) before it is set. One untimed run first."""
import json
import os
import sys
import time

import numpy as np
from ai_edge_litert.interpreter import Interpreter, OpResolverType

bundle, inp, kernels, iters = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
resolver = {"xnnpack": OpResolverType.AUTO, "reference": OpResolverType.BUILTIN_REF}[kernels]
rep = json.load(open(os.path.join(bundle, "report.json")))
x = np.ascontiguousarray(np.load(inp).transpose(rep["inputs"][0]["perm_from_onnx"]))
it = Interpreter(
    os.path.join(bundle, "model.tflite"), experimental_op_resolver_type=resolver, num_threads=1
)
it.allocate_tensors()
idx = it.get_input_details()[0]["index"]
times = []
for i in range(iters + 1):
    it.set_tensor(idx, x)
    t = time.perf_counter()
    it.invoke()
    if i >= 1:
        times.append((time.perf_counter() - t) * 1e3)
print(f"{np.median(times):.3f}")
