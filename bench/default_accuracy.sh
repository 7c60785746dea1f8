#!/usr/bin/env bash
# Default flags on every board, measured where one object is not several points: every zoo
# model deployed to every board with no flags but the committed calibration tiles
# (`trellis deploy --boards all`), each board's numerics scored by the interpreter on the
# *whole* synthetic test split (216 tomato tiles, 162 vineyard tiles, 883 RG2C chunks: what
# the model cards' FP32 metrics are measured on), and the TFLite bundles (cpu-tflite, and
# the Coral boards' model before `edgetpu_compiler`) run in LiteRT on the same tiles, its
# outputs scored by `eval --outputs-from`. The budget is the quantisation chapter's: 1
# point, 2 for the DPU's power-of-two scheme and for detectors on the Edge TPU. Release build; not a test. Needs .venv (ai-edge-litert, numpy, pillow);
# generates models/.cache/data with models/zoo/datasets.py when it is missing (a minute).
# Usage: bench/default_accuracy.sh   (writes book/src/default_accuracy_results.md)
set -euo pipefail
. "$(dirname "$0")/zoo.sh"
data=models/.cache/data
for d in tomato vineyard rg2c; do
    [ -d "$data/$d" ] || { "$py" models/zoo/datasets.py --out "$data" >&2; break; }
done
# A labelled folder of one split: images/ and annotations/ of the test split only (a
# classifier's split is already one folder per class).
split_dir() {
    local d=$1
    if [ "$d" = rg2c ]; then
        echo "$data/rg2c/test"
        return
    fi
    local out=$tmp/split-$d
    if [ ! -d "$out" ]; then
        mkdir -p "$out/images" "$out/annotations"
        cp -r "$data/$d/images/test" "$out/images/"
        cp -r "$data/$d/annotations/test" "$out/annotations/"
    fi
    echo "$out"
}
{
    echo '| model | boards | numerics | metric | FP32 | board | drop (points) | budget | within | LiteRT reference | LiteRT XNNPACK |'
    echo '|---|---|---|---|---|---|---|---|---|---|---|'
    for pair in "${ZOO[@]}"; do
        m=${pair%%:*}
        d=${pair##*:}
        split=$(split_dir "$d")
        if [ "$d" = rg2c ]; then
            labels=(--images "$split")
        else
            labels=(--images "$split/images" --annotations "$split/annotations")
        fi
        # exit 2 when a board cannot take the model (FINN's dataflow a detector's float
        # resize); its row says why, the others are built and scored
        "$bin" -q deploy "models/$m" --calib "models/data/$d/calib" --eval "$split" \
            --out "$tmp/dep-$m" --json >"$tmp/summary-$m.json" 2>"$tmp/err" || [ $? = 2 ]
        "$bin" -q eval "models/$m" "${labels[@]}" --dump-inputs "$tmp/in-$m" --json >/dev/null
        lite=()
        for b in cpu-tflite coral-devboard; do
            "$py" tests/python/litert_run.py "$tmp/dep-$m/$b" "$tmp/lite-$m-$b" "$tmp/in-$m" >/dev/null
            for r in ref auto; do
                "$bin" -q eval "models/$m" "${labels[@]}" --outputs-from "$tmp/lite-$m-$b/$r" \
                    --json >"$tmp/lite-$m-$b-$r.json"
                lite+=("$b:$r:$tmp/lite-$m-$b-$r.json")
            done
            rm -rf "$tmp/lite-$m-$b"
        done
        "$py" - "$m" "$tmp/summary-$m.json" "${lite[@]}" <<'PY'
import json, sys

m, summary, *lite = sys.argv[1:]
rows = json.load(open(summary))["boards"]
litert = {}
for item in lite:
    board, resolver, path = item.split(":", 2)
    (e,) = json.load(open(path))["metrics"].values()  # one entry: the outputs scored
    litert[(board, resolver)] = e
detector = any(r["metric"] == "map50" for r in rows)
groups = {}
for r in rows:
    if r.get("error"):
        print(f"| {m} | {r['board']} | not built: {r['error'].splitlines()[0].replace('|', '/')} | | | | | | | | |")
        continue
    groups.setdefault((r["target"], r["precision"]), []).append(r)
for (target, precision), rs in groups.items():
    r = rs[0]
    # the issue's rule covers the 8-bit schemes (and a float build should lose nothing);
    # FINN's default w4a4 is a different trade and has no budget here
    budget = None if target == "finn" else 2 if target == "dpu" or (target == "edgetpu" and detector) else 1
    drop = 100 * r["drop"]
    boards = ", ".join(x["board"] for x in rs)
    lb = {"tflite": "cpu-tflite", "edgetpu": "coral-devboard"}.get(target)
    ref = f"{litert[(lb, 'ref')][r['metric']]:.4f}" if lb else "—"
    xnn = f"{litert[(lb, 'auto')][r['metric']]:.4f}" if lb else "—"
    metric = "mAP@0.5" if r["metric"] == "map50" else r["metric"]
    print(f"| {m} | {boards} | {target} {precision} | {metric} | {r['fp32_value']:.4f} | {r['value']:.4f} "
          f"| {drop:+.2f} | {budget or '—'} | {'—' if budget is None else 'yes' if drop <= budget else '**no**'} "
          f"| {ref} | {xnn} |")
PY
        rm -rf "$tmp/dep-$m" "$tmp/in-$m"
    done
} > "$tmp/table.md"
mv "$tmp/table.md" book/src/default_accuracy_results.md
cat book/src/default_accuracy_results.md
