"""The tiny random Depth Anything V2 of rgbd_reference.py, exported alone (with the
export's metadata) for tests that only need an estimator graph.

usage: tiny_depth.py OUT.onnx
"""

import sys

from rgbd_reference import SIZE, tiny

from monolift_train import depth_estimator as de

if __name__ == "__main__":
    de.export_onnx(tiny(), sys.argv[1], SIZE, variant="tiny-test", weights="random (seed 0)")
