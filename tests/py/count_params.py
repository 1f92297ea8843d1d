"""Parameters of ONNX files counted with the onnx package alone: initializer elements plus
Constant-node tensor elements (the definition the compiler's manifest uses).

usage: count_params.py A.onnx [B.onnx ...]  ->  JSON {path: count}
"""

import json
import sys

import numpy as np
import onnx


def count(path: str) -> int:
    g = onnx.load(path).graph
    n = sum(int(np.prod(t.dims)) for t in g.initializer)
    for node in g.node:
        if node.op_type != "Constant":
            continue
        for a in node.attribute:
            if a.name == "value":
                n += int(np.prod(a.t.dims))
            elif a.name in ("value_float", "value_int"):
                n += 1
            elif a.name in ("value_floats", "value_ints"):
                n += len(a.floats) + len(a.ints)
    return n


if __name__ == "__main__":
    print(json.dumps({p: count(p) for p in sys.argv[1:]}))
