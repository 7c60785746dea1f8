#!/usr/bin/env bash
# TFLite backend benchmark, for the book: for every zoo model, the time `trellis compile`
# takes for cpu-tflite (calibration included), the file's size against the ONNX model's,
# and one inference of the int8 file in LiteRT (XNNPACK and the reference kernels, one
# thread) against Trellis' integer interpreter on the same input (`trellis bench`, one
# thread), with the ratios. Release build; not a test. Needs .venv (ai-edge-litert).
# Usage: bench/tflite.sh   (writes book/src/tflite_results.md)
set -euo pipefail
. "$(dirname "$0")/zoo.sh"
{
    echo '| model | compile (s) | ONNX (KiB) | int8 .tflite (KiB) | LiteRT XNNPACK (ms) | LiteRT reference (ms) | Trellis interpreter (ms) | interpreter / XNNPACK | interpreter / reference |'
    echo '|---|---|---|---|---|---|---|---|---|'
    for pair in "${ZOO[@]}"; do
        m=${pair%%:*}
        d=${pair##*:}
        start=$(date +%s.%N)
        "$bin" compile "models/$m" --board cpu-tflite --calib "models/data/$d/calib" \
            --out "$tmp/$m" --threads 1 >/dev/null 2>&1
        end=$(date +%s.%N)
        "$bin" quantize "models/$m" --scheme tflite --calib "models/data/$d/calib" \
            --out "$tmp/$m-q" --threads 1 >/dev/null 2>&1
        # The interpreter: `trellis bench` of the quantised folder (loaded and prepared
        # once, one warm-up), median of 5 runs of one inference.
        interp=$("$bin" -q bench "$tmp/$m-q" --input "models/$m/sample.input.npy" \
            --threads 1 --runs 5 --warmup 1 --json | "$py" -c 'import json,sys; print(json.load(sys.stdin)["median_ms"])')
        # LiteRT on the compiled bundle (bench/litert_latency.py): XNNPACK, median of 20,
        # and the reference kernels, median of 5.
        input=models/$m/sample.input.npy
        xnn=$("$py" bench/litert_latency.py "$tmp/$m" "$input" xnnpack 20 2>/dev/null)
        ref=$("$py" bench/litert_latency.py "$tmp/$m" "$input" reference 5 2>/dev/null)
        "$py" - "$m" "$start" "$end" "$tmp/$m" "models/$m/model.onnx" "$interp" "$xnn" "$ref" <<'PY'
import os, sys

m, start, end, bundle, onnx = sys.argv[1:6]
interp_ms, xnn, ref = (float(v) for v in sys.argv[6:9])
kib = lambda p: os.path.getsize(p) / 1024
print(f"| {m} | {float(end) - float(start):.1f} | {kib(onnx):.0f} | {kib(os.path.join(bundle, 'model.tflite')):.0f} "
      f"| {xnn:.2f} | {ref:.1f} | {interp_ms:.1f} | {interp_ms / xnn:.1f}× | {interp_ms / ref:.2f}× |")
PY
    done
} > "$tmp/table.md"
mv "$tmp/table.md" book/src/tflite_results.md
cat book/src/tflite_results.md
