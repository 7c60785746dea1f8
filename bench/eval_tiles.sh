#!/usr/bin/env bash
# Evaluation throughput, for the book: each detector's `trellis eval` over TILES tiles (the
# 32 test tiles of its data set repeated under new names, with their annotations), in FP32
# and in TFLite int8 (a folder `trellis quantize` wrote, so calibration is not timed), at
# 1 and 2 worker threads: images/s from `eval --json`'s throughput, how busy the cores
# were (the process' CPU time over its wall time) and what the second thread buys. The
# metrics must be the same at both thread counts (the script stops otherwise). Release
# build; not a test.
# Usage: bench/eval_tiles.sh [TILES]   (default 1000; writes book/src/eval_throughput.md)
set -euo pipefail
. "$(dirname "$0")/zoo.sh"
tiles=${1:-1000}
out=book/src/eval_throughput.md
{
    echo "| model | numerics | tiles | 1 thread (tiles/s) | cores busy | 2 threads (tiles/s) | cores busy | 2 threads / 1 | $tiles tiles at 2 threads (s) |"
    echo '|---|---|---|---|---|---|---|---|---|'
    for pair in "${ZOO[@]}"; do
        m=${pair%%:*}
        d=${pair##*:}
        card=models/$m/card.json
        grep -q '"detection"' "$card" || continue
        set_dir=$tmp/$m-set
        mkdir -p "$set_dir/images" "$set_dir/annotations"
        "$py" - "models/data/$d/test32" "$set_dir" "$tiles" <<'PY'
import os, shutil, sys
src, dst, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
imgs = sorted(os.listdir(os.path.join(src, "images", "test")))
for k in range(n):
    name = imgs[k % len(imgs)]
    stem, ext = os.path.splitext(name)
    new = f"r{k:05d}_{stem}"
    # copies: eval reads regular files only (it does not follow links)
    shutil.copy(os.path.join(src, "images", "test", name), os.path.join(dst, "images", new + ext))
    shutil.copy(os.path.join(src, "annotations", "test", stem + ".xml"),
                os.path.join(dst, "annotations", new + ".xml"))
PY
        "$bin" -q quantize "models/$m" --scheme tflite --calib "models/data/$d/calib" \
            --out "$tmp/$m-q" >/dev/null
        for numerics in fp32 tflite; do
            model=models/$m
            [ "$numerics" = tflite ] && model=$tmp/$m-q
            row="| $m | $numerics | $tiles"
            metrics=()
            for threads in 1 2; do
                "$py" - "$bin" "$model" "$set_dir" "$threads" "$tmp/run.json" <<'PY'
import json, resource, subprocess, sys, time
bin, model, data, threads, out = sys.argv[1:6]
t0 = time.perf_counter()
r = subprocess.run([bin, "-q", "eval", model, "--images", f"{data}/images", "--annotations",
                    f"{data}/annotations", "--threads", threads, "--json"],
                   check=True, capture_output=True, text=True)
wall = time.perf_counter() - t0
u = resource.getrusage(resource.RUSAGE_CHILDREN)
doc = json.loads(r.stdout)
(label, t), = doc["throughput"].items()
json.dump({"per_s": t["inferences_per_s"], "seconds": t["seconds"],
           "busy": (u.ru_utime + u.ru_stime) / wall, "metrics": doc["metrics"]}, open(out, "w"))
PY
                row+=$("$py" -c 'import json,sys; r=json.load(open(sys.argv[1])); print(" | %.1f | %.2f" % (r["per_s"], r["busy"]), end="")' "$tmp/run.json")
                cp "$tmp/run.json" "$tmp/run_$threads.json"
            done
            row+=$("$py" - "$tmp/run_1.json" "$tmp/run_2.json" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
if a["metrics"] != b["metrics"]:
    sys.exit("the metrics differ between 1 and 2 threads")
print(" | %.2f× | %.1f |" % (b["per_s"] / a["per_s"], b["seconds"]), end="")
PY
)
            echo "$row"
        done
    done
} > "$out.tmp"
mv "$out.tmp" "$out"
cat "$out"
