#!/usr/bin/env bash
# FP32 latency of Trellis' interpreter vs onnxruntime and tract, at 1 and 2 threads, on
# the committed MobileNetV2 and RetinaNet-core fixtures. Release build; not a test.
# Usage: bench/run.sh [ITERS]   (needs .venv from .ci/run)
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${1:-30}
cargo build --release -p trellis-bench --quiet
printf '| model | threads | trellis ms | onnxruntime ms | tract ms (1 thread) | trellis / ort | trellis / tract |\n'
printf '|---|---|---|---|---|---|---|\n'
for m in mobilenet_v2_050 retinanet_core; do
    for t in 1 2; do
        model=models/fixtures/$m.onnx
        input=models/fixtures/$m.input.npy
        j=$(target/release/trellis-bench "$model" "$input" "$t" "$iters")
        ort=$(.venv/bin/python bench/ort_latency.py "$model" "$input" "$t" "$iters")
        .venv/bin/python - "$m" "$t" "$j" "$ort" <<'PY'
import json, sys
m, t, j, ort = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), float(sys.argv[4])
tr, ta = j["trellis_ms"], j["tract_ms"]
print(f"| {m} | {t} | {tr:.2f} | {ort:.2f} | {ta:.2f} | {tr / ort:.2f}x | {tr / ta:.2f}x |")
PY
    done
done
