#!/usr/bin/env bash
# FINN's streamlining beside Trellis' (developer-side; results committed in
# models/finn_peer/streamline_counts.json and the book's Streamlining chapter).
#
#   python3 -m venv /tmp/finnvenv && /tmp/finnvenv/bin/pip install -r requirements.txt \
#     && /tmp/finnvenv/bin/pip install --no-deps -r models/finn_peer/requirements.txt \
#       -r models/finn_peer/requirements-dataflow.txt
#   FINN_PYTHON=/tmp/finnvenv/bin/python models/finn_peer/run.sh
#
# Models: the five streamlining networks of tests/python/qonnx_cases.py, the RG2C CNV
# quantised by `trellis quantize --scheme nbit --format qonnx` at w4a4, w2a2 and w1a1
# (rg2c_cnv_ptq_*), and the three Brevitas-trained zoo models (models/rg2c_*_w*a*).
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${FINN_PYTHON:?set FINN_PYTHON to the venv with finn-plus}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# TRELLIS=path/to/trellis uses that binary instead of a release build
trellis=${TRELLIS:-target/release/trellis}
[ -n "${TRELLIS:-}" ] || cargo build -q --release
"$py" tests/python/qonnx_cases.py networks "$work" > /dev/null
"$py" - "$work" <<'PY'
import numpy as np, shutil, sys
work = sys.argv[1]
rng = np.random.default_rng(3)
x = [np.load("models/rg2c_cnv/sample.input.npy")] + [rng.normal(0, 1, (1, 3, 32, 32)).astype(np.float32) for _ in range(15)]
np.save(f"{work}/rg2c_inputs.npy", np.stack(x))
PY
for p in "4 4" "2 2" "1 1"; do
  set -- $p
  name=rg2c_cnv_ptq_w$1a$2
  $trellis quantize models/rg2c_cnv --scheme nbit --weight-bits "$1" --act-bits "$2" \
    --calib models/data/rg2c/calib --format qonnx --out "$work/q_$name" > /dev/null
  cp "$work/q_$name/model_qonnx.onnx" "$work/$name.onnx"
  cp "$work/rg2c_inputs.npy" "$work/$name.in.npy"
done
for name in rg2c_cnv_w1a1 rg2c_cnv_w2a2 rg2c_mobilenetv1_w4a4; do
  cp "models/$name/model.onnx" "$work/$name.onnx"
  cp "$work/rg2c_inputs.npy" "$work/$name.in.npy"
done
for f in "$work"/*.in.npy; do
  name=$(basename "$f" .in.npy)
  [ -f "$work/$name.out.npy" ] || "$py" - "$work" "$name" <<'PY'
import sys, numpy as np, onnx
sys.path.insert(0, "tests/python")
import qonnx_cases as qc
work, name = sys.argv[1:3]
np.save(f"{work}/{name}.out.npy", qc.execute(onnx.load(f"{work}/{name}.onnx"), np.load(f"{work}/{name}.in.npy")))
PY
  $trellis compile "$work/$name.onnx" --board zcu104-finn --out "$work/b_$name" > /dev/null
  cp "$work/b_$name/report.json" "$work/$name.trellis.json"
  "$py" - "$work" "$name" <<'PY'
import sys, numpy as np, onnx
sys.path.insert(0, "tests/python")
import qonnx_cases as qc
work, name = sys.argv[1:3]
m = onnx.load(f"{work}/b_{name}/model_streamlined.onnx")
np.save(f"{work}/{name}.trellis_out.npy", qc.execute(m, np.load(f"{work}/{name}.in.npy")))
PY
done
"$py" models/finn_peer/streamline_peer.py "$work" models/finn_peer/streamline_counts.json

# FINN's hardware layers and estimates beside Trellis' (models/finn_peer/dataflow/): each
# trained model compiled with Trellis' automatic folding, whose folding_config.json is
# kept as <name>.folding.json; FINN runs its estimate-only steps on the bundle's
# model_streamlined.onnx with that folding and writes <name>.finn.json, which
# tests/cli/finn.rs compares with Trellis' estimates layer by layer. rg2c_mobilenetv1_ptq
# is the float MobileNet v1 quantised post-training (w4a4 n-bit, the board's default):
# its global average pool is FINN's GlobalAccPool, its standalone thresholds on integers
# have FINN's minimised threshold types. resnet_w4a4 is the residual block of
# tests/python/qonnx_cases.py (its fork a DuplicateStreams, its join an ElementwiseAdd).
for name in rg2c_cnv_w1a1 rg2c_cnv_w2a2 rg2c_mobilenetv1_w4a4 rg2c_mobilenetv1_ptq resnet_w4a4; do
  case $name in
    *_ptq) $trellis compile "models/${name%_ptq}" --board zcu104-finn \
             --calib models/data/rg2c/calib --out "$work/d_$name" > /dev/null ;;
    resnet_*) $trellis compile "$work/$name.onnx" --board zcu104-finn --out "$work/d_$name" > /dev/null ;;
    *) $trellis compile "models/$name" --board zcu104-finn --out "$work/d_$name" > /dev/null ;;
  esac
  cp "$work/d_$name/folding_config.json" "models/finn_peer/dataflow/$name.folding.json"
  "$py" models/finn_peer/dataflow_peer.py "$work/d_$name" "models/finn_peer/dataflow/$name.finn.json"
done

# FINN's SetFolding beside Trellis' --target-fps folding (models/finn_peer/dataflow/
# target_fps.finn.json): each model compiled at each target, FINN folding the bundle's
# model_streamlined.onnx for the same target; tests/cli/finn.rs requires the same PE and
# SIMD on every layer. (The MobileNet above ~20,000 FPS is left out: FINN then switches
# its first sliding window to parallel_window mode, which this backend does not build.)
cases=()
for spec in "rg2c_cnv_w1a1 1000" "rg2c_cnv_w1a1 5000" "rg2c_cnv_w1a1 30000" \
    "rg2c_cnv_w2a2 2000" "rg2c_cnv_w2a2 20000" "rg2c_mobilenetv1_w4a4 3000" \
    "rg2c_mobilenetv1_w4a4 20000" "rg2c_mobilenetv1_ptq 5000" "resnet_w4a4 50000" \
    "resnet_w4a4 200000"; do
  set -- $spec
  d="$work/t_$1_$2"
  case $1 in
    *_ptq) $trellis compile "models/${1%_ptq}" --board zcu104-finn --calib models/data/rg2c/calib \
             --target-fps "$2" --out "$d" > /dev/null ;;
    resnet_*) $trellis compile "$work/$1.onnx" --board zcu104-finn --target-fps "$2" --out "$d" > /dev/null ;;
    *) $trellis compile "models/$1" --board zcu104-finn --target-fps "$2" --out "$d" > /dev/null ;;
  esac
  cases+=("$1=$d@$2")
done
"$py" models/finn_peer/setfolding_peer.py models/finn_peer/dataflow/target_fps.finn.json "${cases[@]}"
