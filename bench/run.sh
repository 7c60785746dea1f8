#!/usr/bin/env bash
# FP32 latency of Trellis' interpreter (`trellis bench`) vs onnxruntime and tract, at 1
# and 2 threads, on every zoo model and the committed fixtures; then int8 latency of its
# exact TFLite integer interpreter vs LiteRT (XNNPACK and the reference kernels) on every
# zoo model, one thread. Release build; not a test. Each configuration is measured in
# ROUNDS alternating rounds (each after warm-up runs), and the tables report the median
# over rounds with ratios taken per round, so a drift in the machine's speed hits every
# peer alike. PART is `fp32`, `int8` or `all` (the default).
# Usage: bench/run.sh [ITERS] [ROUNDS] [PART]   (needs .venv from .ci/run)
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${1:-30}
rounds=${2:-3}
part=${3:-all}
cargo build --release -p trellis-bench -p trellis --quiet
if [ "$part" != int8 ]; then
printf '| model | threads | trellis ms | onnxruntime ms | tract ms (1 thread) | trellis / ort | trellis / tract |\n'
printf '|---|---|---|---|---|---|---|\n'
for m in tomato_retinanet tomato_ssd_mobilenetv2 vineyard_yolov4tiny rg2c_cnv rg2c_mobilenetv1 \
    retinanet_core mobilenet_v2_050 mobilenet_v3_small tiny_resnet; do
    if [ -f "models/$m/model.onnx" ]; then
        model=models/$m/model.onnx
        input=models/$m/sample.input.npy
    else
        model=models/fixtures/$m.onnx
        input=models/fixtures/$m.input.npy
    fi
    for t in 1 2; do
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

fi
[ "$part" = fp32 ] && exit 0

# int8: `trellis bench` of a `quantize --scheme tflite` folder against LiteRT running the
# same model compiled for cpu-tflite (the reference kernels, which it reproduces bit for
# bit, get a sixth of the iterations: they are slow).
. bench/zoo.sh
printf '\n| model | trellis int8 ms | LiteRT XNNPACK ms | LiteRT reference ms | trellis / XNNPACK | trellis / reference |\n'
printf '|---|---|---|---|---|---|\n'
for pair in "${ZOO[@]}"; do
    m=${pair%%:*}
    d=${pair##*:}
    "$bin" -q quantize "models/$m" --scheme tflite --calib "models/data/$d/calib" \
        --out "$tmp/$m-q" --threads 1 >/dev/null
    "$bin" -q compile "models/$m" --board cpu-tflite --calib "models/data/$d/calib" \
        --out "$tmp/$m" --threads 1 >/dev/null
    input=models/$m/sample.input.npy
    ref_iters=$(( iters / 6 > 3 ? iters / 6 : 3 ))
    samples=()
    for _ in $(seq "$rounds"); do
        ours=$("$bin" -q bench "$tmp/$m-q" --input "$input" --threads 1 --runs "$iters" \
            --warmup 3 --json | tr -d '\n ')
        xnn=$("$py" bench/litert_latency.py "$tmp/$m" "$input" xnnpack "$iters")
        ref=$("$py" bench/litert_latency.py "$tmp/$m" "$input" reference "$ref_iters")
        samples+=("$ours|$xnn|$ref")
    done
    "$py" - "$m" "${samples[@]}" <<'PY'
import json, statistics, sys
m, rounds = sys.argv[1], sys.argv[2:]
tr, xnn, ref = [], [], []
for r in rounds:
    ours, x, f = r.split("|")
    tr.append(json.loads(ours)["median_ms"]); xnn.append(float(x)); ref.append(float(f))
med = statistics.median
print(f"| {m} | {med(tr):.2f} | {med(xnn):.2f} | {med(ref):.1f} | "
      f"{med(a / b for a, b in zip(tr, xnn)):.1f}x | {med(a / b for a, b in zip(tr, ref)):.2f}x |")
PY
done
