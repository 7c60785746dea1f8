"""Checks an ONNX file with the official onnx package's checker and prints its nodes, and
the key order of JSON files (which serde_json's maps do not keep).

Usage: onnx_check.py MODEL.onnx [FILE.json …]
Prints one JSON line: {"nodes": [node names in order], "domains": [their domains],
"keys": [{"": [top-level keys], "<key>": [keys of each object value]} per JSON file]}.
"""

import json
import sys

import onnx


def main():
    model = onnx.load(sys.argv[1])
    onnx.checker.check_model(model)
    keys = []
    for path in sys.argv[2:]:
        with open(path) as f:
            d = json.load(f)
        k = {"": list(d)}
        k.update({name: list(v) for name, v in d.items() if isinstance(v, dict)})
        keys.append(k)
    print(json.dumps({
        "nodes": [n.name for n in model.graph.node],
        "domains": sorted({n.domain for n in model.graph.node}),
        "keys": keys,
    }))


if __name__ == "__main__":
    main()
