"""Quantisation-aware training of the FINN models on RG2C with Brevitas, exported as QONNX
with their model cards (models/<name>/). Developer-only: needs torch and brevitas
(requirements-gen.txt); minutes per model on two cores; deterministic from --seed up to
torch's CPU kernels.

    python models/zoo/train_qat.py MODEL [--data models/.cache/data] [--epochs N] [--seed 0]

MODEL: rg2c_cnv_w1a1 | rg2c_cnv_w2a2 | rg2c_mobilenetv1_w4a4 | all

The CNVs follow FINN's CNV conventions (thesis table 3.6): an 8-bit signed input quantiser on
x = 2·pixel/255 − 1, 3×3 convolutions without padding or bias, each followed by BatchNorm
and a signed quantised identity (bipolar at one bit), max pooling after convolutions 2 and
4, two fully connected layers of 512 and the classifier. The MobileNet is the zoo's
MobileNet v1 ×0.5 for 32×32 inputs with 4-bit per-channel weights (8-bit in the first
layer), 4-bit unsigned ReLUs, a truncating average pool and the fully connected head.
Activation scales are powers of two (fixed point), so every step FINN's streamlining
absorbs is exact in float arithmetic.

The card's accuracy is measured on the exported QONNX graph's own PyTorch twin (the
fake-quantised model that was exported), over the whole synthetic test split; CI checks the
32 committed chunks through qonnx's executor and Trellis.
"""
import json
import os
import sys

import numpy as np
import onnx
from onnx import helper, numpy_helper
import torch
import torch.nn as nn
import torch.nn.functional as F

import brevitas
import brevitas.nn as qnn
from brevitas.export import export_qonnx
from brevitas.quant import (Int8ActPerTensorFixedPoint, Int8WeightPerChannelFloat, Int8WeightPerTensorFloat,
                            SignedBinaryActPerTensorConst, SignedBinaryWeightPerTensorConst,
                            Uint8ActPerTensorFixedPoint)
from brevitas.quant.fixed_point import Int8ActPerTensorFixedPointMinMaxInit

sys.path.insert(0, os.path.dirname(__file__))
from common import preprocess_card, write_card  # noqa: E402
from train import (RG2C_CLASSES, ROOT, balanced_loader, chunk_tensors, cli, random_flip, seed_all,  # noqa: E402
                   train_loop)

HALF = [0.5] * 3  # x = (pixel / 255 − 0.5) / 0.5 = 2·pixel/255 − 1, FINN's CNV input


def weight_quant(bits):
    return SignedBinaryWeightPerTensorConst if bits == 1 else Int8WeightPerTensorFloat


def act_quant(bits):
    return SignedBinaryActPerTensorConst if bits == 1 else Int8ActPerTensorFixedPointMinMaxInit


class QuantCNV(nn.Module):
    """FINN's CNV (thesis table 3.6) trained with Brevitas: input quantiser 8 bit; conv 64,
    64, pool, conv 128, 128, pool, conv 256, 256 (3×3, unpadded, no bias, BatchNorm and a
    quantised identity each); FC 256→512→512 (BatchNorm and quantised identity); FC 512→2
    (two logits where the thesis has one, so that FINN's LabelSelect picks the class) and a
    scalar scale and bias (bnn_pynq's TensorNorm, order-keeping)."""

    def __init__(self, w, a):
        super().__init__()
        self.bits = (w, a)

        def act():
            if a == 1:
                return qnn.QuantIdentity(act_quant=act_quant(1), return_quant_tensor=True)
            # the range starts at BatchNorm's ±1 (a 2-bit narrow grid {−1, 0, 1}·2^k; a
            # range from the activations' statistics would round nearly all of them to 0)
            return qnn.QuantIdentity(act_quant=act_quant(a), bit_width=a, narrow_range=True, min_val=-1.0,
                                     max_val=1.0, return_quant_tensor=True)

        def wq(layer, *args):
            kw = dict(bias=False, weight_quant=weight_quant(w))
            if w > 1:
                kw.update(weight_bit_width=w, weight_narrow_range=True)
            return layer(*args, **kw)

        layers = [qnn.QuantIdentity(act_quant=Int8ActPerTensorFixedPoint, bit_width=8, return_quant_tensor=True)]
        for i, (cin, cout) in enumerate([(3, 64), (64, 64), (64, 128), (128, 128), (128, 256), (256, 256)]):
            layers += [wq(qnn.QuantConv2d, cin, cout, 3), nn.BatchNorm2d(cout), act()]
            if i in (1, 3):
                layers.append(nn.MaxPool2d(2))
        self.features = nn.Sequential(*layers)
        self.fc = nn.Sequential(wq(qnn.QuantLinear, 256, 512), nn.BatchNorm1d(512), act(),
                                wq(qnn.QuantLinear, 512, 512), nn.BatchNorm1d(512), act(),
                                wq(qnn.QuantLinear, 512, 2), ScalarNorm())

    def forward(self, x):
        return self.fc(self.features(x).flatten(1))


