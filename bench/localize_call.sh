#!/usr/bin/env bash
# The whole `trellis localize` call (filter, clustering, ghost handling) against the
# straightforward NumPy/SciPy implementation of the same steps (bench/localize_numpy.py), on
# one scene of each preset (seed 0) and the thesis' six spheres, in alternating rounds of the
# same run. Trellis: a fresh process per call (cold, as a user runs it), the median of five
# calls per round; NumPy: in-process, one call per round. Release build; not a test; the
# bunch's NumPy call takes four to five minutes (render and compare in Python).
# Usage: bench/localize_call.sh [ROUNDS]   (needs .venv from .ci/run)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-2}
cargo build --release --quiet --bin trellis
t=target/release/trellis
py=.venv/bin/python
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for p in wall truss bunch; do
    $t -q simulate models/worlds/$p.json --runs 1 --emit-observation "$tmp/$p.json" > /dev/null
done
cp models/worlds/six_spheres_obs.json "$tmp/six_spheres.json"
printf '| scene | fruits (Trellis / NumPy) | Trellis ms | NumPy ms | NumPy / Trellis | filter | clustering | ghost handling |\n'
printf '|---|---|---|---|---|---|---|---|\n'
for s in six_spheres wall truss bunch; do
    : > "$tmp/$s.rs"
    : > "$tmp/$s.np"
    for _ in $(seq "$rounds"); do
        for _ in 1 2 3 4 5; do $t -q localize "$tmp/$s.json" --json >> "$tmp/$s.rs"; echo >> "$tmp/$s.rs"; done
        $py bench/localize_numpy.py "$tmp/$s.json" >> "$tmp/$s.np"
    done
    $py - "$s" "$tmp/$s.rs" "$tmp/$s.np" <<'PY'
import json, sys
import numpy as np
name, rs_path, np_path = sys.argv[1:]
rs = [json.loads(l) for l in open(rs_path) if l.strip()]
nps = [json.loads(l) for l in open(np_path) if l.strip()]
med = lambda xs: float(np.median(xs))
ghost = ("hypotheses", "cover", "verify", "centres")
def stage(runs, names):
    return med([sum(r["stages_ms"].get(n, 0.0) for n in names) for r in runs])
tr, nr = med([r["elapsed_ms"] for r in rs]), med([r["elapsed_ms"] for r in nps])
ratio = lambda n, r: f"{n / r:.0f}x" if r > 0 else "-"
print(f"| {name} | {len(rs[-1]['objects'])} / {len(nps[-1]['objects'])} | {tr:.1f} | {nr:.0f} | {nr / tr:.0f}x | "
      f"{ratio(stage(nps, ['filter']), stage(rs, ['filter']))} | "
      f"{ratio(stage(nps, ['clustering']), stage(rs, ['clustering']))} | "
      f"{ratio(stage(nps, ghost), stage(rs, ghost))} |")
PY
done
