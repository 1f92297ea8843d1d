"""Export: one joint teacher+student ONNX graph and golden samples for the compiler.

``DIR/joint.onnx``  inputs  rgb, depth_heatmap, instruction (names.py)
                    outputs student_action_mean/std, teacher_action_mean/std and the
                            encoder boundary student_spatial_tokens, as the variant has them
``DIR/golden.npz``  the sample inputs under their graph-input names and the torch outputs
                    under their graph-output names; with a teacher also ``depth`` (sensor-like
                    metric depth) and ``depth_heatmap_of_depth`` (its heatmaps), the
                    reference for an ``rgbd-sensor`` artifact's heatmap ops.

The legacy TorchScript exporter (``dynamo=False``) is used: it exported the decoder
cleanly where the dynamo exporter failed, and it emits no model-local functions (checked
below), which tract would ignore. Only the batch axis is dynamic; H and the image size
are fixed by the config and recorded in ``metadata_props``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from . import checkpoint as ckpt_io
from . import names
from .config import Config, from_dict
from .depth import COLORMAP, depth_to_heatmap
from .model import MonoLift, parameter_breakdown

OPSET = 17


class ExportError(RuntimeError):
    pass


def graph_io(cfg: Config) -> tuple[list[str], list[str]]:
    """Graph input and output names of the joint export for this variant."""
    inputs = [names.RGB]
    if cfg.loss.has_teacher:
        inputs.append(names.DEPTH_HEATMAP)
    inputs.append(names.INSTRUCTION)
    outputs: list[str] = []
    if cfg.loss.has_student:
        outputs += [*names.STUDENT_OUTPUTS, names.ENCODER_BOUNDARY]
    if cfg.loss.has_teacher:
        outputs += list(names.TEACHER_OUTPUTS)
    return inputs, outputs


class JointGraph(nn.Module):
    """The traced module: both paths from one set of inputs, outputs in ``graph_io`` order.
    The student path never reads ``depth_heatmap``, so stripping the teacher outputs
    leaves a graph whose only inputs are rgb and instruction."""

    def __init__(self, model: MonoLift):
        super().__init__()
        self.model = model

    def forward(self, *args):
        lc = self.model.cfg.loss
        if lc.has_teacher:
            rgb, depth, instr = args
        else:
            (rgb, instr), depth = args, None
        outs = []
        f_rgb = None
        if lc.has_student:
            s = self.model.student(rgb, instr)
            f_rgb = s["spa"]
            outs += [s["mean"], s["std"], s["spa"]]
        if lc.has_teacher:
            t = self.model.teacher(rgb, depth, instr, f_rgb)
            outs += [t["mean"], t["std"]]
        return tuple(outs)


def sample_inputs(cfg: Config, batch: int, seed: int) -> dict[str, np.ndarray]:
    m = cfg.model
    g = np.random.default_rng(seed)
    shape = (batch, m.history, m.image_size, m.image_size, 3)
    x = {names.RGB: g.integers(0, 256, shape, dtype=np.uint8)}
    if cfg.loss.has_teacher:
        x[names.DEPTH_HEATMAP] = g.integers(0, 256, shape, dtype=np.uint8)
    e = g.standard_normal((batch, m.lang_dim)).astype(np.float32)
    x[names.INSTRUCTION] = e / np.linalg.norm(e, axis=1, keepdims=True)  # like MiniLM: unit norm
    return x


def sensor_depth_samples(cfg: Config, batch: int, seed: int) -> dict[str, np.ndarray]:
    """For a teacher: metric depth like a sensor's (smooth, 0.3-2.5 m, a few invalid zero
    pixels in one frame) and its heatmaps by ``depth.depth_to_heatmap``, the reference for the heatmap
    ops the compiler writes into an ``rgbd-sensor`` artifact."""
    if not cfg.loss.has_teacher:
        return {}
    m = cfg.model
    g = np.random.default_rng(seed)
    s = m.image_size
    yy, xx = np.meshgrid(np.linspace(0, 1, s), np.linspace(0, 1, s), indexing="ij")
    base = g.uniform(0.3, 1.2, (batch, m.history, 1, 1)) + g.uniform(0.2, 1.3, (batch, m.history, 1, 1)) * yy
    depth = (base + 0.05 * np.sin(7 * xx) + g.uniform(0, 0.01, (batch, m.history, s, s))).astype(np.float32)
    # Dropouts (no return) in the first frame only: clamped to MIN_DEPTH, their inverse then
    # dominates that frame's min-max, as in the Python path; the other frames stay smooth.
    depth[0, 0][g.random(depth.shape[2:]) < 0.01] = 0.0
    heat = depth_to_heatmap(depth, cfg.data.heatmap_range or None)
    return {names.SENSOR_DEPTH: depth, names.GOLDEN_SENSOR_HEATMAP: heat}


def _check_writable(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ExportError(f"{out_dir}: cannot create the export directory ({e.strerror})") from None
    if not os.access(out_dir, os.W_OK):
        raise ExportError(f"{out_dir}: export directory is not writable")


def export(cfg: Config, out_dir: str | Path, checkpoint: str | Path | None = None, golden_batch: int = 2) -> dict:
    """Write joint.onnx and golden.npz into ``out_dir``; returns a small report."""
    out_dir = Path(out_dir)
    _check_writable(out_dir)
    state = None
    if checkpoint is not None:
        state = ckpt_io.load(checkpoint)
        ck_cfg = from_dict(state["config"], str(checkpoint))
        if ck_cfg.model != cfg.model or ck_cfg.loss.variant != cfg.loss.variant:
            raise ckpt_io.CheckpointError(
                f"{checkpoint}: trained with model/variant of another config than {cfg.source} "
                f"(checkpoint config sha {ck_cfg.sha256()[:12]})"
            )
        cfg = ck_cfg
    torch.manual_seed(cfg.train.seed)
    model = MonoLift(cfg)
    if state is not None:
        try:
            model.load_state_dict(state["model"])
        except RuntimeError as e:
            raise ckpt_io.CheckpointError(f"{checkpoint}: weights do not fit the model ({e})") from None
    model.eval()
    joint = JointGraph(model).eval()
    in_names, out_names = graph_io(cfg)
    inputs = sample_inputs(cfg, golden_batch, cfg.train.seed + 1)
    args = tuple(torch.from_numpy(inputs[n]) for n in in_names)
    dyn = {n: {0: "batch"} for n in in_names + out_names}
    if names.ENCODER_BOUNDARY in dyn:
        dyn[names.ENCODER_BOUNDARY] = {0: "frames"}

    with torch.no_grad():
        torch_out = [o.numpy() for o in joint(*args)]
    a_dim = cfg.model.action_dim
    if state is not None:
        stats = {k: state[k].numpy().tolist() for k in ("action_mean", "action_std", "action_low", "action_high")}
        instr = dict(zip(state["instructions"], state["instruction_embeddings"].numpy().tolist()))
        step = int(state["step"])
    else:  # fresh weights: identity normalisation, the usual [-1, 1] bounds, no table
        stats = {
            "action_mean": [0.0] * a_dim,
            "action_std": [1.0] * a_dim,
            "action_low": [-1.0] * a_dim,
            "action_high": [1.0] * a_dim,
        }
        instr, step = {}, 0

    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out_dir))
    try:
        onnx_path = tmp / "joint.onnx"
        torch.onnx.export(
            joint,
            args,
            str(onnx_path),
            input_names=in_names,
            output_names=out_names,
            dynamic_axes=dyn,
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
        proto = onnx.load(str(onnx_path))
        if len(proto.functions):
            raise ExportError(f"export produced {len(proto.functions)} model-local functions; tract ignores them")
        meta = {
            names.META_FORMAT: str(names.FORMAT_VERSION),
            names.META_VARIANT: cfg.loss.variant,
            names.META_CONFIG: cfg.to_json(),
            names.META_CONFIG_HASH: cfg.sha256(),
            names.META_HISTORY: str(cfg.model.history),
            names.META_IMAGE_SIZE: f"{cfg.model.image_size},{cfg.model.image_size}",
            names.META_ACTION_DIM: str(a_dim),
            names.META_ACTION_MEAN: json.dumps(stats["action_mean"]),
            names.META_ACTION_STD: json.dumps(stats["action_std"]),
            names.META_ACTION_LOW: json.dumps(stats["action_low"]),
            names.META_ACTION_HIGH: json.dumps(stats["action_high"]),
            names.META_TRAIN_STEP: str(step),
            names.META_INPUTS: json.dumps(in_names),
            names.META_OUTPUTS: json.dumps(out_names),
            names.META_PAD_MODE: names.PAD_REPEAT_FIRST,
            names.META_CONTROL_RATE: str(cfg.control.rate_hz),
            names.META_INSTRUCTIONS: json.dumps(instr),
            names.META_HEATMAP_LUT: json.dumps(COLORMAP.tolist()),
            names.META_HEATMAP_RANGE: json.dumps(cfg.data.heatmap_range),
        }
        if state is not None and state.get("dataset_source"):
            meta[names.META_DATASET] = json.dumps(state["dataset_source"], sort_keys=True)
        if cfg.loss.has_student:
            meta[names.META_ENCODER_BOUNDARY] = names.ENCODER_BOUNDARY
            meta[names.META_BOUNDARY_LAYOUT] = "frame-major [B*H, N, D]: row b*H + t is frame t of sample b"
        if cfg.loss.has_student:  # the tracer leaves N and D symbolic; they are fixed
            out = next(o for o in proto.graph.output if o.name == names.ENCODER_BOUNDARY)
            dims = out.type.tensor_type.shape.dim
            for d, size in zip(dims[1:], (cfg.model.tokens_per_frame, cfg.model.d_model)):
                d.Clear()
                d.dim_value = size
        del proto.metadata_props[:]
        for k, v in meta.items():
            proto.metadata_props.add(key=k, value=v)
        proto.producer_name = "monolift_train"
        onnx.checker.check_model(proto)
        onnx.save(proto, str(onnx_path))
        np.savez(
            tmp / "golden.npz",
            **inputs,
            **dict(zip(out_names, torch_out)),
            **sensor_depth_samples(cfg, golden_batch, cfg.train.seed + 2),
        )
        for name in ("joint.onnx", "golden.npz"):
            os.replace(tmp / name, out_dir / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    parts = parameter_breakdown(model)
    return {
        "onnx": str(out_dir / "joint.onnx"),
        "golden": str(out_dir / "golden.npz"),
        "inputs": in_names,
        "outputs": out_names,
        "deployed_student_params": parts["deployed_student"],
        "teacher_only_params": parts["teacher_only"],
        "train_step": step,
    }