class ScalarNorm(nn.Module):
    """`x · exp(g) + b` with scalar g and b: scales the integer logits of the binary and
    ternary layers for the loss without changing their order."""

    def __init__(self):
        super().__init__()
        self.log_gain = nn.Parameter(torch.tensor(-3.0))
        self.bias = nn.Parameter(torch.tensor(0.0))

    def forward(self, x):
        return x * self.log_gain.exp() + self.bias


class QuantMobileNetV1(nn.Module):
    """MobileNet v1 ×0.5 for 32×32 inputs trained with Brevitas at 4 bits: input quantiser
    8 bit; a 3×3 convolution (8-bit per-channel weights) then 13 depthwise-separable blocks
    (depthwise 3×3 and pointwise 1×1, 4-bit per-channel weights, BatchNorm and a 4-bit
    unsigned ReLU each); the thesis' head: a 2×2 average pool truncated to 4 bits, FC 512→2
    (4-bit weights, float bias) and a 4-bit unsigned ReLU on the two logits."""

    def __init__(self, width=0.5, bits=4):
        super().__init__()
        self.bits = (bits, bits)
        cfg = [(64, 1), (128, 2), (128, 1), (256, 2), (256, 1), (512, 2)] + [(512, 1)] * 5 + [(1024, 2), (1024, 1)]

        def block(cin, cout, k, s, groups, wbits):
            return [qnn.QuantConv2d(cin, cout, k, s, k // 2, groups=groups, bias=False,
                                    weight_quant=Int8WeightPerChannelFloat, weight_bit_width=wbits,
                                    weight_narrow_range=True),
                    nn.BatchNorm2d(cout),
                    qnn.QuantReLU(act_quant=Uint8ActPerTensorFixedPoint, bit_width=bits, return_quant_tensor=True)]

        ch = int(32 * width)
        layers = [qnn.QuantIdentity(act_quant=Int8ActPerTensorFixedPoint, bit_width=8, return_quant_tensor=True)]
        layers += block(3, ch, 3, 1, 1, 8)
        for cout, s in cfg:
            cout = int(cout * width)
            layers += block(ch, ch, 3, s, ch, bits) + block(ch, cout, 1, 1, 1, bits)
            ch = cout
        self.features = nn.Sequential(*layers)
        # FLOOR: the right shift of a FINN pool (its InferQuantAvgPool2d refuses any other mode)
        self.pool = qnn.TruncAvgPool2d(kernel_size=2, stride=1, bit_width=bits, float_to_int_impl_type="FLOOR")
        self.fc = qnn.QuantLinear(ch, 2, bias=True, weight_quant=Int8WeightPerTensorFloat, weight_bit_width=bits,
                                  weight_narrow_range=True)
        self.out = qnn.QuantReLU(act_quant=Uint8ActPerTensorFixedPoint, bit_width=bits)

    def forward(self, x):
        return self.out(self.fc(self.pool(self.features(x)).flatten(1)))


def metrics(model, x, y):
    with torch.no_grad():
        pred = torch.cat([model(x[i:i + 256]).argmax(1) for i in range(0, len(x), 256)]).numpy()
    y = y.numpy()
    conf = [[int(((y == t) & (pred == p)).sum()) for p in range(2)] for t in range(2)]
    recall = [conf[c][c] / max(sum(conf[c]), 1) for c in range(2)]
    prec = [conf[c][c] / max(conf[0][c] + conf[1][c], 1) for c in range(2)]
    f1 = [2 * p * r / max(p + r, 1e-12) for p, r in zip(prec, recall)]
    return {"accuracy": float((pred == y).mean()), "balanced_accuracy": float(np.mean(recall)),
            "macro_f1": float(np.mean(f1)), "confusion": conf, "images": int(len(y))}


