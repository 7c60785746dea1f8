#!/usr/bin/env python3
"""Small hand-built ONNX files for the CLI's error-path tests (needs only onnx + numpy).

Writes into models/fixtures/errors/:
  tiny.onnx              Conv -> Relu, a valid model (input 'x' 1x3x8x8)
  unsupported_op.onnx    uses LRN
  custom_domain.onnx     uses an op from domain com.example
  dynamic_dim.onnx       input with a symbolic height
  external_ok.onnx/.bin  weights in external data inside the directory (valid)
  external_abs.onnx      external data at an absolute path
  external_dotdot.onnx   external data at ../outside.bin
  external_link.onnx     external data through link.bin (the test makes it a symlink)
  absurd_*.onnx          hostile attributes and shapes: zero stride, zero group, a kernel
                         larger than the padded input, a huge Resize scale, a huge Expand,
                         a huge input dimension, a negative reshape target, a huge Pad
  budget_*.onnx          small files that need much memory: an initialiser declaring 1 GiB of
                         external data, a ConstantOfShape and an Expand of
                         constants folding to 256 MiB, a run whose
                         activations reach 1 GiB (and the .input.npy of the last two)
"""
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OUT = os.path.join(os.path.dirname(__file__), "fixtures", "errors")


def model(nodes, inputs, outputs, inits=(), opset=13):
    g = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(inits))
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)], producer_name="make_error_fixtures")
    m.ir_version = 8
    return m


def conv_relu(shape=(1, 3, 8, 8)):
    w = numpy_helper.from_array(np.linspace(-1, 1, 4 * 3 * 9, dtype=np.float32).reshape(4, 3, 3, 3), "w")
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, list(shape))
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], name="conv0", pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c"], ["y"], name="relu0")]
    return nodes, x, y, w


def external(name, location):
    nodes, x, y, w = conv_relu()
    w.ClearField("float_data")
    w.ClearField("raw_data")
    w.data_location = TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", "0"), ("length", str(4 * 108))):
        e = w.external_data.add()
        e.key, e.value = k, v
    onnx.save(model(nodes, [x], [y], [w]), os.path.join(OUT, name))


