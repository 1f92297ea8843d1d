"""A tiny Depth Anything V2 (random, seeded) exported as ONNX, and the RGB+Depth baseline
computed the Python way — torch preprocessing and estimator, numpy heatmap
(depth.inverse_depth_to_heatmap), the joint graph's teacher under onnxruntime — for the
compiler's composed model to be compared with.

usage: rgbd_reference.py JOINT.onnx GOLDEN.npz OUT_DIR
writes OUT_DIR/depth.onnx and OUT_DIR/reference.npz (depth_heatmap, teacher_action_mean/std)
"""

import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from monolift_train import depth_estimator as de
from monolift_train.depth import inverse_depth_to_heatmap

SIZE = 28


def tiny():
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                      patch_size=14, image_size=SIZE, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                              head_hidden_size=8, depth_estimation_type="relative", reassemble_hidden_size=32)
    torch.manual_seed(0)
    return DepthAnythingForDepthEstimation(cfg).eval()


def main():
    joint, golden, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    model = tiny()
    de.export_onnx(model, out / "depth.onnx", SIZE)
    g = dict(np.load(golden))
    rgb = g["rgb"]  # (B, H, h, w, 3)
    b, h = rgb.shape[:2]
    inv = de.estimate(model, rgb.reshape(-1, *rgb.shape[2:]), batch=64, input_size=SIZE, progress=False)
    heat = inverse_depth_to_heatmap(inv).reshape(rgb.shape)
    s = ort.InferenceSession(joint, providers=["CPUExecutionProvider"])
    feeds = {"rgb": rgb, "depth_heatmap": heat, "instruction": g["instruction"]}
    names = [o.name for o in s.get_outputs()]
    res = dict(zip(names, s.run(None, {i.name: feeds[i.name] for i in s.get_inputs()})))
    np.savez(out / "reference.npz", depth_heatmap=heat, teacher_action_mean=res["teacher_action_mean"],
             teacher_action_std=res["teacher_action_std"])


if __name__ == "__main__":
    main()