def train(a, name, model, epochs, lr):
    seed_all(a.seed)
    root = os.path.join(a.data, "rg2c")
    data = balanced_loader(*chunk_tensors(root, "train"))

    def step(m, batch):
        xb, yb = batch
        return F.cross_entropy(m(random_flip(xb)), yb)

    train_loop(model, data, epochs, lr, step, print)
    model.eval()
    xt, yt = chunk_tensors(root, "test")
    test = metrics(model, xt, yt)
    xf, yf = chunk_tensors(os.path.join(ROOT, "data", "rg2c"), "test32")
    fixture = metrics(model, xf, yf)
    out = os.path.join(ROOT, name)
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "model.onnx")
    export_qonnx(model, torch.zeros(1, 3, 32, 32), path, dynamo=False, opset_version=13,
                 input_names=["images"], output_names=["logits"])
    store_weight_codes(path, xf[:4].numpy())
    np.save(os.path.join(out, "sample.input.npy"), xf[:1].numpy())
    with torch.no_grad():
        np.save(os.path.join(out, "sample.output_0.npy"), model(xf[:1]).numpy().astype(np.float32))
    wbits, abits = model.bits
    card = {
        "name": name,
        "task": "classification",
        "model": "model.onnx",
        "format": "qonnx",
        "input": {"name": "images", "shape": [1, 3, 32, 32]},
        "preprocess": preprocess_card((32, 32), HALF, HALF),
        "training": {"dataset": "rg2c", "generator": "models/zoo/datasets.py", "data_seed": 0, "seed": a.seed,
                     "epochs": epochs, "script": "models/zoo/train_qat.py " + name,
                     "method": f"quantisation-aware training, brevitas {brevitas.__version__}"},
        "architecture": " ".join(model.__doc__.split()),
        "quantisation": {"weights_bits": wbits, "activations_bits": abits, "input_bits": 8,
                         "first_layer_weights_bits": 8 if "mobilenet" in name else wbits},
        "classes": RG2C_CLASSES,
        "output": {"kind": "logits", "activation": "softmax"},
        "metrics": {"qat": dict(test, split="test"), "fixture": dict(fixture, split="test32")},
        "target": {"metric": "accuracy", "at_least": 0.9, "met": bool(test["accuracy"] >= 0.9)},
    }
    write_card(out, card)
    with open(os.path.join(out, "README.md"), "w") as f:
        f.write(readme(card))
    print(f"{name}: accuracy {test['accuracy']:.4f} (fixture {fixture['accuracy']:.4f})")


def constants(g):
    values = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    for n in g.node:
        if n.op_type == "Constant":
            values[n.output[0]] = numpy_helper.to_array(n.attribute[0].t)
    return values


def weight_codes(node, w, c):
    """The integer codes a weight quantiser gives its float weights, and its scale."""
    scale = c[node.input[1]]
    if node.op_type == "BipolarQuant":
        return np.where(w >= 0, 1, -1), scale
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    zp, bits = c[node.input[2]], int(c[node.input[3]])
    assert attrs.get("rounding_mode", b"ROUND") in (b"ROUND", "ROUND") and not np.any(zp)
    signed, narrow = attrs.get("signed", 1), attrs.get("narrow", 0)
    lo = -(2 ** (bits - 1)) + narrow if signed else 0
    hi = 2 ** (bits - 1) - 1 if signed else 2**bits - 1 - narrow
    return np.clip(np.round(w / scale), lo, hi), scale


