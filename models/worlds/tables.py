"""Markdown rows from `trellis simulate --json` reports (used by experiments.sh).

usage: tables.py rows LABEL ESTIMATOR < report.json
       tables.py sweep FILE.json
"""
import json
import sys


def rows(label, which):
    v = json.load(sys.stdin)
    for r in v if isinstance(v, list) else [v]:
        m = r[which]
        name = label or r["config"]
        print(
            f"| {name} | {m['mae'] * 1e3:.2f} | {m['mse'] * 1e6:.1f} | {m['rmse'] * 1e3:.2f} "
            f"| {m['mape']:.2f} | {m['euclidean'] * 1e3:.2f} | {m['lost']} |"
        )


def sweep(path):
    v = json.load(open(path))["sweep"]
    levels = [0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5]
    configs = sorted({r["config"] for r in v}, key=lambda c: int(c.split(".")[1]))
    print("| initial error (cm) | " + " | ".join(f"{c}: Eucl. (mm) / MAPE (%)" for c in configs) + " |")
    print("|---" * (len(configs) + 1) + "|")
    for e in levels:
        cells = []
        for c in configs:
            m = next(r["metrics"] for r in v if r["config"] == c and abs(r["initial_error"] - e) < 1e-9)
            cells.append(f"{m['euclidean'] * 1e3:.1f} / {m['mape']:.1f}")
        print(f"| {e * 100:.0f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if sys.argv[1] == "rows":
        rows(sys.argv[2], sys.argv[3])
    else:
        sweep(sys.argv[2])
