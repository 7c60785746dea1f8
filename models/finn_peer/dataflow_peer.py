"""FINN's hardware layers and estimates beside Trellis' on the same streamlined model.

Usage: dataflow_peer.py BUNDLE OUT.json

BUNDLE is a `trellis compile MODEL --board zcu104-finn` bundle. This runs finn-plus
1.6.1's build steps from `step_convert_to_hw` to `step_generate_estimate_reports` (the
estimate-only flow after streamlining) on the bundle's model_streamlined.onnx (without the
float tail Trellis leaves to the host, see accelerator_part), with the
bundle's specialize_layers_config.json and folding_config.json, for the bundle's clock and
the ZCU104's part, and writes what FINN estimates: per layer its op type, PE/SIMD, data
types, cycles and resources, and FINN's network performance; and, under
`model_dataflow`, what FINN's own layer classes compute from the bundle's
model_dataflow.onnx (the nodes Trellis wrote, read by getCustomOp). Trellis' CI compares its own
estimates with this file (tests/cli/finn.rs).

Environment: models/finn_peer/requirements.txt (finn-plus --no-deps). finn-plus' builder
imports Vivado's simulator (finn.xsi) and torch at module level without using them for
these steps; both are stubbed here.
"""

import json
import os
import sys
import tempfile
import types

for _m in ("finn.xsi", "torch", "torch.nn", "torch.nn.functional"):
    sys.modules[_m] = types.ModuleType(_m)
sys.modules["finn.xsi"].SimEngine = object
sys.modules["torch"].Tensor = type("Tensor", (), {})
sys.modules["torch"].nn = sys.modules["torch.nn"]
sys.modules["torch.nn"].Module = type("Module", (), {})

import finn.builder.build_dataflow_steps as steps  # noqa: E402
import finn.util.settings as settings  # noqa: E402
from finn.builder.build_dataflow_config import DataflowBuildConfig, DataflowOutputType  # noqa: E402
from onnx import TensorProto, helper  # noqa: E402
from qonnx.core.modelwrapper import ModelWrapper  # noqa: E402
from qonnx.custom_op.registry import getCustomOp  # noqa: E402

STEPS = [
    "step_convert_to_hw",
    "step_minimize_bit_width_initial",
    "step_create_dataflow_partition",
    "step_specialize_layers",
    "step_target_fps_parallelization",
    "step_apply_folding_config",
    "step_minimize_bit_width",
    "step_generate_estimate_reports",
]


def accelerator_part(bundle):
    """The bundle's model_streamlined.onnx without the float tail Trellis runs on the host
    (report.json's `host_tail`: a logit scale and bias after the last integer layer), the
    tail's input becoming the graph output. finn-plus' InferElementwiseBinaryOperation
    would put those float nodes on the fabric as FLOAT32 ElementwiseMul/ElementwiseAdd
    layers (one cycle each, no resource model); cut here, FINN estimates the same
    accelerator Trellis builds."""
    report = json.load(open(os.path.join(bundle, "report.json")))
    model = ModelWrapper(os.path.join(bundle, "model_streamlined.onnx"))
    tail = set(report.get("host_tail") or [])
    if not tail:
        return model
    g = model.graph
    nodes = [n for n in g.node if n.name in tail]
    produced = {o for n in nodes for o in n.output}
    # the tail's one input from the accelerator
    (entry,) = {i for n in nodes for i in n.input if i not in produced and model.get_initializer(i) is None}
    for n in nodes:
        g.node.remove(n)
    shape = model.get_tensor_shape(entry)
    for vi in [v for v in g.value_info if v.name == entry]:
        g.value_info.remove(vi)
    g.output.remove(g.output[0])
    g.output.append(helper.make_tensor_value_info(entry, TensorProto.FLOAT, shape))
    return model


def main():
    settings.initialize_dummy_settings()
    bundle, out = sys.argv[1:3]
    report = json.load(open(os.path.join(bundle, "report.json")))
    clock = report["clock_ns"]
    with tempfile.TemporaryDirectory() as work:
        cfg = DataflowBuildConfig(
            output_dir=work,
            synth_clk_period_ns=clock,
            board="ZCU104",
            fpga_part="xczu7ev-ffvc1156-2-e",
            generate_outputs=[DataflowOutputType.ESTIMATE_REPORTS],
            folding_config_file=os.path.join(bundle, "folding_config.json"),
            specialize_layers_config_file=os.path.join(bundle, "specialize_layers_config.json"),
        )
        model = accelerator_part(bundle)
        for s in STEPS:
            model = getattr(steps, s)(model, cfg)
        rep = os.path.join(work, "report")
        cycles = json.load(open(os.path.join(rep, "estimate_layer_cycles.json")))
        res = json.load(open(os.path.join(rep, "estimate_layer_resources.json")))
        perf = json.load(open(os.path.join(rep, "estimate_network_performance.json")))
    layers = {}
    for node in model.graph.node:
        inst = getCustomOp(node)
        attrs = {a: inst.get_nodeattr(a) for a in ("PE", "SIMD") if a in inst.get_nodeattr_types()}
        types_ = {}
        for a in ("inputDataType", "outputDataType", "weightDataType", "accDataType", "InputDataType",
                  "OutputDataType", "lhs_dtype", "rhs_dtype", "out_dtype"):
            if a in inst.get_nodeattr_types():
                types_[a] = str(inst.get_nodeattr(a))
        layers[node.name] = {
            "op_type": node.op_type,
            **attrs,
            **types_,
            "cycles": int(cycles[node.name]),
            "resources": {k: res[node.name][k] for k in ("BRAM_18K", "LUT", "URAM", "DSP")},
        }
    # FINN's own classes on Trellis' model_dataflow.onnx: each node's cycles and resources
    # as FINN computes them from the attributes Trellis wrote
    dm = ModelWrapper(os.path.join(bundle, "model_dataflow.onnx"))
    from_trellis = {}
    for node in dm.graph.node:
        inst = getCustomOp(node)
        r = inst.node_res_estimation("xczu7ev-ffvc1156-2-e")
        from_trellis[node.name] = {
            "op_type": node.op_type,
            "cycles": int(inst.get_exp_cycles()),
            "resources": {k: r[k] for k in ("BRAM_18K", "LUT", "URAM", "DSP")},
        }
    result = {
        "producer": "finn-plus 1.6.1 (" + ", ".join(STEPS) + ")",
        "clock_ns": clock,
        "layers": layers,
        "total": {k: res["total"][k] for k in ("BRAM_18K", "LUT", "URAM", "DSP")},
        "network": perf,
        "model_dataflow": from_trellis,
    }
    with open(out, "w") as f:
        json.dump(result, f, indent=1, sort_keys=False)
        f.write("\n")


if __name__ == "__main__":
    main()