def store_weight_codes(path, x):
    """Drops the initialisers from the graph inputs and stores each weight quantiser's float weights as their int8 codes (`Cast` and, for a
    scale other than one, `Mul` by the quantiser's scale in front of it): the quantiser
    gives the same values (it rounds `q·s / s` back to `q`), checked here with qonnx's
    executor, and the binary CNV shrinks from 6.2 MB to 1.6 MB."""
    import qonnx.core.onnx_exec as qexec
    from qonnx.core.modelwrapper import ModelWrapper
    from qonnx.core.onnx_exec import execute_onnx
    from qonnx.transformation.infer_shapes import InferShapes

    # qonnx runs each standard node in onnxruntime in a model of onnx's newest IR version,
    # which this onnxruntime does not read (as tests/python/qonnx_cases.py)
    if not getattr(qexec, "trellis_ir_version", False):
        make = qexec.qonnx_make_model
        qexec.qonnx_make_model = lambda graph, **kw: make(graph, **{**kw, "ir_version": 8})
        qexec.trellis_ir_version = True

    def run(model):
        w = ModelWrapper(model).transform(InferShapes())
        return [execute_onnx(w, {"images": x[i:i + 1]})["logits"] for i in range(len(x))]

    m = onnx.load(path)
    m.ir_version = 8  # torch writes 14 for opset 13; onnxruntime (inside qonnx) reads up to 13
    g = m.graph
    # the exporter lists every initialiser as a graph input too; they are constants
    static = {t.name for t in g.initializer}
    kept = [i for i in g.input if i.name not in static]
    del g.input[:]
    g.input.extend(kept)
    before = run(m)
    c = constants(g)
    init = {t.name: t for t in g.initializer}
    nodes = []
    for n in g.node:
        if n.op_type in ("Quant", "BipolarQuant") and n.input[0] in init:
            w = n.input[0]
            codes, scale = weight_codes(n, c[w], c)
            assert codes.min() >= -128 and codes.max() <= 127
            g.initializer.remove(init[w])
            g.initializer.append(numpy_helper.from_array(codes.astype(np.int8), w + ".codes"))
            nodes.append(helper.make_node("Cast", [w + ".codes"], [w + ".int"], to=onnx.TensorProto.FLOAT))
            if np.all(scale == 1):
                n.input[0] = w + ".int"
            else:
                nodes.append(helper.make_node("Mul", [w + ".int", n.input[1]], [w + ".dequantised"]))
                n.input[0] = w + ".dequantised"
        nodes.append(n)
    del g.node[:]
    g.node.extend(nodes)
    onnx.checker.check_model(m)
    after = run(m)
    assert all(np.array_equal(a, b) for a, b in zip(before, after)), "weight codes change the outputs"
    onnx.save(m, path)


def readme(card):
    m, f, q = card["metrics"]["qat"], card["metrics"]["fixture"], card["quantisation"]
    return "\n".join([
        f"# {card['name']}", "", card["architecture"], "",
        "| | |", "|---|---|",
        "| task | classification |",
        "| format | QONNX (`Quant`, `BipolarQuant`, `Trunc` in `qonnx.custom_op.general`) from Brevitas' "
        "`export_qonnx`; weights stored as their int8 codes (`Cast`, `Mul` by the scale) in front of each "
        "weight quantiser |",
        f"| input | `images` 1×3×32×32, RGB NCHW; {card['preprocess']['formula']} (mean 0.5, std 0.5) |",
        f"| bit widths | weights {q['weights_bits']} (first layer {q['first_layer_weights_bits']}), "
        f"activations {q['activations_bits']}, input {q['input_bits']} |",
        f"| classes | {', '.join(card['classes'])} (two logits) |",
        f"| training | `{card['training']['script']}`, {card['training']['method']}, seed {card['training']['seed']}, "
        f"{card['training']['epochs']} epochs |", "",
        "## Accuracy (quantisation-aware trained, as exported)", "",
        f"On the synthetic test split ({m['images']} chunks):", "",
        "| accuracy | balanced accuracy | macro F1 |", "|---|---|---|",
        f"| {m['accuracy']:.4f} | {m['balanced_accuracy']:.4f} | {m['macro_f1']:.4f} |", "",
        f"Confusion matrix (rows truth, columns prediction, order {card['classes']}): {m['confusion']}.", "",
        f"On the 32 committed test chunks: accuracy {f['accuracy']:.4f}.", "",
        f"Target (accuracy ≥ 0.9): **{'met' if card['target']['met'] else 'missed'}** ({m['accuracy']:.4f}).", "",
        "Reproduce: `python models/zoo/datasets.py --only rg2c && "
        f"python models/zoo/train_qat.py {card['name']}` (the 32 test chunks are the committed "
        "`models/data/rg2c/test32`).", ""])


def main():
    cli(__doc__, lambda a: {
        "rg2c_cnv_w1a1": lambda: train(a, "rg2c_cnv_w1a1", QuantCNV(1, 1), a.epochs or 8, 3e-3),
        "rg2c_cnv_w2a2": lambda: train(a, "rg2c_cnv_w2a2", QuantCNV(2, 2), a.epochs or 12, 3e-3),
        "rg2c_mobilenetv1_w4a4": lambda: train(a, "rg2c_mobilenetv1_w4a4", QuantMobileNetV1(), a.epochs or 10, 3e-3),
    })


if __name__ == "__main__":
    main()
