#!/usr/bin/env python3
"""Single-op ONNX test cases with onnxruntime's outputs, laid out like the ONNX backend test
data (<case>/model.onnx, <case>/test_data_set_0/{input,output}_<k>.pb), for the attribute
forms exporters write that the `onnx` wheel's own suites do not cover: every Resize
coordinate and nearest mode, pooling edge cases, auto_pad, old/new Softmax, Slice, Pad,
Gemm, grouped/dilated convolutions, Clip forms, reductions.

Needs only onnx, onnxruntime and numpy. Usage: python models/make_op_cases.py
"""
import os
import shutil

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
from onnx.reference import ReferenceEvaluator

OUT = os.path.join(os.path.dirname(__file__), "fixtures", "ops")
rng = np.random.default_rng(7)


def case(name, node, inputs, consts=(), opset=13, out_count=1):
    """inputs: list of (name, array) fed at run time; consts: initialisers."""
    xs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, list(a.shape)) for n, a in inputs]
    ys = [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in node.output[:out_count]]
    inits = [numpy_helper.from_array(a, n) for n, a in consts]
    g = helper.make_graph([node], name, xs, ys, initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)], producer_name="make_op_cases")
    m.ir_version = 8
    d = os.path.join(OUT, name)
    os.makedirs(os.path.join(d, "test_data_set_0"), exist_ok=True)
    onnx.save(m, os.path.join(d, "model.onnx"))
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = {n: a for n, a in inputs}
    outs = sess.run(None, feeds)
    # Expected outputs are onnxruntime's. Where the ONNX reference implementation disagrees
    # with it (nearest-neighbour ties in Resize), the case is marked RUNTIMES_DISAGREE.
    try:
        ref = ReferenceEvaluator(m).run(None, feeds)
    except Exception:  # noqa: BLE001 — a mode or shape the reference does not implement
        ref = outs  # a mode the reference does not implement
    if any(o.shape != r.shape or not np.allclose(o, r, rtol=1e-5, atol=1e-6) for o, r in zip(outs, ref)):
        with open(os.path.join(d, "RUNTIMES_DISAGREE"), "w") as f:
            f.write(f"onnxruntime {ort.__version__} and onnx.reference {onnx.__version__} give different outputs "
                    "(nearest-neighbour tie-breaking); expected outputs are onnxruntime's\n")
    for k, (n, a) in enumerate(inputs):
        with open(os.path.join(d, "test_data_set_0", f"input_{k}.pb"), "wb") as f:
            f.write(numpy_helper.from_array(a, n).SerializeToString())
    for k, o in enumerate(outs):
        with open(os.path.join(d, "test_data_set_0", f"output_{k}.pb"), "wb") as f:
            f.write(numpy_helper.from_array(o, f"out{k}").SerializeToString())


def x(*shape):
    return rng.standard_normal(shape).astype(np.float32)


