#!/usr/bin/env bash
# Reproduces the localisation tables and plots of book/src/localisation.md from the world
# files in this folder (release build; about two minutes on two cores).
# Usage: models/worlds/experiments.sh > /tmp/tables.md   (needs .venv from .ci/run)
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release --quiet
t=target/release/trellis
py=.venv/bin/python
w=models/worlds
fmt() { "$py" models/worlds/tables.py rows "$1" "$2"; }
head='| configuration | MAE (mm) | MSE (mm²) | RMSE (mm) | MAPE (%) | Euclidean (mm) | lost |
|---|---|---|---|---|---|---|'

echo "### Six spheres, no noise (1 run: the simulation is deterministic)"
echo "$head"
for k in square gaussian; do for c in weighted geometric; do
    $t simulate $w/six_spheres.json --runs 1 --kernel $k --centre $c --json | fmt "$k, $c" histogram
done; done
$t simulate $w/six_spheres.json --runs 1 --keep-ghosts --json | fmt "gaussian, weighted, ghosts kept (thesis k-means)" histogram

echo
echo "### Six spheres with noise (box σ = 0.05 × size, 2 % drops, kernel σ = size/3; 100 runs)"
echo "$head"
for k in square gaussian; do for c in weighted geometric; do
    $t simulate $w/six_spheres_noisy.json --runs 100 --kernel $k --centre $c --json | fmt "$k, $c" histogram
done; done
$t simulate $w/six_spheres_noisy.json --runs 100 --keep-ghosts --json | fmt "gaussian, weighted, ghosts kept" histogram

echo
echo "### BVE + EKF, experiments E2.1–E2.10 (100 runs each, 50 views, 10 cm initial error)"
echo "$head"
$t simulate $w/bve_single.json --method ekf --runs 100 $(for i in $(seq 1 10); do echo --experiment E2.$i; done) --json | fmt "" ekf

echo
echo "### Ensemble on the noisy six-sphere scene (E2.5 BVE per fruit; 100 runs)"
echo "$head"
r=$($t simulate $w/six_spheres_ensemble.json --method ensemble --runs 100 --json)
echo "$r" | fmt "histogram filter" histogram
echo "$r" | fmt "BVE + EKF" ekf
echo "$r" | fmt "ensemble, every fruit" ensemble
echo "$r" | fmt "ensemble, fruits the filter found" ensemble_common

mkdir -p book/src/img
$t simulate $w/bve_single.json --method ekf --runs 10 --experiment E2.1 --experiment E2.5 \
    --experiment E2.6 --experiment E2.10 --sweep-initial-error 0:0.5:0.01 \
    --plot book/src/img/recoverability.svg --json > /tmp/recoverability.json
echo
echo "### Recoverability (10 runs per level; book/src/img/recoverability.svg)"
"$py" models/worlds/tables.py sweep /tmp/recoverability.json

echo
echo "### Generated scenes (100 per preset, seed 0): recall, lost / findable, spurious per scene, Euclidean (mm)"
for p in truss bunch wall truss_noisy bunch_noisy wall_noisy; do
    $t simulate $w/$p.json --runs 100 --method ensemble --json | "$py" -c "
import json, sys
d = json.load(sys.stdin)
for k, name in [('histogram', 'histogram filter'), ('ekf', 'EKF (boxes)'), ('ensemble', 'ensemble')]:
    h = d[k]; print('| $p | %s | %.1f %% | %d / %d | %.2f | %.2f |' % (name, 100 * h['recall'], h['lost'], h['findable'], h['spurious'] / 100, 1e3 * h['euclidean']))"
    $t simulate $w/$p.json --runs 100 --keep-ghosts --json | "$py" -c "
import json, sys
h = json.load(sys.stdin)['histogram']
print('| $p | thesis k-means | %.1f %% | %d / %d | %.2f | %.2f |' % (100 * h['recall'], h['lost'], h['findable'], h['spurious'] / 100, 1e3 * h['euclidean']))"
done
