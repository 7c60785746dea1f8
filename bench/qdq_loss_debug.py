#!/usr/bin/env python3
"""onnxruntime's qdq_loss_debug beside `trellis quantize --max-drop` on one model.

onnxruntime's tool compares, tensor by tensor, the float model's activations with the Q/DQ
model's on some inputs: `xmodel_err` is the SQNR of the Q/DQ model's tensor against the
float one (error accumulated from the input on), `qdq_err` the SQNR of one Q/DQ pair's own
rounding (the error that tensor's quantisation injects). Trellis' `--max-drop` ranks layers
by sensitivity instead: the outputs' SQNR gain when that layer alone stays in float. This
prints where the layers Trellis kept in float, and its most sensitive ones, stand in
onnxruntime's two rankings (markdown, for the book).

Usage: qdq_loss_debug.py MODEL.onnx QDQ.onnx INPUTS_DIR REPORT.json
  QDQ.onnx: `trellis quantize … --format qdq` (model_qdq.onnx); INPUTS_DIR: *.npy inputs
  (`trellis eval … --dump-inputs`); REPORT.json: `trellis quantize … --max-drop D --eval DIR`.
Not a test; the book's table comes from bench/max_drop.sh.
"""
import glob
import json
import shutil
import sys
import tempfile

import numpy as np
from onnxruntime.quantization import CalibrationDataReader
from onnxruntime.quantization.qdq_loss_debug import (
    collect_activations,
    compute_activation_error,
    create_activation_matching,
    modify_model_output_intermediate_tensors,
)


class Reader(CalibrationDataReader):
    def __init__(self, files, name):
        self.files, self.name, self.i = files, name, 0

    def get_next(self):
        if self.i == len(self.files):
            return None
        x = np.load(self.files[self.i]).astype(np.float32)
        self.i += 1
        return {self.name: x}

    def rewind(self):
        self.i = 0


def main():
    model, qdq, inputs, report_path = sys.argv[1:5]
    files = sorted(glob.glob(f"{inputs}/*.npy"))[:8]
    import onnx

    name = onnx.load(model).graph.input[0].name
    tmp = tempfile.mkdtemp()
    aug_f, aug_q = f"{tmp}/float.onnx", f"{tmp}/qdq.onnx"
    # onnxruntime pairs a tensor X with its Q/DQ'd copy by name: "X_DequantizeLinear_Output"
    # (its quantize_static's naming); Trellis names the pair's output "X_dequantized"
    q = onnx.load(qdq)
    renames = {
        o: o[: -len("_dequantized")] + "_DequantizeLinear_Output"
        for n in q.graph.node
        if n.op_type == "DequantizeLinear"
        for o in n.output
        if o.endswith("_dequantized")
    }
    for n in q.graph.node:
        n.input[:] = [renames.get(i, i) for i in n.input]
        n.output[:] = [renames.get(o, o) for o in n.output]
    for o in q.graph.output:
        o.name = renames.get(o.name, o.name)
    renamed = f"{tmp}/qdq_renamed.onnx"
    onnx.save(q, renamed)
    modify_model_output_intermediate_tensors(model, aug_f)
    modify_model_output_intermediate_tensors(renamed, aug_q)
    float_acts = collect_activations(aug_f, Reader(files, name))
    qdq_acts = collect_activations(aug_q, Reader(files, name))
    errors = compute_activation_error(create_activation_matching(qdq_acts, float_acts))
    shutil.rmtree(tmp)

    report = json.load(open(report_path))
    # node name -> its reported output value (fused activations report the activation)
    value_of = {l["node"]: l["value"] for l in report["layers"]}
    xmodel = sorted(
        (e["xmodel_err"], t) for t, e in errors.items() if "xmodel_err" in e
    )
    qdq_err = sorted((e["qdq_err"], t) for t, e in errors.items() if "qdq_err" in e)
    rank_x = {t: i + 1 for i, (_, t) in enumerate(xmodel)}
    rank_q = {t: i + 1 for i, (_, t) in enumerate(qdq_err)}
    m = report["max_drop"]
    kept = {k["node"] for k in m["kept_float"]}

    # a layer whose activation the target fuses is reported at the activation's output
    fm = onnx.load(model).graph
    out_of = {n.name: n.output[0] for n in fm.node}
    readers = {}
    for n in fm.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)

    def value(node):
        if node in value_of:
            return value_of[node]
        out = out_of.get(node)
        r = readers.get(out, [])
        if len(r) == 1 and r[0].op_type in ("Relu", "Clip"):
            return r[0].output[0]
        return out

    print(
        f"{len(errors)} tensors matched on {len(files)} inputs; "
        f"{len(xmodel)} with xmodel_err, {len(qdq_err)} with qdq_err"
    )
    print()
    print(
        "| layer (trellis sensitivity rank) | kept by `--max-drop` | gain (dB) | "
        "xmodel_err (dB), rank of worst | qdq_err (dB), rank of worst |"
    )
    print("|---|---|---|---|---|")
    for i, s in enumerate(m["sensitivity"]):
        v = value(s["node"])
        e = errors.get(v, {})
        xs = f"{e['xmodel_err']:.1f} ({rank_x[v]} of {len(xmodel)})" if "xmodel_err" in e else "-"
        qs = f"{e['qdq_err']:.1f} ({rank_q[v]} of {len(qdq_err)})" if "qdq_err" in e else "-"
        print(
            f"| {s['node']} ({i + 1}) | {'yes' if s['node'] in kept else ''} | "
            f"{s['gain_db']:+.2f} | {xs} | {qs} |"
        )
    print()
    print("onnxruntime's five worst by xmodel_err:", ", ".join(f"{t} ({d:.1f})" for d, t in xmodel[:5]))
    print()
    print("onnxruntime's five worst by qdq_err:", ", ".join(f"{t} ({d:.1f})" for d, t in qdq_err[:5]))


if __name__ == "__main__":
    main()
