#!/usr/bin/env bash
# MonoVisual3DFilter per view: Trellis (1 and 2 threads) vs the vectorised NumPy peer of
# Algorithm 1 (bench/mv3d_numpy.py), same observation and grids, same run; and the BVE step.
# Release build; not a test. Usage: bench/localise.sh [ITERS]   (needs .venv from .ci/run)
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${1:-5}
cargo build --release -p trellis-bench --quiet
obs=models/worlds/six_spheres_obs.json
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
printf '| grid | cells | kernel | NumPy ms/view | Trellis 1 thread | Trellis 2 threads | NumPy / Trellis (2 threads) |\n'
printf '|---|---|---|---|---|---|---|\n'
# the default domain of the first view (it looks along +x from (0, 0, 0.5)): 129³ cells at
# 1 cm; and a 0.5 m cube around the fruits
for g in "default-domain|0,-0.645,-0.145|1.29,0.645,1.145" "0.5-m-cube|0.75,-0.25,0.25|1.25,0.25,0.75"; do
    IFS='|' read -r name lo hi <<<"$g"
    for k in gaussian square; do
        np=$(.venv/bin/python bench/mv3d_numpy.py "$obs" "$lo" "$hi" 0.01 "$k" 0.5 "$tmp/s.npy" --time "$iters")
        t1=$(target/release/localise-bench "$obs" "$lo" "$hi" 0.01 "$k" 0.5 1 "$iters")
        t2=$(target/release/localise-bench "$obs" "$lo" "$hi" 0.01 "$k" 0.5 2 "$iters")
        .venv/bin/python - "$name" "$k" "$np" "$t1" "$t2" <<'PY'
import json, sys
name, k, np, t1, t2 = sys.argv[1], sys.argv[2], *map(json.loads, sys.argv[3:])
n = np["seconds_per_view"] * 1e3
print(f"| {name} | {t1['cells']} | {k} | {n:.1f} | {t1['ms_per_view']:.2f} | {t2['ms_per_view']:.2f} | {n / t2['ms_per_view']:.1f}x |")
PY
    done
done
printf '\n| BVE experiment | ms per step (two starts of the augmented Lagrangian) |\n|---|---|\n'
for e in E2.1 E2.5 E2.6 E2.10; do
    j=$(target/release/localise-bench --bve models/worlds/bve_single.json "$e" 20)
    .venv/bin/python -c "import json,sys; j=json.loads(sys.argv[1]); print(f\"| {j['experiment']} | {j['ms_per_step']:.3f} |\")" "$j"
done
