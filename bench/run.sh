#!/usr/bin/env bash
# FP32 latency of Trellis' interpreter (`trellis bench`) vs onnxruntime and tract, at 1
# and 2 threads, on the committed MobileNetV2 and RetinaNet-core fixtures. Release build;
# not a test. Each configuration is measured in ROUNDS alternating rounds (trellis, tract,
# onnxruntime, each after 3 warm-up runs), and the table reports the median over rounds,
# so a drift in the machine's speed hits all three alike.
# Usage: bench/run.sh [ITERS] [ROUNDS]   (needs .venv from .ci/run)
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${1:-30}
rounds=${2:-3}
cargo build --release -p trellis-bench -p trellis --quiet
printf '| model | threads | trellis ms | onnxruntime ms | tract ms (1 thread) | trellis / ort | trellis / tract |\n'
printf '|---|---|---|---|---|---|---|\n'
for m in mobilenet_v2_050 retinanet_core; do
    for t in 1 2; do
        model=models/fixtures/$m.onnx
        input=models/fixtures/$m.input.npy
        samples=()
        for _ in $(seq "$rounds"); do
            ours=$(target/release/trellis -q bench "$model" --input "$input" --threads "$t" \
                --runs "$iters" --warmup 3 --json)
            j=$(target/release/trellis-bench "$model" "$input" "$t" "$iters")
            ort=$(.venv/bin/python bench/ort_latency.py "$model" "$input" "$t" "$iters")
            samples+=("$(printf '%s' "$ours" | tr -d '\n ')|$j|$ort")
        done
        .venv/bin/python - "$m" "$t" "${samples[@]}" <<'PY'
import json, statistics, sys
m, t, rounds = sys.argv[1], sys.argv[2], sys.argv[3:]
tr, ta, ort = [], [], []
for r in rounds:
    ours, j, o = r.split("|")
    tr.append(json.loads(ours)["median_ms"]); ta.append(json.loads(j)["tract_ms"]); ort.append(float(o))
med = statistics.median
print(f"| {m} | {t} | {med(tr):.2f} | {med(ort):.2f} | {med(ta):.2f} | "
      f"{med(a / b for a, b in zip(tr, ort)):.2f}x | {med(a / b for a, b in zip(tr, ta)):.2f}x |")
PY
    done
done