def main():
    os.makedirs(OUT, exist_ok=True)
    nodes, x, y, w = conv_relu()
    onnx.save(model(nodes, [x], [y], [w]), os.path.join(OUT, "tiny.onnx"))
    np.save(os.path.join(OUT, "tiny.input.npy"), np.linspace(-2, 2, 192, dtype=np.float32).reshape(1, 3, 8, 8))
    np.save(os.path.join(OUT, "wrong_shape.npy"), np.zeros((1, 3, 9, 9), np.float32))

    lrn = [helper.make_node("LRN", ["x"], ["y"], name="lrn0", size=3)]
    onnx.save(model(lrn, [x], [y]), os.path.join(OUT, "unsupported_op.onnx"))
    custom = [helper.make_node("Frobnicate", ["x"], ["y"], name="frob0", domain="com.example")]
    m = model(custom, [x], [y])
    m.opset_import.append(helper.make_opsetid("com.example", 1))
    onnx.save(m, os.path.join(OUT, "custom_domain.onnx"))

    nodes, _, y, w = conv_relu()
    xd = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, "height", 8])
    onnx.save(model(nodes, [xd], [y], [w]), os.path.join(OUT, "dynamic_dim.onnx"))

    np.linspace(-1, 1, 108, dtype=np.float32).tofile(os.path.join(OUT, "external_ok.bin"))
    external("external_ok.onnx", "external_ok.bin")
    external("external_abs.onnx", "/etc/passwd")
    external("external_dotdot.onnx", "../outside.bin")
    external("external_link.onnx", "link.bin")

    def single(name, node, inits=(), shape=(1, 3, 8, 8), opset=13):
        xi = helper.make_tensor_value_info("x", TensorProto.FLOAT, list(shape))
        yo = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
        onnx.save(model([node], [xi], [yo], list(inits), opset), os.path.join(OUT, name))

    w = numpy_helper.from_array(np.ones((4, 3, 3, 3), np.float32), "w")
    single("absurd_zero_stride.onnx", helper.make_node("Conv", ["x", "w"], ["y"], strides=[0, 1]), [w])
    single("absurd_zero_group.onnx", helper.make_node("Conv", ["x", "w"], ["y"], group=0), [w])
    big = numpy_helper.from_array(np.ones((4, 3, 9, 9), np.float32), "w")
    single("absurd_kernel_too_big.onnx", helper.make_node("Conv", ["x", "w"], ["y"]), [big])
    scales = numpy_helper.from_array(np.array([1, 1, 1e6, 1e6], np.float32), "scales")
    single("absurd_resize_scale.onnx", helper.make_node("Resize", ["x", "", "scales"], ["y"]), [scales])
    shape = numpy_helper.from_array(np.array([1, 3, 1 << 20, 1 << 20], np.int64), "shape")
    single("absurd_expand.onnx", helper.make_node("Expand", ["x", "shape"], ["y"]), [shape])
    single("absurd_input_dim.onnx", helper.make_node("Relu", ["x"], ["y"]), shape=(1, 3, 1 << 30, 1 << 30))
    target = numpy_helper.from_array(np.array([-5, 3], np.int64), "shape")
    single("absurd_reshape.onnx", helper.make_node("Reshape", ["x", "shape"], ["y"]), [target])
    pads = numpy_helper.from_array(np.array([0, 0, 1 << 40, 0, 0, 0, 0, 0], np.int64), "pads")
    single("absurd_pad.onnx", helper.make_node("Pad", ["x", "pads"], ["y"]), [pads])

    # Budgets: each file is a few hundred bytes.
    big = TensorProto(name="big", data_type=TensorProto.FLOAT, dims=[16384, 16384])
    big.data_location = TensorProto.EXTERNAL
    for k, v in (("location", "budget_missing.bin"), ("offset", "0"), ("length", str(4 << 28))):
        e = big.external_data.add()
        e.key, e.value = k, v
    xi = helper.make_tensor_value_info("x", TensorProto.FLOAT, [16384, 16384])
    yo = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    onnx.save(model([helper.make_node("Add", ["x", "big"], ["y"])], [xi], [yo], [big]),
              os.path.join(OUT, "budget_initialiser.onnx"))
    dims = numpy_helper.from_array(np.array([8192, 8192], np.int64), "dims")
    xs = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    fold = [helper.make_node("ConstantOfShape", ["dims"], ["c"], value=helper.make_tensor("v", TensorProto.FLOAT, [1], [1.0])),
            helper.make_node("Add", ["x", "c"], ["y"])]
    onnx.save(model(fold, [xs], [yo], [dims]), os.path.join(OUT, "budget_fold.onnx"))
    xr = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1])
    shape = numpy_helper.from_array(np.array([16384, 16384], np.int64), "shape")
    run = [helper.make_node("Expand", ["x", "shape"], ["e"]), helper.make_node("Relu", ["e"], ["y"])]
    onnx.save(model(run, [xr], [yo], [shape]), os.path.join(OUT, "budget_run.onnx"))
    one = numpy_helper.from_array(np.ones((1,), np.float32), "one")
    expand = [helper.make_node("Expand", ["one", "dims"], ["c"]), helper.make_node("Add", ["x", "c"], ["y"])]
    onnx.save(model(expand, [xs], [yo], [one, dims]), os.path.join(OUT, "budget_expand.onnx"))
    np.save(os.path.join(OUT, "budget_fold.input.npy"), np.ones((1,), np.float32))
    np.save(os.path.join(OUT, "budget_run.input.npy"), np.ones((1, 1), np.float32))


if __name__ == "__main__":
    main()
