#!/usr/bin/env bash
# Fuzzes every reader: seeds each target's corpus from the repository's own files (once),
# runs each target for SECONDS (default 360) with libFuzzer under AddressSanitizer, two
# targets at a time, minimises the corpora, and writes the executions and coverage of each
# run to the table it prints (and fuzz/libfuzzer/logs/table.md). Findings land in fuzz/libfuzzer/artifacts/TARGET/; fix
# them and copy each into fuzz/regressions/TARGET/ (the replay test runs them forever).
#
#   fuzz/run.sh [SECONDS] [TARGET…]        (needs the nightly toolchain and cargo-fuzz)
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-360}; shift || true
all=(onnx_import tflite_read xmodel_read calibration_cache npy_read observation_json voc_xml board_toml deploy_toml quantized_json random_graph)
targets=("${@:-${all[@]}}")
[ ${#targets[@]} -eq 0 ] && targets=("${all[@]}")
fd=fuzz/libfuzzer
py=${TRELLIS_PYTHON:-.venv/bin/python}
corpus=fuzz/corpus

seed() {  # seed TARGET FILE… (only into an empty corpus)
  local t=$1; shift
  mkdir -p "$corpus/$t"
  for f in "$@"; do [ -f "$f" ] && cp "$f" "$corpus/$t/seed-$(sha1sum "$f" | cut -c1-16)"; done
}

if [ ! -d "$corpus/onnx_import" ]; then
  cargo build -q --bin trellis && cargo build -q -p trellis-fuzz --bin fuzz-seed-model
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  ./target/debug/fuzz-seed-model "$tmp/small.onnx"
  "$py" -c "import numpy as np; np.save('$tmp/calib.npy', np.random.default_rng(1).uniform(-2, 2, (4, 3, 8, 8)).astype(np.float32))"
  for s in tflite tensorrt dpu nbit; do
    ./target/debug/trellis -q quantize "$tmp/small.onnx" --calib "$tmp/calib.npy" --scheme $s --out "$tmp/q-$s" >/dev/null
    cp "$tmp/q-$s/quantized.json" "$tmp/quantized-$s.json"
  done
  ./target/debug/trellis -q compile "$tmp/small.onnx" --calib "$tmp/calib.npy" --board cpu-tflite --out "$tmp/b-tflite" >/dev/null
  ./target/debug/trellis -q compile "$tmp/small.onnx" --calib "$tmp/calib.npy" --board jetson-nano-4gb --precision int8 --out "$tmp/b-trt" >/dev/null
  ./target/debug/trellis -q compile "$tmp/small.onnx" --calib "$tmp/calib.npy" --board zcu104 --out "$tmp/b-dpu" >/dev/null
  "$py" tests/python/xmodel_build.py "$tmp/hand-vai_q.xmodel" "$tmp/hand.npy" vai_q >/dev/null
  "$py" tests/python/xmodel_build.py "$tmp/hand-gelu.xmodel" "$tmp/hand.npy" gelu >/dev/null
  "$py" - "$tmp" <<'PY'
import sys, numpy as np
d = sys.argv[1]
for i, (dt, shape) in enumerate([(np.float32, (2, 3)), (np.int64, (4,)), (np.uint8, (1, 2, 2)), (np.float64, ()), (np.int8, (3, 1))]):
    np.save(f"{d}/a{i}.npy", np.arange(int(np.prod(shape)) or 1).astype(dt).reshape(shape))
np.save(f"{d}/fortran.npy", np.asfortranarray(np.ones((2, 3), np.float32)))
# external data in the fuzz entry's scratch folder: in bounds, in a sub-folder, past the end
import onnx
m = onnx.load("models/fixtures/errors/external_ok.onnx", load_external_data=False)
for loc, off in (("weights.bin", "0"), ("sub/more.bin", "16"), ("weights.bin", "3700")):
    for e in m.graph.initializer[0].external_data:
        e.value = {"location": loc, "offset": off, "length": "432"}.get(e.key, e.value)
    onnx.save(m, f"{d}/ext-{loc.replace('/', '_')}-{off}.onnx")
PY
  seed onnx_import models/fixtures/ops/*/model.onnx models/fixtures/errors/*.onnx "$tmp/small.onnx" "$tmp"/ext-*.onnx
  seed tflite_read $(find "$tmp" -name '*.tflite')
  seed xmodel_read $(find "$tmp" -name '*.xmodel')
  seed calibration_cache $(find "$tmp" -name '*.cache')
  seed npy_read "$tmp"/*.npy models/fixtures/errors/*.npy
  seed observation_json models/worlds/*obs*.json
  seed voc_xml $(find models/data -name '*.xml' | sort | head -20)
  seed board_toml backends/boards/*.toml
  seed deploy_toml models/deploy/*.toml
  seed quantized_json "$tmp"/quantized-*.json
  mkdir -p "$corpus/random_graph"; head -c 512 /dev/urandom > "$corpus/random_graph/seed-random"
fi

cargo +nightly fuzz build -a --fuzz-dir "$fd"
logs=$fd/logs; mkdir -p "$logs"
run() {  # fuzzes $1 for $secs seconds in all, starting again after each finding
  local t=$1 start=$SECONDS left
  mkdir -p "$fd/artifacts/$t" "$corpus/$t"; : > "$logs/$t.log"
  local max=65536; case $t in observation_json|voc_xml|board_toml|deploy_toml|calibration_cache|quantized_json) max=8192;; random_graph) max=4096;; esac
  while left=$((secs - (SECONDS - start))); [ "$left" -gt 5 ]; do
    "$fd/target/x86_64-unknown-linux-gnu/release/$t" -max_total_time="$left" -timeout=10 -rss_limit_mb=2560 \
      -max_len=$max -print_final_stats=1 -artifact_prefix="$fd/artifacts/$t/" "$corpus/$t" >> "$logs/$t.log" 2>&1 || true
  done
}
i=0
for t in "${targets[@]}"; do run "$t" & i=$((i + 1)); [ $((i % 2)) -eq 0 ] && wait; done; wait

for t in "${targets[@]}"; do   # minimise each corpus in place
  mkdir -p "$fd/cmin/$t"
  "$fd/target/x86_64-unknown-linux-gnu/release/$t" -set_cover_merge=1 -timeout=10 -rss_limit_mb=2560 "$fd/cmin/$t" "$corpus/$t" >/dev/null 2>&1 || true
  if [ -n "$(ls -A "$fd/cmin/$t")" ]; then rm -rf "$corpus/$t"; mv "$fd/cmin/$t" "$corpus/$t"; fi
done
rm -rf "$fd/cmin"

{
  echo "| target | seconds | executions | exec/s | coverage (edges) | features | corpus files | findings |"
  echo "|---|---|---|---|---|---|---|---|"
  for t in "${targets[@]}"; do
    l=$logs/$t.log
    execs=$(grep -o 'stat::number_of_executed_units: [0-9]*' "$l" | awk '{s += $2} END {print s}')
    rate=$((${execs:-0} / secs))
    cov=$(grep -o 'cov: [0-9]*' "$l" | tail -1 | awk '{print $2}')
    ft=$(grep -o 'ft: [0-9]*' "$l" | tail -1 | awk '{print $2}')
    n=$(ls "$corpus/$t" | wc -l)
    found=$(ls "$fd/artifacts/$t" 2>/dev/null | grep -vc '^slow-unit' || true)
    echo "| \`$t\` | $secs | ${execs:-?} | ${rate:-?} | ${cov:-?} | ${ft:-?} | $n | $found |"
  done
} > "$logs/table.md"
cat "$logs/table.md"
