"""Which quantised node moves a student's int8 action mean most? On an artifact's
full-window graph through onnxruntime (QDQ, the quantize stage's settings: per-channel
symmetric weights, 7-bit by default, int8 activations), with activation ranges calibrated
once and cached: all quantisable nodes (Conv, MatMul, Gemm) quantised; each node alone
quantised; each node left float32 with the rest quantised. The error per check window is the
largest |int8 - fp32| of the action mean over its dimensions, in action units (x · std);
the table gives its max and mean over the windows (drawn as `quantize` draws them).

usage: .venv/bin/python benches/quant_sensitivity.py ARTIFACT [--calibration DATA.hdf5]
       [--method minmax|percentile] [--check-windows 64] [--frames 4096] [--out FILE.md]
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "train_py"))

from monolift_train.quantize import (  # noqa: E402
    DEFAULT_FRAMES,
    DEFAULT_PERCENTILE,
    _feeds,
    _quantize_static,
    calibration_windows,
)

OPS = ["Conv", "MatMul", "Gemm"]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("artifact", type=Path)
    p.add_argument("--calibration", type=Path, default=REPO / "data/reduced.hdf5")
    p.add_argument("--method", choices=("minmax", "percentile"), default="minmax")
    p.add_argument("--check-windows", type=int, default=64)
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    p.add_argument("--weight-bits", type=int, choices=(7, 8), default=7)
    p.add_argument("--out", type=Path, help="also write the table here")
    a = p.parse_args()

    import onnx
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat

    m = json.loads((a.artifact / "manifest.json").read_text())
    t = m["tensors"]
    std = np.asarray(m["action"]["std"], np.float32)
    rgb, instr, c_rgb, c_instr = calibration_windows(m, a.calibration, a.frames, 0, a.check_windows)
    feeds = _feeds(m, a.artifact, rgb, instr, 1)["full"]
    src = a.artifact / m["models"]["full"]["file"]
    nodes = [n.name for n in onnx.load(str(src)).graph.node if n.op_type in OPS]
    tmp = Path(tempfile.mkdtemp(prefix="monolift-sens."))
    cache = tmp / "ranges.json"  # calibrated by the first quantisation, reused by the rest
    calib = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile}[a.method]
    extra = {"WeightSymmetric": True, "QDQOpTypePerChannelSupportToAxis": {"MatMul": 1}}
    if a.method == "percentile":
        extra["CalibPercentile"] = DEFAULT_PERCENTILE

    def quantized(dst: Path, include=(), exclude=()) -> Path:
        _quantize_static(src, dst, feeds, QuantFormat.QDQ, OPS, a.weight_bits, calib, extra, cache, include, exclude)
        return dst

    def means(path: Path) -> np.ndarray:
        o = ort.SessionOptions()
        o.intra_op_num_threads = 1
        s = ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])
        run = [t["action_mean"]]
        return np.concatenate(
            [
                s.run(run, {t["rgb"]: c_rgb[i : i + 1], t["instruction"]: c_instr[i : i + 1]})[0]
                for i in range(len(c_rgb))
            ]
        )

    ref = means(src)

    def error(path: Path) -> tuple[float, float]:
        d = (np.abs(means(path) - ref) * std).max(axis=1)
        return float(d.max()), float(d.mean())

    every = error(quantized(tmp / "all.onnx"))
    lines = [
        f"{a.artifact}, {len(c_rgb)} check windows, {a.method} on {a.frames} frames, {a.weight_bits}-bit weights: "
        f"every node quantised {every[0]:.4f} ({every[1]:.4f})",
        "",
        "| node | alone quantised: max (mean) | all but it quantised: max (mean) |",
        "| --- | --- | --- |",
    ]
    print(lines[0], flush=True)
    for k, name in enumerate(nodes):
        alone = error(quantized(tmp / "one.onnx", include=[name]))
        but = error(quantized(tmp / "but.onnx", exclude=[name]))
        lines.append(f"| `{name}` | {alone[0]:.4f} ({alone[1]:.4f}) | {but[0]:.4f} ({but[1]:.4f}) |")
        print(f"[{k + 1}/{len(nodes)}] {lines[-1]}", flush=True)
    if a.out:
        a.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
