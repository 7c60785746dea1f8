#!/usr/bin/env bash
# The zoo's accuracy under each 8-bit scheme, for the book: every model quantised with the
# default observer (auto, with the configuration it chose) and with its scheme's own, on
# the committed calibration tiles, and evaluated on the committed test split, FP32 beside
# the target. Writes book/src/quantisation_results.md.
# Release build; not a test. Usage: bench/quant_zoo.sh (needs .venv for nothing: pure Rust)
set -euo pipefail
. "$(dirname "$0")/zoo.sh"
{
    echo '| model | scheme | observer | worst output SQNR (dB) | metric | FP32 | int8 | drop |'
    echo '|---|---|---|---|---|---|---|---|'
    for pair in "${ZOO[@]}"; do
        m=${pair%%:*}
        d=${pair##*:}
        for s in tflite tensorrt dpu; do
          for method in auto own; do
            case "$method:$s" in
                own:tflite) flag=(--method minmax) ;;
                own:tensorrt) flag=(--method entropy) ;;
                own:dpu) flag=(--method diffs) ;;
                *) flag=() ;;
            esac
            "$bin" quantize "models/$m" --calib "models/data/$d/calib" --scheme "$s" "${flag[@]}" \
                --eval "models/data/$d/test32" --out "$tmp/$m-$s" --json >"$tmp/r.json"
            python3 - "$m" "$s" "$tmp/r.json" <<'PY'
import json, sys
m, s, path = sys.argv[1:]
r = json.load(open(path))
observer = f"auto: {r['auto']['winner']}" if "auto" in r else f"{r['method']} (own)"
worst = min((o["sqnr_db"] if o["sqnr_db"] is not None else float("inf")) for o in r["outputs"])
e = r["eval"]
key = "map50" if "map50" in e["fp32"] else "balanced_accuracy"
label = "mAP@0.5" if key == "map50" else "balanced accuracy"
print(f"| {m} | {s} | {observer} | {worst:.1f} | {label} | {e['fp32'][key]:.3f} | {e[s][key]:.3f} | {e['drop'][key]:+.3f} |")
if key == "map50":
    # at the card's FP32-tuned threshold, the one rule of eval, quantize --eval and deploy
    print(f"| | | | | F1 @ {e[s]['threshold']:.2f} | {e['fp32']['f1']:.3f} | {e[s]['f1']:.3f} | {e['drop']['f1']:+.3f} |")
PY
          done
        done
    done
} > book/src/quantisation_results.md
cat book/src/quantisation_results.md
