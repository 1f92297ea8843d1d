"""Run golden inputs through two ONNX models with onnxruntime and print, as JSON, the
largest absolute difference per shared output name. Used by the Rust integration tests.

usage: ort_compare.py A.onnx B.onnx golden.npz
"""

import json
import sys

import numpy as np
import onnxruntime as ort


def run(path, feeds):
    s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    names = [o.name for o in s.get_outputs()]
    return dict(zip(names, s.run(None, {i.name: feeds[i.name] for i in s.get_inputs()})))


def main():
    a, b, golden = sys.argv[1:4]
    feeds = dict(np.load(golden))
    ra, rb = run(a, feeds), run(b, feeds)
    print(json.dumps({k: float(np.abs(ra[k] - rb[k]).max()) for k in ra if k in rb}))


if __name__ == "__main__":
    main()
