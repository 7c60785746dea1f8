#!/usr/bin/env bash
# Perception post-processing vs the network: card-driven decoding + NMS for 1000 tiles and
# Pascal VOC metrics (with the 1 % confidence sweep) over them, against the FP32
# interpreter's time for one tile, per detector of the zoo. Release build; not a test.
# Usage: bench/post.sh [TILES] [THREADS]
set -euo pipefail
cd "$(dirname "$0")/.."
tiles=${1:-1000}
threads=${2:-1}
cargo build --release -p trellis-bench --quiet
printf '| detector | detections / tile | network ms / tile | decode + NMS ms / tile | metrics ms for %s tiles | post-processing / network |\n' "$tiles"
printf '|---|---|---|---|---|---|\n'
for pair in tomato_retinanet:tomato tomato_ssd_mobilenetv2:tomato vineyard_yolov4tiny:vineyard; do
    m=${pair%%:*}
    d=${pair##*:}
    img=$(ls models/data/$d/test32/images/test/*.png | head -1)
    stem=$(basename "$img" .png)
    j=$(target/release/post-bench "models/$m" "$img" "models/data/$d/test32/annotations/test/$stem.xml" "$tiles" "$threads")
    python3 - "$m" "$j" <<'PY'
import json, sys
m, j = sys.argv[1], json.loads(sys.argv[2])
print(f"| {m} | {j['detections_per_tile']} | {j['network_ms_per_tile']:.1f} | {j['decode_nms_ms_per_tile']:.3f} | {j['metrics_ms_total']:.1f} | {100 * j['post_share_of_network']:.2f} % |")
PY
done
