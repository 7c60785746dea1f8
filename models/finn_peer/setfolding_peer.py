"""FINN's SetFolding beside Trellis' --target-fps folding, on the same streamlined model.

Usage: setfolding_peer.py OUT.json NAME=BUNDLE@FPS...

Each BUNDLE is a `trellis compile MODEL --board zcu104-finn --target-fps FPS` bundle. This
runs finn-plus 1.6.1's build steps from `step_convert_to_hw` through
`step_target_fps_parallelization` (FINN's SetFolding with its two-pass relaxation, for the
bundle's clock) on the bundle's model_streamlined.onnx (its accelerator part, as
dataflow_peer.py cuts it) and writes, per NAME@FPS, FINN's PE
and SIMD of every layer. tests/cli/finn.rs compiles the same models at the same targets
and requires Trellis' folding_config.json to give every layer the same PE and SIMD.

Environment and stubs as dataflow_peer.py.
"""

import json
import os
import sys
import tempfile

# dataflow_peer stubs what finn-plus' builder imports without using (Vivado's simulator,
# torch) before it imports the builder
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dataflow_peer import accelerator_part  # noqa: E402

import finn.builder.build_dataflow_steps as steps  # noqa: E402
import finn.util.settings as settings  # noqa: E402
from finn.builder.build_dataflow_config import DataflowBuildConfig, DataflowOutputType  # noqa: E402
from qonnx.custom_op.registry import getCustomOp  # noqa: E402

STEPS = [
    "step_convert_to_hw",
    "step_minimize_bit_width_initial",
    "step_create_dataflow_partition",
    "step_specialize_layers",
    "step_target_fps_parallelization",
]


def fold(bundle, fps):
    report = json.load(open(os.path.join(bundle, "report.json")))
    with tempfile.TemporaryDirectory() as work:
        cfg = DataflowBuildConfig(
            output_dir=work,
            synth_clk_period_ns=report["clock_ns"],
            board="ZCU104",
            fpga_part="xczu7ev-ffvc1156-2-e",
            generate_outputs=[DataflowOutputType.ESTIMATE_REPORTS],
            target_fps=fps,
            specialize_layers_config_file=os.path.join(bundle, "specialize_layers_config.json"),
        )
        model = accelerator_part(bundle)
        for s in STEPS:
            model = getattr(steps, s)(model, cfg)
    layers = {}
    for node in model.graph.node:
        inst = getCustomOp(node)
        layers[node.name] = {a: inst.get_nodeattr(a) for a in ("PE", "SIMD") if a in inst.get_nodeattr_types()}
    return layers


def main():
    settings.initialize_dummy_settings()
    out, cases = sys.argv[1], sys.argv[2:]
    result = {"producer": "finn-plus 1.6.1 (" + ", ".join(STEPS) + ")", "cases": {}}
    for case in cases:
        name, rest = case.split("=", 1)
        bundle, fps = rest.rsplit("@", 1)
        result["cases"][f"{name}@{fps}"] = fold(bundle, float(fps))
    with open(out, "w") as f:
        json.dump(result, f, indent=1, sort_keys=False)
        f.write("\n")


if __name__ == "__main__":
    main()
