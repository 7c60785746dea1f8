#!/usr/bin/env bash
# `trellis deploy` against the separate runs it replaces, for the book: for the tomato SSD
# and RetinaNet, the wall time of one `deploy` to every board against one `compile --board`
# per board, and with --eval against those compiles plus one `eval --board` per board and
# one FP32 `eval` (the runs a user made before `deploy`), with the ratio. Release build,
# default threads; not a test.
# Usage: bench/deploy.sh   (writes book/src/deploy_results.md)
set -euo pipefail
. "$(dirname "$0")/zoo.sh"
calib=models/data/tomato/calib
test=models/data/tomato/test32
# The boards `--boards all` means, from an untimed warm-up run (which also fills the
# page cache for both sides alike).
boards=$("$bin" -q deploy models/tomato_retinanet --calib "$calib" --out "$tmp/warm" --json |
    "$py" -c 'import json, sys; print(" ".join(b["board"] for b in json.load(sys.stdin)["boards"]))')
now() { date +%s.%N; }
seconds() { "$py" -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$1" "$2"; }
ratio() { "$py" -c "import sys; print(f'{float(sys.argv[1]) / float(sys.argv[2]):.1f}×')" "$1" "$2"; }
{
    echo "| model | work | separate runs (s) | \`deploy\` (s) | separate / deploy |"
    echo '|---|---|---|---|---|'
    for m in tomato_ssd_mobilenetv2 tomato_retinanet; do
        for work in bundles eval; do
            t0=$(now)
            for b in $boards; do
                "$bin" -q compile "models/$m" --board "$b" --calib "$calib" --out "$tmp/sep/$b" >/dev/null
                if [ "$work" = eval ]; then
                    "$bin" -q eval "models/$m" --board "$b" --calib "$calib" \
                        --images "$test/images" --annotations "$test/annotations" --json >/dev/null
                fi
            done
            if [ "$work" = eval ]; then
                "$bin" -q eval "models/$m" --images "$test/images" \
                    --annotations "$test/annotations" --json >/dev/null
            fi
            t1=$(now)
            extra=()
            [ "$work" = eval ] && extra=(--eval "$test")
            "$bin" -q deploy "models/$m" --calib "$calib" "${extra[@]}" --out "$tmp/dep" >/dev/null
            t2=$(now)
            for b in $boards; do diff -r "$tmp/sep/$b" "$tmp/dep/$b" >/dev/null; done
            sep=$(seconds "$t0" "$t1")
            dep=$(seconds "$t1" "$t2")
            label="bundles for $(echo $boards | wc -w) boards"
            [ "$work" = eval ] && label="$label + \`--eval\` (32 tiles)"
            echo "| $m | $label | $sep | $dep | $(ratio "$sep" "$dep") |"
            rm -rf "$tmp/sep" "$tmp/dep"
        done
    done
} | tee book/src/deploy_results.md
