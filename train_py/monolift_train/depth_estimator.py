"""Depth Anything V2 (transformers' ``DepthAnythingForDepthEstimation``) from local weights.

Source string: ``depth-anything-v2:<dir>`` where ``<dir>`` holds a Hugging Face-format
checkpoint (``config.json`` + ``model.safetensors``), e.g. a copy of
``depth-anything/Depth-Anything-V2-Small-hf`` (vits), ``-Base-hf`` (vitb) or ``-Large-hf``
(vitl). Nothing is downloaded: loading is ``local_files_only``. Original ``.pth``
checkpoints can be converted with transformers' ``convert_depth_anything_to_hf.py``.

Preprocessing as the model expects: resize to ``input_size`` (518, a multiple of the
14-pixel patch; bicubic), ImageNet mean/std normalisation. The prediction is relative
inverse depth at ``input_size``, resized back to the frame (bilinear), then made into a
heatmap like simulator depth (``depth.inverse_depth_to_heatmap``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

PREFIX = "depth-anything-v2:"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
NATIVE_SIZE = 518


def weights_dir(source: str) -> Path:
    if not source.startswith(PREFIX):
        raise ValueError(f"not a Depth Anything source: {source!r}")
    d = Path(source[len(PREFIX) :])
    if not (d / "config.json").is_file():
        raise FileNotFoundError(
            f"{d}: no config.json — expected a local Hugging Face-format Depth Anything V2 checkpoint "
            f"(config.json + model.safetensors); weights are never downloaded"
        )
    return d


def load(source: str, device: str = "cpu"):
    from transformers import DepthAnythingForDepthEstimation

    model = DepthAnythingForDepthEstimation.from_pretrained(str(weights_dir(source)), local_files_only=True)
    return model.to(device).eval()


class Preprocess(torch.nn.Module):
    """uint8 [N, h, w, 3] -> normalised float [N, 3, s, s] (the model's input)."""

    def __init__(self, size: int = NATIVE_SIZE):
        super().__init__()
        self.size = size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        x = F.interpolate(x, size=(self.size, self.size), mode="bicubic", align_corners=False)
        return (x - self.mean) / self.std


@torch.no_grad()
def estimate(
    model, frames: np.ndarray, batch: int = 8, input_size: int = NATIVE_SIZE, progress: bool = True
) -> np.ndarray:
    """frames [N, h, w, 3] uint8 -> relative inverse depth [N, h, w] float32."""
    n, h, w, _ = frames.shape
    device = next(model.parameters()).device
    pre = Preprocess(input_size).to(device)
    out = np.empty((n, h, w), np.float32)
    for i in tqdm(
        range(0, n, batch), desc="depth-anything", disable=not progress, file=sys.stderr, unit="batch", mininterval=1.0
    ):
        x = pre(torch.from_numpy(frames[i : i + batch]).to(device))
        d = model(pixel_values=x).predicted_depth  # (b, s, s)
        d = F.interpolate(d[:, None], size=(h, w), mode="bilinear", align_corners=False)[:, 0]
        out[i : i + batch] = d.cpu().numpy()
    return out


# Published Depth Anything V2 architectures (DINOv2 ViT-S/B/L backbones with the DPT head).
ARCHITECTURES = {
    "vits": dict(hidden=384, layers=12, heads=6, out=[3, 6, 9, 12], neck=[48, 96, 192, 384], fusion=64),
    "vitb": dict(hidden=768, layers=12, heads=12, out=[3, 6, 9, 12], neck=[96, 192, 384, 768], fusion=128),
    "vitl": dict(hidden=1024, layers=24, heads=16, out=[5, 12, 18, 24], neck=[256, 512, 1024, 1024], fusion=256),
}


def random_model(variant: str, seed: int = 0):
    """The real architecture of ``variant`` with random weights (latency does not depend on
    weight values; for benchmarks when no local weights exist)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    a = ARCHITECTURES[variant]
    bb = Dinov2Config(
        hidden_size=a["hidden"],
        num_hidden_layers=a["layers"],
        num_attention_heads=a["heads"],
        intermediate_size=4 * a["hidden"],
        patch_size=14,
        image_size=NATIVE_SIZE,
        out_indices=a["out"],
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    cfg = DepthAnythingConfig(
        backbone_config=bb,
        neck_hidden_sizes=a["neck"],
        fusion_hidden_size=a["fusion"],
        head_hidden_size=32,
        depth_estimation_type="relative",
        reassemble_hidden_size=a["hidden"],
    )
    torch.manual_seed(seed)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    # Fresh initialisation leaves many tensors identical (LayerNorm ones and zeros, layer
    # scales), which the ONNX exporter then stores once: the export would hold fewer
    # parameters than the architecture. A small perturbation makes every tensor distinct.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 1e-3)
    return model


class _Graph(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, pixel_values):
        return self.model(pixel_values=pixel_values).predicted_depth


def export_onnx(
    model, path: str | Path, input_size: int = NATIVE_SIZE, opset: int = 17, variant: str = "", weights: str = ""
) -> Path:
    """Export an estimator as pixel_values [N, 3, S, S] -> predicted_depth [N, S, S]
    (the form `monolift-compile package --target rgbd` composes with the teacher), with
    its variant, weights and input size in the metadata (they reach the rgbd manifest)."""
    import onnx

    from . import names

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(1, 3, input_size, input_size)
    with torch.no_grad():
        torch.onnx.export(
            _Graph(model.eval()),
            (x,),
            str(path),
            input_names=["pixel_values"],
            output_names=["predicted_depth"],
            opset_version=opset,
            dynamo=False,
            dynamic_axes={"pixel_values": {0: "frames"}, "predicted_depth": {0: "frames"}},
        )
    m = onnx.load(str(path))
    n_params = sum(p.numel() for p in model.parameters())
    for k, v in (
        (names.META_DEPTH_VARIANT, variant),
        (names.META_DEPTH_WEIGHTS, weights),
        (names.META_DEPTH_INPUT, str(input_size)),
        (names.META_DEPTH_ARCH_PARAMS, str(n_params)),
    ):
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, str(path))
    return path
