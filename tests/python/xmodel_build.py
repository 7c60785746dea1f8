"""Builds small quantised xmodels by hand, in the form Vitis AI's quantiser exports them
(data -> fix, const -> fix, float ops each followed by a fix), with the serial_v2 schema
compiled by grpcio-tools; they use ops and forms Trellis itself never writes (flatten,
unrounded weights with STD_ROUND, CEIL pooling, windowed average pooling without padded
counts, max, a `_pre_fix` input name).

Usage: xmodel_build.py OUT.xmodel INPUT.npy CASE, CASE one of
  vai_q   the model above; writes a random NHWC input to INPUT.npy
  gelu    the same with a gelu, which Trellis does not run
  compiled the same with a DPU subgraph holding micro-code (what vai_c_xir writes)
"""

import sys

import numpy as np

from xmodel_run import load_schema


def main():
    pb = load_schema()
    out, input_path, case = sys.argv[1], sys.argv[2], sys.argv[3]
    rng = np.random.default_rng(7)
    g = pb.Graph(graph_name="hand_built")

    def op(name, ty, shape, attrs=None, args=None, fixed=False):
        n = g.op_node.add(op_name=name, op_type=ty)
        for k, v in (attrs or {}).items():
            a = n.op_attr[k]
            if isinstance(v, bool):
                a.bool_value = v
            elif isinstance(v, int):
                a.int32_value = v
            elif isinstance(v, float):
                a.float_value = v
            elif isinstance(v, str):
                a.string_value = v
            elif isinstance(v, bytes):
                a.bytes_value.value = v
            elif isinstance(v, list):
                a.int32_vec_value.value.extend(v)
        for k, v in (args or {}).items():
            n.args.add(arg_name=k, arg_ops=v)
        n.output_tensor.tensor_name = name
        n.output_tensor.tensor_dim.extend(shape)
        n.output_tensor.data_type = 2 if fixed else 4
        n.output_tensor.tensor_bit_width = 8 if fixed else 32
        return name

    def fix(src, shape, fp, mode="DPU_ROUND"):
        return op(src + "_fix", "fix", shape, {"fix_point": fp, "bit_width": 8, "if_signed": True, "round_mode": mode}, {"input": [src]}, True)

    def const(name, arr, fp):
        arr = arr.astype("<f4")
        op(name, "const", list(arr.shape), {"shape": list(arr.shape), "data_type": "FLOAT32", "data": arr.tobytes()})
        return fix(name, list(arr.shape), fp, "STD_ROUND")

    x = op("input_0", "data", [1, 9, 9, 3], {"shape": [1, 9, 9, 3], "data_type": "FLOAT32"})
    xf = op("input_0_pre_fix", "fix", [1, 9, 9, 3], {"fix_point": 6, "bit_width": 8, "if_signed": True, "round_mode": "DPU_ROUND"}, {"input": [x]}, True)
    w = const("w1", rng.normal(0, 0.2, (4, 3, 3, 3)), 7)
    b = const("b1", rng.normal(0, 0.5, (4,)), 6)
    c = op("conv1", "conv2d", [1, 9, 9, 4], {"kernel": [3, 3], "stride": [1, 1], "dilation": [1, 1], "pad_mode": "FLOOR", "pad": [1, 1, 1, 1]}, {"input": [xf], "weights": [w], "bias": [b]})
    r = op("relu1", "relu", [1, 9, 9, 4], args={"input": [c]})
    rf = fix(r, [1, 9, 9, 4], 4)
    dw = const("dw", rng.normal(0, 0.3, (1, 3, 3, 4)), 7)
    d = op("dw1", "depthwise-conv2d", [1, 9, 9, 4], {"kernel": [3, 3], "stride": [1, 1], "dilation": [1, 1], "pad_mode": "FLOOR", "pad": [1, 1, 1, 1]}, {"input": [rf], "weights": [dw]})
    df = fix(d, [1, 9, 9, 4], 4)
    m = op("max1", "max", [1, 9, 9, 4], args={"input": [rf, df]})
    mf = fix(m, [1, 9, 9, 4], 4)
    p = op("pool1", "maxpool2d", [1, 5, 5, 4], {"kernel": [2, 2], "stride": [2, 2], "pad_mode": "CEIL", "pad": [0, 0, 0, 0], "global": False}, {"input": [mf]})
    pf = fix(p, [1, 5, 5, 4], 4)
    a = op("avg1", "avgpool2d", [1, 5, 5, 4], {"kernel": [3, 3], "stride": [1, 1], "pad_mode": "FLOOR", "pad": [1, 1, 1, 1], "global": False, "count_include_pad": False}, {"input": [pf]})
    af = fix(a, [1, 5, 5, 4], 5)
    last = af
    if case == "gelu":
        gl = op("gelu1", "gelu", [1, 5, 5, 4], args={"input": [af]})
        last = fix(gl, [1, 5, 5, 4], 5)
    f = op("flat", "flatten", [1, 100], {"start_axis": 1, "end_axis": 3}, {"input": [last]})
    ff = fix(f, [1, 100], 5)
    if case == "compiled":
        dpu = g.subg_root.subg_child.add(subgraph_name="subgraph_conv1")
        dpu.op_name.extend(["conv1", "relu1"])
        dpu.subg_attr["device"].string_value = "DPU"
        dpu.subg_attr["mc_code"].bytes_value.value = bytes(range(64))
    with open(out, "wb") as fh:
        fh.write(g.SerializeToString())
    np.save(input_path, rng.uniform(-1.5, 1.5, (1, 9, 9, 3)).astype(np.float32))
    print(ff)


if __name__ == "__main__":
    main()
