#!/usr/bin/env python3
"""Median onnxruntime CPU latency (ms): ort_latency.py MODEL INPUT.npy THREADS ITERS."""
import sys
import time

import numpy as np
import onnxruntime as ort

model, inp, threads, iters = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
so = ort.SessionOptions()
so.intra_op_num_threads = threads
so.inter_op_num_threads = 1
so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
x = np.load(inp)
name = sess.get_inputs()[0].name
times = []
for i in range(iters + 3):
    t = time.perf_counter()
    sess.run(None, {name: x})
    if i >= 3:
        times.append((time.perf_counter() - t) * 1e3)
print(f"{np.median(times):.3f}")
