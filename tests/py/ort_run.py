"""Run golden.npz's inputs through one ONNX model with onnxruntime-Python and print the
outputs as JSON {name: {"shape": [...], "data": [...]}}. Used by the runtime conformance
tests as the reference.

usage: ort_run.py MODEL.onnx golden.npz
"""

import json
import sys

import numpy as np
import onnxruntime as ort


def main():
    model, golden = sys.argv[1:3]
    feeds = dict(np.load(golden))
    s = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    outs = s.run(None, {i.name: feeds[i.name] for i in s.get_inputs()})
    print(json.dumps({o.name: {"shape": list(v.shape), "data": v.astype(np.float64).ravel().tolist()}
                      for o, v in zip(s.get_outputs(), outs)}))


if __name__ == "__main__":
    main()
