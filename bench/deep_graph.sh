#!/usr/bin/env bash
# Deep graphs, for the book: chains of N ReLUs (N = 1,000 … 100,000) timed through
# `trellis inspect` (import, canonicalise, verify, print) and `trellis run` (the same plus
# one inference, one thread), against onnxruntime loading and running the same file (one
# thread, default optimisations), with the ratio. Time should grow linearly with N.
# Release build; not a test. Needs .venv (onnx, onnxruntime).
# Usage: bench/deep_graph.sh   (writes book/src/deep_graph_results.md)
set -euo pipefail
. "$(dirname "$0")/zoo.sh"
"$py" -c "import numpy as np; np.save('$tmp/x.npy', np.linspace(-1, 1, 8, dtype=np.float32).reshape(1, 8))"
{
    echo '| ReLUs | `inspect` (s) | `run` (s) | onnxruntime load + run (s) | `run` / onnxruntime |'
    echo '|---|---|---|---|---|'
    for n in 1000 10000 20000 100000; do
        "$py" - "$n" "$tmp/chain.onnx" <<'PY'
import sys
import onnx
from onnx import TensorProto, helper
n, path = int(sys.argv[1]), sys.argv[2]
names = ["x"] + [f"v{i}" for i in range(n - 1)] + ["y"]
nodes = [helper.make_node("Relu", [names[i]], [names[i + 1]], name=f"r{i}") for i in range(n)]
io = lambda name: helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, 8])
graph = helper.make_graph(nodes, "chain", [io("x")], [io("y")])
onnx.save(helper.make_model(graph, ir_version=8, opset_imports=[helper.make_opsetid("", 17)]), path)
PY
        t0=$(date +%s.%N)
        "$bin" inspect "$tmp/chain.onnx" >/dev/null
        t1=$(date +%s.%N)
        "$bin" run "$tmp/chain.onnx" --input "$tmp/x.npy" --out "$tmp/out" --threads 1 >/dev/null
        t2=$(date +%s.%N)
        ort=$("$py" - "$tmp/chain.onnx" "$tmp/x.npy" <<'PY'
import sys, time
import numpy as np
import onnxruntime as ort
t0 = time.perf_counter()
o = ort.SessionOptions()
o.intra_op_num_threads = 1
s = ort.InferenceSession(sys.argv[1], o, providers=["CPUExecutionProvider"])
s.run(None, {"x": np.load(sys.argv[2])})
print(f"{time.perf_counter() - t0:.3f}")
PY
)
        "$py" -c "
import sys
n, t0, t1, t2, ort = sys.argv[1], *map(float, sys.argv[2:])
print(f'| {int(n):,} | {t1 - t0:.2f} | {t2 - t1:.2f} | {ort:.2f} | {(t2 - t1) / ort:.2f}× |')
" "$n" "$t0" "$t1" "$t2" "$ort"
    done
} | tee book/src/deep_graph_results.md
