"""The training loop: teacher + student with TriKD, one readable function.

CPU by default, CUDA when present; under ``torchrun`` every process is a DDP rank (gloo on
CPU, NCCL on CUDA) and only rank 0 writes files.

Reproducibility: the batch of step s on rank r is drawn from a generator seeded with
(seed, r, s), augmentation included. Nothing about the data order lives in the process, so
a run resumed from a checkpoint draws exactly the batches the uninterrupted run would
have, and on the CPU ends with the same weights.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from . import checkpoint as ckpt_io
from . import language, norm_kernel
from .config import Config, changed_keys, from_dict
from .dataset import DatasetError, read_for_config
from .losses import monolift_loss, term_weights
from .model import BasicBlock, MonoLift, format_breakdown, parameter_breakdown
from .paths import resolve
from .provenance import git_state, sha256_file
from .windows import Windows

PROVENANCE = "provenance.json"
VALIDATION = "validation.csv"
COLLAPSE_SPREAD = 1e-3
"""Below this across-frame spread of the encoder's RGB tokens (relative to their across-frame
mean) the encoder no longer looks at its images. The hard study's collapsed TriKD seeds
showed 1e-4 (an image-independent encoder meets Eq. 2 on raw tokens), its healthy runs
0.33-1.24 (README, the hard study's result; ``scripts/spatial_collapse.py``)."""
COLLAPSE_WINDOWS = 64


def select_device(name: str) -> torch.device:
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise RuntimeError("train.device = 'cuda' but no CUDA device is available")
        rank = int(os.environ.get("LOCAL_RANK", 0))
        return torch.device("cuda", rank)
    return torch.device("cpu")


def lr_lambda(cfg: Config):
    t = cfg.train

    def f(step: int) -> float:
        if step < t.warmup_steps:
            return (step + 1) / t.warmup_steps
        progress = min(1.0, (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps))
        return t.min_lr_ratio + (1 - t.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


def random_shift(frames: list[np.ndarray], pad: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Pad by ``pad`` (edge) and crop back at one random offset per sample, the same for
    every frame of the window and for every stream in ``frames`` ([B, H, h, w, 3] each).
    (A single clamped fancy-indexing gather gives the same bytes but took 5x longer.)"""
    b, _, h, w, _ = frames[0].shape
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, b))
    out = []
    for x in frames:
        xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
        out.append(np.stack([xp[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)]))
    return out


def draw_batch(cfg: Config, windows: Windows, rank: int, step: int):
    """The batch of ``step`` on ``rank`` (augmented), drawn from its own generator."""
    rng = np.random.default_rng([cfg.train.seed, rank, step])
    idx = rng.integers(0, len(windows), size=cfg.train.batch_size)
    rgb, heat, instr, target = windows.batch(idx, cfg.loss.needs_heatmaps)
    if cfg.train.augment_shift:
        streams = random_shift([rgb] + ([heat] if heat is not None else []), cfg.train.augment_shift, rng)
        rgb, heat = streams[0], (streams[1] if heat is not None else None)
    return rgb, heat, instr, target


class TrainingError(RuntimeError):
    """A training setting this machine cannot honour (e.g. strict bf16 without support)."""


def bf16_supported(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def resolve_precision(cfg: Config, device: torch.device, supported=bf16_supported) -> str:
    """The precision the run really uses: ``train.precision``, or fp32 with one warning line
    when bf16 is asked for on a device without it (an error if ``precision_strict``)."""
    want = cfg.train.precision
    if want == "bf16" and not supported(device):
        if cfg.train.precision_strict:
            raise TrainingError(
                f"train.precision = 'bf16' but {device} has no bf16 support "
                f"(train.precision_strict = true; {cfg.source})"
            )
        print(f"warning: train.precision = 'bf16' but {device} has no bf16 support; training in fp32", file=sys.stderr)
        return "fp32"
    return want


def apply_threads(cfg: Config) -> None:
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    if cfg.train.interop_threads:
        try:
            torch.set_num_interop_threads(cfg.train.interop_threads)
        except RuntimeError as e:  # only settable before the first parallel work of the process
            print(f"warning: train.interop_threads not applied ({e})", file=sys.stderr)


def speed_options(cfg: Config, model: MonoLift) -> MonoLift:
    """Set the training-only layout and fusion switches of ``cfg.train`` on ``model``."""
    model.encoder.fused_stem = cfg.train.fused_stem
    fused_norm = cfg.train.fused_norm
    on_cpu = all(p.device.type == "cpu" for p in model.parameters())
    fused_norm = fused_norm and on_cpu and norm_kernel.available()  # a CPU kernel
    for block in model.modules():
        if isinstance(block, BasicBlock):
            block.fused_norm = fused_norm
    model.encoder.stem_kernel = fused_norm  # with fused_stem: the stem's op in C++ too
    model.encoder.channels_last = cfg.train.channels_last
    model.one_encoder_call = cfg.train.one_encoder_call
    if cfg.train.channels_last:
        model.encoder.to(memory_format=torch.channels_last)
    return model


class Step:
    """One optimiser step: forward (autocast if bf16), the loss, backward, clipping, AdamW.

    With ``train.compile``, ``torch.compile`` takes the part of the step made of many small
    ops: fusion, decoder, head and the loss (the encoder's convolutions are oneDNN calls
    either way, and inductor's code for its GroupNorms was slower than eager's here). Under
    DDP the whole forward is compiled instead (the wrapper must see the forward call). If
    compiling or running the compiled code raises, the step warns once, is redone eagerly
    (no optimiser state has changed yet) and the run stays eager."""

    def __init__(
        self,
        cfg: Config,
        net: torch.nn.Module,
        model: MonoLift,
        opt,
        device: torch.device,
        precision: str,
        teacher: MonoLift | None = None,
    ):
        self.cfg, self.net, self.model, self.opt, self.device = cfg, net, model, opt, device
        self.teacher = teacher  # loss.teacher_checkpoint: frozen, in eval mode
        self.dtype = torch.bfloat16 if precision == "bf16" else None
        self.compiled = None
        if cfg.train.compile:
            try:
                self.compiled = torch.compile(self._tail_loss if net is model else self._loss)
            except Exception as e:  # e.g. no C++ compiler, unsupported Python
                print(
                    f"warning: torch.compile unavailable ({type(e).__name__}: {e}); training eagerly", file=sys.stderr
                )

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=self.dtype or torch.float32, enabled=self.dtype is not None)

    def _tail_loss(self, f_rgb, f_dep, instr, target, k, frozen=None):
        with self._autocast():
            out = self.model.from_tokens(f_rgb, f_dep, instr)
        return self._objective(out, target, k, frozen)

    def _frozen_outputs(self, rgb, heat, instr):
        """The frozen teacher's outputs on this batch (constants), or None."""
        if self.teacher is None:
            return None
        with torch.no_grad(), self._autocast():
            return self.teacher.from_tokens(*self.teacher.encode(rgb, heat), instr)["teacher"]

    def _objective(self, out, target, k, frozen=None):
        if frozen is not None:
            out = {**out, "teacher": frozen}
        if self.dtype is not None:  # the loss in fp32, whatever the forward pass computed in
            out = {p: {n: v.float() for n, v in o.items()} for p, o in out.items()}
        return monolift_loss(out, target, self.cfg.loss, self.cfg.model.history, scale=k)

    def _loss(self, rgb, heat, instr, target, k, frozen=None):
        with self._autocast():
            out = self.net(rgb, heat, instr)
        return self._objective(out, target, k, frozen)

    def _compiled_loss(self, rgb, heat, instr, target, k, frozen=None):
        # k as a tensor: a compiled graph would specialise on (recompile for) each float
        k = torch.tensor(k, device=self.device)
        if self.net is not self.model:
            return self.compiled(rgb, heat, instr, target, k, frozen)
        with self._autocast():
            f_rgb, f_dep = self.model.encode(rgb, heat)
        return self.compiled(f_rgb, f_dep, instr, target, k, frozen)

    def _forward_backward(self, loss_fn, rgb, heat, instr, target, step: int, k: float, norms: dict | None):
        frozen = self._frozen_outputs(rgb, heat, instr)
        loss, parts = loss_fn(rgb, heat, instr, target, k, frozen)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"step {step}: non-finite loss {loss.item()} ({ {n: v.item() for n, v in parts.items()} })"
            )
        if norms is not None:
            norms.update(term_grad_norms(self.model, parts, term_weights(self.cfg.loss, k)))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        return loss, parts

    def __call__(self, rgb, heat, instr, target, step: int, grad_norms: bool = False):
        """One step; with ``grad_norms`` (an eager step only: the compiled graph's backward
        runs once) also each loss term's gradient norm on the shared modules, in
        ``self.last_norms``."""
        k = self.cfg.loss.distill_scale(step)
        done = None
        self.last_norms = {}
        if self.compiled is not None and not grad_norms:
            try:
                done = self._forward_backward(self._compiled_loss, rgb, heat, instr, target, step, k, None)
            except FloatingPointError:
                raise
            except Exception as e:  # compiling (forward or the lazily compiled backward) failed
                first = str(e).splitlines()[0] if str(e) else ""
                print(
                    f"warning: compiled step failed ({type(e).__name__}: {first}); training eagerly from step {step}",
                    file=sys.stderr,
                )
                self.compiled = None
        loss, parts = done or self._forward_backward(
            self._loss, rgb, heat, instr, target, step, k, self.last_norms if grad_norms else None
        )
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        self.opt.step()
        return loss, parts, gnorm


SHARED_MODULES = ("encoder", "decoder")


def spread(f: torch.Tensor) -> float:
    """Tokens [F, N, D]: their across-frame std over the norm of their across-frame mean, per
    token (norms averaged over tokens); 0 when every frame has the same tokens."""
    mean = f.mean(0).norm(dim=-1).mean()
    return float(f.std(0).norm(dim=-1).mean() / mean.clamp_min(1e-12))


def token_spread(model: MonoLift, rgb: torch.Tensor) -> float:
    """:func:`spread` of E(rgb) for [B, H, h, w, 3] uint8 windows. No gradient, no random draw."""
    with torch.no_grad():
        return spread(model.encoder(rgb).float())


def collapse_warning(cfg: Config, step: int, value: float) -> str:
    """The one line a run prints when its encoder stops looking at its images."""
    why = ""
    shared = not cfg.loss.frozen_teacher  # a frozen teacher's target does not move with the student's encoder
    if cfg.loss.uses_spatial and cfg.loss.spatial_norm == "none" and shared:
        why = (
            "; with one shared encoder, Eq. 2 on raw tokens has this trivial minimum: loss.spatial_norm = "
            '"frame" or a frozen teacher (loss.teacher_checkpoint) has none'
        )
    return (
        f"warning: step {step}: the encoder's RGB tokens no longer depend on the image (across-frame spread "
        f"{value:.1e} of their mean, under {COLLAPSE_SPREAD:g}): the policy cannot see{why}"
    )


def term_grad_norms(model: MonoLift, parts: dict, weights: dict[str, float]) -> dict[str, float]:
    """``gn_<module>_<term>``: the L2 norm of the gradient that each weighted loss term
    (as it enters the total) sends to the shared encoder and the shared decoder. One
    ``autograd.grad`` per term through the retained graph; nothing accumulates into
    ``.grad``, so the step that follows is unchanged."""
    params = {m: [p for p in getattr(model, m).parameters() if p.requires_grad] for m in SHARED_MODULES}
    flat = [p for m in SHARED_MODULES for p in params[m]]
    out = {}
    for name, value in parts.items():
        w = weights.get(name, 1.0)
        grads = torch.autograd.grad(w * value, flat, retain_graph=True, allow_unused=True) if w else [None] * len(flat)
        i = 0
        for m in SHARED_MODULES:
            sq = 0.0
            for g in grads[i : i + len(params[m])]:
                if g is not None:
                    sq += float(g.float().pow(2).sum())
            out[f"gn_{m}_{name}"] = math.sqrt(sq)
            i += len(params[m])
    return out


class MetricsLog:
    """``metrics.csv``: one row per logged step; on resume the rows after the checkpoint
    (from the interrupted run) are dropped so the file reads as one run."""

    def __init__(self, path: Path, start_step: int):
        self.path = path
        self.rows: list[dict] = []
        if start_step > 0 and path.exists():
            with open(path, newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        self.fields: list[str] | None = list(self.rows[0].keys()) if self.rows else None
        self.last_step = int(self.rows[-1]["step"]) if self.rows else None
        self._rewrite()

    def _rewrite(self):
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            if self.fields:
                w = csv.DictWriter(f, self.fields)
                w.writeheader()
                w.writerows(self.rows)
        tmp.replace(self.path)

    def append(self, row: dict):
        self.last_step = int(row["step"])
        if self.fields is None:
            self.fields = list(row.keys())
            self.rows.append(row)
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)


def load_training_data(cfg: Config, rank: int, world: int):
    """The dataset as windows. A variant with a teacher needs the file's heatmaps, made from
    ``data.depth_source`` by the heatmap stage (``python -m monolift_train heatmaps``, or the
    data stage); training reads them and never writes the data file."""
    path = resolve(cfg.data.path)
    need_heat = cfg.loss.needs_heatmaps
    demos = read_for_config(cfg, path, need_heat)
    if demos.image_size != (cfg.model.image_size, cfg.model.image_size):
        raise DatasetError(
            f"{path}: frames are {demos.image_size[0]}x{demos.image_size[1]} but "
            f"model.image_size is {cfg.model.image_size} ({cfg.source})"
        )
    if demos.action_dim != cfg.model.action_dim:
        raise DatasetError(
            f"{path}: actions have {demos.action_dim} dims but model.action_dim is "
            f"{cfg.model.action_dim} ({cfg.source})"
        )
    emb = language.embed(demos.unique_instructions())
    return demos, Windows(demos, cfg.model.history, emb)


def load_frozen_teacher(cfg: Config, demos, device: torch.device) -> tuple[MonoLift, str]:
    """``loss.teacher_checkpoint``: a finished ``rgbd`` run trained on this run's data with
    this run's model, as a frozen module in eval mode; and its file's sha256. Anything else
    is refused, naming what differs. Building it leaves the global RNG untouched (the
    student draws and trains as ``rgb-only`` does for the same seed)."""
    path = resolve(cfg.loss.teacher_checkpoint)
    where = f"loss.teacher_checkpoint {path}"
    if not path.is_file():
        raise ckpt_io.CheckpointError(f"{where}: no such file (train the rgbd run first)")
    state = ckpt_io.load(path)
    tcfg = from_dict(state["config"], str(path))
    if tcfg.loss.variant != "rgbd":
        raise ckpt_io.CheckpointError(
            f"{where}: a frozen teacher is an rgbd run (the teacher alone); this one is {tcfg.loss.variant!r}"
        )
    if int(state["step"]) != tcfg.train.steps:
        raise ckpt_io.CheckpointError(
            f"{where}: stopped at step {state['step']} of {tcfg.train.steps}; finish (resume) that run first"
        )
    mine, theirs = cfg.to_dict(), tcfg.to_dict()
    diff = [
        f"{k} {a!r} (teacher) vs {b!r}"
        for sec in ("model", "data")
        for k, a, b in changed_keys({sec: theirs[sec]}, {sec: mine[sec]})
    ]
    if diff:
        raise ckpt_io.CheckpointError(f"{where}: the teacher was trained with another model or data: {'; '.join(diff)}")
    same = np.allclose(state["action_mean"].numpy(), demos.action_mean) and np.allclose(
        state["action_std"].numpy(), demos.action_std
    )
    if not same or list(state["instructions"]) != list(demos.unique_instructions()):
        raise ckpt_io.CheckpointError(
            f"{where}: the teacher's action statistics or instructions differ from {cfg.data.path}'s "
            f"(the data file changed since the teacher was trained)"
        )
    with torch.random.fork_rng(devices=[]):
        teacher = MonoLift(tcfg)
    teacher.load_state_dict(state["model"])
    teacher = speed_options(cfg, teacher.to(device)).eval().requires_grad_(False)
    return teacher, sha256_file(path)


def train(
    cfg: Config,
    resume: bool = False,
    fresh: bool = False,
    stop_after: int | None = None,
    restart_if_changed: bool = False,
) -> Path:
    """Train ``cfg``; returns the path of the final checkpoint (``out_dir/last.pt``).

    ``stop_after`` ends the run after that many steps of this invocation, checkpoint
    written (used to test resumption without killing a process). ``restart_if_changed``
    (with ``resume``): a checkpoint trained with another config is not an error; its whole
    run directory is moved aside to ``<out_dir>.<its config sha12>`` and training starts
    over (what ``monolift-compile build`` asks for after a config edit).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = select_device(cfg.train.device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    main = rank == 0
    out_dir = resolve(cfg.train.out_dir)
    last = out_dir / ckpt_io.LAST
    if last.exists() and not (resume or fresh):
        raise ckpt_io.CheckpointError(
            f"{last}: a checkpoint exists; pass --resume to continue it or --fresh to start over"
        )
    torch.manual_seed(cfg.train.seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    apply_threads(cfg)
    precision = resolve_precision(cfg, device)

    demos, windows = load_training_data(cfg, rank, world)
    model = MonoLift(cfg)
    if cfg.model.head == "discrete":  # bins over the action bounds, in the normalised space
        model.head.set_action_range(
            (demos.action_low - demos.action_mean) / demos.action_std,
            (demos.action_high - demos.action_mean) / demos.action_std,
        )
    model = speed_options(cfg, model.to(device))
    teacher, teacher_sha = load_frozen_teacher(cfg, demos, device) if cfg.loss.frozen_teacher else (None, "")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    start = 0
    state = ckpt_io.load(last) if resume and last.exists() else None
    if state is not None and restart_if_changed:
        saved = from_dict(state["config"], str(last))
        if saved.to_dict() != cfg.to_dict():
            aside = out_dir.with_name(f"{out_dir.name}.{saved.sha256()[:12]}")
            if main:
                k = 1
                while aside.exists():
                    aside, k = out_dir.with_name(f"{out_dir.name}.{saved.sha256()[:12]}.{k}"), k + 1
                out_dir.rename(aside)
                print(
                    f"train: {last} was trained with another config; moved to {aside}, starting over", file=sys.stderr
                )
            if world > 1:
                dist.barrier()
            state = None
    if state is not None:
        saved = from_dict(state["config"], str(last))
        if saved.to_dict() != cfg.to_dict():
            diff = ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changed_keys(saved.to_dict(), cfg.to_dict()))
            raise ckpt_io.CheckpointError(
                f"{last}: was trained with another config "
                f"(sha {saved.sha256()[:12]} vs {cfg.sha256()[:12]} of {cfg.source}; "
                f"changed: {diff}); pass --restart-if-changed to start over"
            )
        if state.get("teacher_sha256", "") != teacher_sha:
            raise ckpt_io.CheckpointError(
                f"{last}: was trained with a frozen teacher of sha256 {state.get('teacher_sha256', '')[:12] or 'none'}, "
                f"but {cfg.loss.teacher_checkpoint} is now {teacher_sha[:12]}; pass --fresh to start over"
            )
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng_torch"])
        start = int(state["step"])
    # Which code built the run: one segment per (commit, clean) it was trained under.
    segments = [dict(x) for x in state.get("provenance", [])] if state is not None else []
    here = git_state()
    if not segments or (segments[-1]["commit"], segments[-1]["clean"]) != (here["commit"], here["clean"]):
        segments.append({"from_step": start, "commit": here["commit"], "clean": here["clean"]})
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(cfg.to_json())
        (out_dir / PROVENANCE).write_text(json.dumps({"segments": segments, "dirty": here["dirty"]}, indent=2))
        if not here["clean"]:
            print(
                f"train: the tree is dirty ({', '.join(here['dirty'][:5])}"
                f"{' ...' if len(here['dirty']) > 5 else ''}); the run records it",
                file=sys.stderr,
            )
        print(
            f"monolift train: {cfg.name} variant={cfg.loss.variant} device={device} world={world} "
            f"samples={len(windows)} demos={len(demos.demo_names)} steps {start}->{cfg.train.steps} "
            f"precision={precision} compile={cfg.train.compile} threads={torch.get_num_threads()}",
            file=sys.stderr,
        )
        print(format_breakdown(parameter_breakdown(model)), file=sys.stderr)
    held = None
    if main and cfg.data.heldout_path:
        from .validate import held_out

        held = held_out(
            cfg, resolve(cfg.data.heldout_path), demos.action_mean, demos.action_std, f"the run ({cfg.source})"
        )
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    log = MetricsLog(out_dir / "metrics.csv", start) if main else None
    vlog = MetricsLog(out_dir / VALIDATION, start) if held is not None else None

    collapse_rgb = (  # fixed windows, on the device once: the check draws nothing
        torch.from_numpy(windows.batch(np.arange(min(COLLAPSE_WINDOWS, len(windows))), False)[0]).to(device)
        if main
        else None
    )
    warned = []

    def save(step: int):
        if not main:
            return
        if not warned:
            model.eval()
            now = token_spread(model, collapse_rgb)
            model.train()
            if now < COLLAPSE_SPREAD:
                tqdm.write(collapse_warning(cfg, step, now), file=sys.stderr)  # on a line of its own, under the bar
                warned.append(step)
        if held is not None and vlog.last_step != step:  # eval mode, no RNG drawn: the run goes on as without
            from .validate import flat, measure

            model.eval()
            vlog.append({"step": step, **{k: f"{v:.6f}" for k, v in flat(measure(model, *held)).items()}})
            model.train()
        ckpt_io.save_atomic(
            {
                "format": ckpt_io.CHECKPOINT_FORMAT,
                "step": step,
                "config": cfg.to_dict(),
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "rng_torch": torch.get_rng_state(),
                "action_mean": torch.from_numpy(demos.action_mean),
                "action_std": torch.from_numpy(demos.action_std),
                "action_low": torch.from_numpy(demos.action_low),
                "action_high": torch.from_numpy(demos.action_high),
                "instructions": demos.unique_instructions(),
                "instruction_embeddings": torch.from_numpy(windows.instr_table),
                "provenance": segments,
                "dataset_source": demos.source,
                "teacher_sha256": teacher_sha,
            },
            last,
        )

    end = cfg.train.steps if stop_after is None else min(cfg.train.steps, start + stop_after)
    bar = tqdm(
        total=cfg.train.steps,
        initial=start,
        disable=not main,
        desc="train",
        mininterval=1.0,
        dynamic_ncols=True,
        file=sys.stderr,
    )
    net.train()
    step_fn = Step(cfg, net, model, opt, device, precision, teacher)
    t0 = time.perf_counter()
    for step in range(start, end):
        rgb, heat, instr, target = draw_batch(cfg, windows, rank, step)
        rgb_t = torch.from_numpy(rgb).to(device)
        heat_t = torch.from_numpy(heat).to(device) if heat is not None else None
        done = step + 1
        logged = main and (done % cfg.train.log_every == 0 or done == end)
        loss, parts, gnorm = step_fn(
            rgb_t,
            heat_t,
            torch.from_numpy(instr).to(device),
            torch.from_numpy(target).to(device),
            step,
            grad_norms=logged and cfg.train.grad_norms and world == 1,
        )
        sched.step()
        if main:
            bar.update(1)
            if logged:
                dt = time.perf_counter() - t0
                row = {
                    "step": done,
                    "loss": f"{loss.item():.6f}",
                    **{k: f"{v.item():.6f}" for k, v in parts.items()},
                    "lr": f"{sched.get_last_lr()[0]:.3e}",
                    "grad_norm": f"{gnorm.item():.4f}",
                    "distill_scale": f"{cfg.loss.distill_scale(step):.4f}",
                    **{k: f"{v:.6g}" for k, v in step_fn.last_norms.items()},
                    "samples_per_s": f"{cfg.train.batch_size * world * (done - start) / dt:.1f}",
                }
                log.append(row)
                bar.set_postfix(loss=f"{loss.item():.3f}")
            if done % cfg.train.checkpoint_every == 0 and done != end:
                save(done)
    bar.close()
    save(end)
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return last