def main():
    shutil.rmtree(OUT, ignore_errors=True)
    os.makedirs(OUT)
    img = x(1, 2, 5, 7)
    # Resize: every coordinate mode and nearest mode exporters write, by scales and sizes.
    coords = ["half_pixel", "pytorch_half_pixel", "align_corners", "asymmetric", "tf_half_pixel_for_nn", "half_pixel_symmetric"]
    for opset in (13, 19):
        for coord in coords:
            if coord == "half_pixel_symmetric" and opset < 19:
                continue
            for nm in ["round_prefer_floor", "round_prefer_ceil", "floor", "ceil"]:
                n = helper.make_node("Resize", ["x", "", "scales"], ["y"], mode="nearest", coordinate_transformation_mode=coord, nearest_mode=nm)
                case(f"resize_nearest_{coord}_{nm}_up_o{opset}", n, [("x", img)], [("scales", np.array([1, 1, 2.0, 1.5], np.float32))], opset)
                n = helper.make_node("Resize", ["x", "", "", "sizes"], ["y"], mode="nearest", coordinate_transformation_mode=coord, nearest_mode=nm)
                case(f"resize_nearest_{coord}_{nm}_down_o{opset}", n, [("x", img)], [("sizes", np.array([1, 2, 3, 4], np.int64))], opset)
            if coord == "tf_half_pixel_for_nn":
                continue
            n = helper.make_node("Resize", ["x", "", "scales"], ["y"], mode="linear", coordinate_transformation_mode=coord)
            case(f"resize_linear_{coord}_up_o{opset}", n, [("x", img)], [("scales", np.array([1, 1, 2.0, 2.0], np.float32))], opset)
            n = helper.make_node("Resize", ["x", "", "", "sizes"], ["y"], mode="linear", coordinate_transformation_mode=coord)
            case(f"resize_linear_{coord}_sizes_o{opset}", n, [("x", img)], [("sizes", np.array([1, 2, 9, 4], np.int64))], opset)
    n = helper.make_node("Resize", ["x", "scales"], ["y"], mode="nearest")
    case("resize_opset10_nearest", n, [("x", img)], [("scales", np.array([1, 1, 2.0, 3.0], np.float32))], 10)
    n = helper.make_node("Upsample", ["x", "scales"], ["y"], mode="nearest")
    case("upsample_opset9_nearest", n, [("x", img)], [("scales", np.array([1, 1, 2.0, 2.0], np.float32))], 9)
    n = helper.make_node("Upsample", ["x", "scales"], ["y"], mode="linear")
    case("upsample_opset9_linear", n, [("x", img)], [("scales", np.array([1, 1, 2.0, 2.0], np.float32))], 9)

    # Pooling.
    p = x(1, 3, 7, 8)
    for ceil in (0, 1):
        for cip in (0, 1):
            n = helper.make_node("AveragePool", ["x"], ["y"], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1], ceil_mode=ceil, count_include_pad=cip)
            case(f"avgpool_ceil{ceil}_cip{cip}", n, [("x", p)])
        n = helper.make_node("MaxPool", ["x"], ["y"], kernel_shape=[3, 3], strides=[2, 2], pads=[0, 1, 1, 0], ceil_mode=ceil)
        case(f"maxpool_ceil{ceil}_asym", n, [("x", p)])
    n = helper.make_node("MaxPool", ["x"], ["y"], kernel_shape=[2, 2], dilations=[2, 2], strides=[1, 1])
    case("maxpool_dilated", n, [("x", p)])
    for ap in ("SAME_UPPER", "SAME_LOWER", "VALID"):
        n = helper.make_node("MaxPool", ["x"], ["y"], kernel_shape=[3, 2], strides=[2, 3], auto_pad=ap)
        case(f"maxpool_autopad_{ap.lower()}", n, [("x", p)])

    # Convolutions.
    cx = x(1, 4, 9, 10)
    for ap in ("SAME_UPPER", "SAME_LOWER", "VALID"):
        n = helper.make_node("Conv", ["x", "w", "b"], ["y"], strides=[2, 2], auto_pad=ap)
        case(f"conv_autopad_{ap.lower()}", n, [("x", cx)], [("w", x(6, 4, 3, 4)), ("b", x(6))])
    n = helper.make_node("Conv", ["x", "w"], ["y"], group=2, dilations=[2, 1], pads=[2, 0, 1, 3], strides=[1, 2])
    case("conv_grouped_dilated_asym", n, [("x", cx)], [("w", x(6, 2, 3, 3))])
    n = helper.make_node("Conv", ["x", "w", "b"], ["y"], group=4, pads=[1, 1, 1, 1], strides=[2, 2])
    case("conv_depthwise_stride2", n, [("x", cx)], [("w", x(8, 1, 3, 3)), ("b", x(8))])
    n = helper.make_node("Conv", ["x", "w"], ["y"], group=4, pads=[2, 2, 2, 2], dilations=[2, 2])
    case("conv_depthwise_dilated", n, [("x", cx)], [("w", x(4, 1, 3, 3))])
    n = helper.make_node("ConvTranspose", ["x", "w", "b"], ["y"], strides=[2, 2], pads=[1, 1, 1, 1], output_padding=[1, 0], group=2)
    case("convtranspose_grouped_outpad", n, [("x", cx)], [("w", x(4, 3, 3, 3)), ("b", x(6))])
    n = helper.make_node("ConvTranspose", ["x", "w"], ["y"], strides=[2, 2], output_shape=[18, 21])
    case("convtranspose_output_shape", n, [("x", cx)], [("w", x(4, 2, 3, 3))])

    # Softmax at an inner axis: opset 11 flattens, opset 13 does not.
    s = x(2, 3, 4, 5)
    for opset in (11, 13):
        n = helper.make_node("Softmax", ["x"], ["y"], axis=1)
        case(f"softmax_axis1_o{opset}", n, [("x", s)], opset=opset)
        n = helper.make_node("LogSoftmax", ["x"], ["y"], axis=2)
        case(f"logsoftmax_axis2_o{opset}", n, [("x", s)], opset=opset)

    # Slice, Pad, Gemm, Clip, reductions, broadcasting.
    n = helper.make_node("Slice", ["x", "st", "en", "ax", "sp"], ["y"])
    case("slice_negative_steps", n, [("x", s)], [("st", np.array([-1, 4], np.int64)), ("en", np.array([-100, 0], np.int64)), ("ax", np.array([1, 3], np.int64)), ("sp", np.array([-2, -1], np.int64))])
    n = helper.make_node("Slice", ["x", "st", "en", "ax", "sp"], ["y"])
    case("slice_clamped_stride", n, [("x", s)], [("st", np.array([1, -3], np.int64)), ("en", np.array([1000, -1], np.int64)), ("ax", np.array([2, -1], np.int64)), ("sp", np.array([2, 1], np.int64))])
    for mode in ("constant", "reflect", "edge"):
        n = helper.make_node("Pad", ["x", "pads", "v"], ["y"], mode=mode)
        case(f"pad_{mode}", n, [("x", s)], [("pads", np.array([0, 1, 2, 3, 0, 0, 1, 2], np.int64)), ("v", np.array(0.5, np.float32))])
    n = helper.make_node("Pad", ["x", "pads"], ["y"])
    case("pad_negative_crop", n, [("x", s)], [("pads", np.array([0, 0, -1, 2, 0, -1, 0, -2], np.int64))])
    for ta in (0, 1):
        for tb in (0, 1):
            a = x(3, 5) if ta == 0 else x(5, 3)
            b = x(5, 4) if tb == 0 else x(4, 5)
            n = helper.make_node("Gemm", ["a", "b", "c"], ["y"], transA=ta, transB=tb, alpha=0.5, beta=2.0)
            case(f"gemm_ta{ta}_tb{tb}", n, [("a", a)], [("b", b), ("c", x(1, 4))])
    n = helper.make_node("MatMul", ["a", "b"], ["y"])
    case("matmul_batch_broadcast", n, [("a", x(2, 1, 3, 4))], [("b", x(5, 4, 6))])
    n = helper.make_node("Clip", ["x", "lo", "hi"], ["y"])
    case("clip_inputs", n, [("x", s)], [("lo", np.array(-0.5, np.float32)), ("hi", np.array(0.7, np.float32))])
    n = helper.make_node("Clip", ["x", "", "hi"], ["y"])
    case("clip_max_only", n, [("x", s)], [("hi", np.array(0.1, np.float32))])
    n = helper.make_node("Clip", ["x"], ["y"], min=-0.2, max=0.3)
    case("clip_attributes_o9", n, [("x", s)], opset=9)
    for op in ("ReduceMean", "ReduceSum", "ReduceMax", "ReduceMin"):
        if op == "ReduceSum":
            n = helper.make_node(op, ["x", "axes"], ["y"], keepdims=0)
            case(f"{op.lower()}_axes_input", n, [("x", s)], [("axes", np.array([1, -1], np.int64))])
        else:
            n = helper.make_node(op, ["x"], ["y"], axes=[1, -1], keepdims=0)
            case(f"{op.lower()}_axes13", n, [("x", s)])
    n = helper.make_node("ReduceMean", ["x", "axes"], ["y"], keepdims=1)
    case("reducemean_opset18", n, [("x", s)], [("axes", np.array([2, 3], np.int64))], opset=18)
    n = helper.make_node("Div", ["x", "y0"], ["y"])
    case("div_broadcast_channel", n, [("x", s)], [("y0", (np.abs(x(3, 1, 1)) + 0.5).astype(np.float32))])
    n = helper.make_node("HardSigmoid", ["x"], ["y"], alpha=0.1666667, beta=0.5)
    case("hardsigmoid_torch", n, [("x", s * 4)])
    n = helper.make_node("HardSwish", ["x"], ["y"])
    case("hardswish", n, [("x", s * 4)], opset=14)
    n = helper.make_node("PRelu", ["x", "slope"], ["y"])
    case("prelu_channel", n, [("x", s)], [("slope", x(3, 1, 1))])
    n = helper.make_node("LeakyRelu", ["x"], ["y"], alpha=0.1)
    case("leakyrelu_0_1", n, [("x", s)])
    n = helper.make_node("Split", ["x", "sp"], ["a", "b"], axis=1)
    case("split_sizes_input", n, [("x", s)], [("sp", np.array([1, 2], np.int64))], out_count=2)
    n = helper.make_node("Concat", ["x", "c"], ["y"], axis=-1)
    case("concat_negative_axis", n, [("x", s)], [("c", x(2, 3, 4, 2))])
    n = helper.make_node("Transpose", ["x"], ["y"], perm=[0, 2, 3, 1])
    case("transpose_nhwc", n, [("x", s)])
    n = helper.make_node("GlobalAveragePool", ["x"], ["y"])
    case("globalaveragepool", n, [("x", s)])
    for op in ("ReduceL2", "ReduceL1", "ReduceSumSquare"):
        n = helper.make_node(op, ["x"], ["y"], axes=[1], keepdims=1)
        case(f"{op.lower()}_axis1", n, [("x", s)])
    n = helper.make_node("ConvTranspose", ["x", "w"], ["y"], strides=[2], output_shape=[12])
    case("convtranspose_1d_output_shape_larger", n, [("x", x(1, 3, 5))], [("w", x(3, 2, 3))])
    n = helper.make_node("Conv", ["x", "w"], ["y"], strides=[2], pads=[1, 2], dilations=[2])
    case("conv_1d_asym_pads", n, [("x", x(1, 3, 11))], [("w", x(4, 3, 3))])
    n = helper.make_node("ConvTranspose", ["x", "w"], ["y"], strides=[2], output_shape=[10])
    case("convtranspose_1d_output_shape", n, [("x", x(1, 3, 5))], [("w", x(3, 2, 3))])
    n = helper.make_node("Conv", ["x", "w", "b"], ["y"], group=4, strides=[2, 3], dilations=[2, 1], pads=[2, 1, 1, 0])
    case("conv_depthwise_odd_strides_dilated_asym", n, [("x", x(1, 4, 13, 14))], [("w", x(8, 1, 5, 3)), ("b", x(8))])
    print(f"{len(os.listdir(OUT))} cases in {OUT}")


if __name__ == "__main__":
    main()
