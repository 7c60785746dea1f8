"""FINN's own streamlining beside Trellis' on the same QONNX models (developer-side).

Usage: streamline_peer.py WORK OUT.json

WORK holds <name>.onnx QONNX models with <name>.in.npy inputs and <name>.out.npy (qonnx's
outputs of the original) and <name>.trellis.json (the `report.json` of
`trellis compile <name>.onnx --board zcu104-finn`). For each model this runs the
transformations of finn-plus 1.6.1's `step_qonnx_to_finn`, `step_tidy_up` and
`step_streamline` (the builder module itself imports Vivado's simulator, so its steps are
replayed here in their order) and, for a classifier of two classes or more, the head of
FINN's end-to-end flows (`InsertTopK` with k = 1, `AbsorbScalarMulAddIntoTopK`) as
Trellis' FINN board adds it; counts the nodes FINN leaves by op type, and executes FINN's
streamlined model with qonnx on the same inputs, one image at a time, against qonnx's
outputs of the original. Writes one JSON object per model: FINN's op counts, Trellis' op
counts, and for each the images whose class changed and, where it still outputs logits,
the largest logit difference.
Environment: models/finn_peer/requirements.txt (finn-plus installed --no-deps; no torch,
no Vivado).
"""

import json
import os
import sys

import numpy as np
import onnx

import finn.util.settings as settings
import qonnx.core.onnx_exec as qexec
import qonnx.custom_op.general.quantavgpool2d as qavgpool
from finn.transformation.qonnx.convert_qonnx_to_finn import ConvertQONNXtoFINN
from finn.transformation.qonnx.quant_act_to_multithreshold import default_filter_function_generator
from finn.transformation.streamline import Streamline
from finn.transformation.streamline import absorb
from finn.transformation.streamline.reorder import MakeMaxPoolNHWC
from qonnx.core.modelwrapper import ModelWrapper
from qonnx.transformation.bipolar_to_xnor import ConvertBipolarMatMulToXnorPopcount
from qonnx.transformation.fold_constants import FoldConstants
from qonnx.transformation.general import (
    GiveReadableTensorNames,
    GiveUniqueNodeNames,
    RemoveStaticGraphInputs,
    RemoveUnusedTensors,
)
from qonnx.transformation.infer_data_layouts import InferDataLayouts
from qonnx.transformation.infer_datatypes import InferDataTypes
from qonnx.transformation.infer_shapes import InferShapes
from qonnx.transformation.insert_topk import InsertTopK
from qonnx.transformation.lower_convs_to_matmul import LowerConvsToMatMul
from qonnx.util.cleanup import cleanup_model

# qonnx runs standard nodes in onnxruntime models stamped by onnx.helper (IR 14 with onnx
# 1.23; onnxruntime 1.31 reads up to 13)
# (the executor's own models, and the ones FINN's QuantAvgPool2d builds for its pooling)
_make = qexec.qonnx_make_model
qexec.qonnx_make_model = lambda graph, **kw: _make(graph, ir_version=8, **kw)
qavgpool.qonnx_make_model = qexec.qonnx_make_model


def finn_streamline(model):
    model = cleanup_model(model)
    model = model.transform(
        ConvertQONNXtoFINN(filter_function=default_filter_function_generator(max_multithreshold_bit_width=8))
    )
    model = model.transform(InferShapes())
    model = model.transform(FoldConstants())
    model = model.transform(GiveUniqueNodeNames())
    model = model.transform(GiveReadableTensorNames())
    model = model.transform(InferDataTypes())
    model = model.transform(RemoveStaticGraphInputs())
    model = model.transform(absorb.AbsorbScalarBiasIntoMultiThreshold())
    model = model.transform(Streamline())
    if model.get_nodes_by_op_type("Conv"):
        model = model.transform(LowerConvsToMatMul())
        model = model.transform(MakeMaxPoolNHWC())
        model = model.transform(absorb.AbsorbTransposeIntoMultiThreshold())
        model = model.transform(MakeMaxPoolNHWC())
        model = model.transform(absorb.AbsorbConsecutiveTransposes())
    model = model.transform(ConvertBipolarMatMulToXnorPopcount())
    model = model.transform(Streamline())
    if model.get_tensor_shape(model.graph.output[0].name)[-1] > 1:
        model = model.transform(InsertTopK(k=1))
    model = model.transform(absorb.AbsorbScalarMulAddIntoTopK())
    model = model.transform(InferShapes())
    model = model.transform(InferDataLayouts())
    model = model.transform(RemoveUnusedTensors())
    return model


def run(model, x):
    name = model.graph.input[0].name
    outs = [qexec.execute_onnx(model, {name: xi})[model.graph.output[0].name] for xi in x]
    return np.stack(outs).astype(np.float32)


def compare(got, want):
    """Classes changed (and the largest logit difference while `got` is logits); `got`
    of one column against several classes is a TopK's class index."""
    classes = want.shape[-1]
    w = want.reshape(-1, classes)
    if classes == 1:
        g = got.reshape(-1, 1)
        changed = np.nonzero(np.sign(g[:, 0]) != np.sign(w[:, 0]))[0]
    elif got.size == w.shape[0]:
        return {"class_changed": [int(i) for i in np.nonzero(got.reshape(-1) != w.argmax(1))[0]]}
    else:
        g = got.reshape(-1, classes)
        changed = np.nonzero(g.argmax(1) != w.argmax(1))[0]
    return {"max_logit_diff": float(np.abs(g - w).max()), "class_changed": [int(i) for i in changed]}


def main():
    settings.initialize_dummy_settings()
    work, out = sys.argv[1:3]
    results = {}
    for f in sorted(os.listdir(work)):
        if not f.endswith(".trellis.json"):
            continue
        name = f[: -len(".trellis.json")]
        model = ModelWrapper(os.path.join(work, f"{name}.onnx"))
        x = np.load(os.path.join(work, f"{name}.in.npy"))
        want = np.load(os.path.join(work, f"{name}.out.npy"))
        with open(os.path.join(work, f)) as fh:
            report = json.load(fh)
        trellis_out = np.load(os.path.join(work, f"{name}.trellis_out.npy"))
        results[name] = {
            "trellis_ops": report["streamlined_ops"],
            "trellis": compare(trellis_out, want),
        }
        try:
            finn = finn_streamline(model)
        except Exception as e:  # FINN's own failure is a result
            results[name]["finn_error"] = f"{type(e).__name__}: {e}"
            print(name, json.dumps(results[name]))
            continue
        counts = {}
        for n in finn.graph.node:
            counts[n.op_type] = counts.get(n.op_type, 0) + 1
        results[name]["finn_ops"] = dict(sorted(counts.items()))
        results[name]["finn"] = compare(run(finn, x), want)
        print(name, json.dumps(results[name]))
    with open(out, "w") as fh:
        json.dump(results, fh, indent=1, sort_keys=True)
        fh.write("\n")


if __name__ == "__main__":
    main()
