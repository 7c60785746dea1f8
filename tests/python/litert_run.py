"""Runs the model of a `trellis compile` bundle in LiteRT (ai-edge-litert).

Usage: litert_run.py BUNDLE OUT_DIR INPUT [INPUT ...]
       litert_run.py --batch LIST    (LIST: one "BUNDLE OUT_DIR INPUT" per line)

BUNDLE holds model.tflite and report.json (which gives each input's and output's layout
relative to ONNX). Each INPUT is an .npy file in ONNX layout (f32), or a folder of
input_*.npy files (as `trellis eval --dump-inputs` writes them). For each resolver —
`ref` (BUILTIN_REF, the reference kernels) and `auto` (the default interpreter, with
XNNPACK) — and input k, output j is written as OUT_DIR/<resolver>/output_KKKKK_J.npy in
ONNX layout: the form `trellis eval --outputs-from` reads. For an int8 model with float
I/O, the int8 tensor behind each output is written too (output_KKKKK_J.int8.npy).
Prints a JSON line with the model's I/O and the quantisation of each output; an output
concatenated in float from dequantised int8 tensors (a float tail) has instead the
coarsest of their scales in "float_tail_scale".
"""

import json
import os
import sys

import numpy as np
from ai_edge_litert.interpreter import Interpreter, OpResolverType

RESOLVERS = (("ref", OpResolverType.BUILTIN_REF), ("auto", OpResolverType.AUTO))


def inputs_of(args):
    files = []
    for a in args:
        if os.path.isdir(a):
            files += sorted(
                os.path.join(a, f) for f in os.listdir(a) if f.startswith("input_") and f.endswith(".npy")
            )
        else:
            files.append(a)
    return files


def run_bundle(bundle, out_dir, inputs):
    report = json.load(open(os.path.join(bundle, "report.json")))
    in_info, out_info = report["inputs"][0], report["outputs"]
    model = os.path.join(bundle, "model.tflite")
    desc = {"inputs": len(inputs)}
    for tag, resolver in RESOLVERS:
        it = Interpreter(
            model_path=model,
            experimental_op_resolver_type=resolver,
            experimental_preserve_all_tensors=(tag == "ref"),
            num_threads=1,
        )
        it.allocate_tensors()
        details = {d["name"]: d for d in it.get_tensor_details()}
        ins = it.get_input_details()
        outs = {d["name"]: d for d in it.get_output_details()}
        d = os.path.join(out_dir, tag)
        os.makedirs(d, exist_ok=True)
        quant, tails = {}, {}
        if tag == "ref":
            tails = float_tail_scales(it, details, [o["name"] for o in out_info])
        for k, path in enumerate(inputs):
            x = np.load(path).astype(np.float32)
            x = np.ascontiguousarray(x.transpose(in_info["perm_from_onnx"]))
            q = in_info.get("quantization")
            if q is not None:
                x = np.clip(np.round(x / q["scale"]) + q["zero_point"], -128, 127).astype(np.int8)
            it.set_tensor(ins[0]["index"], x)
            it.invoke()
            for j, o in enumerate(out_info):
                y = it.get_tensor(outs[o["name"]]["index"])
                inv = np.argsort(o["perm_from_onnx"])
                np.save(os.path.join(d, f"output_{k:05d}_{j}.npy"), np.ascontiguousarray(y.transpose(inv)))
                src = details.get(o["name"] + "_int8")
                if tag == "ref" and src is not None:
                    qi = it.get_tensor(src["index"])
                    np.save(os.path.join(d, f"output_{k:05d}_{j}.int8.npy"), np.ascontiguousarray(qi.transpose(inv)))
                    quant[o["name"]] = [float(src["quantization"][0]), int(src["quantization"][1])]
        if quant:
            desc["output_quantization"] = quant
        if tails:
            desc["float_tail_scale"] = tails
    return desc


def float_tail_scales(it, details, names):
    """For each float output computed by a CONCATENATION of DEQUANTIZE results (the float
    tail `separate-scales` leaves), the coarsest scale among the int8 tensors dequantised:
    the unit in which two runs of the model can be compared."""
    ops = it._get_ops_details()
    producer = {int(t): op for op in ops for t in op["outputs"]}
    by_index = {d["index"]: d for d in details.values()}
    out = {}
    for name in names:
        if name + "_int8" in details or name not in details:
            continue
        op = producer.get(details[name]["index"])
        if op is None or op["op_name"] != "CONCATENATION":
            continue
        sources = [producer.get(int(t)) for t in op["inputs"]]
        if all(p is not None and p["op_name"] == "DEQUANTIZE" for p in sources):
            out[name] = max(float(by_index[int(p["inputs"][0])]["quantization"][0]) for p in sources)
    return out


def main():
    if sys.argv[1] == "--batch":
        with open(sys.argv[2]) as f:
            for line in f:
                if line.strip():
                    bundle, out_dir, x = line.split()
                    try:
                        desc = run_bundle(bundle, out_dir, [x])
                    except Exception as e:  # report per bundle, go on with the others
                        desc = {"error": str(e)}
                    desc["bundle"] = bundle
                    print(json.dumps(desc))
        return
    print(json.dumps(run_bundle(sys.argv[1], sys.argv[2], inputs_of(sys.argv[3:]))))


if __name__ == "__main__":
    main()
