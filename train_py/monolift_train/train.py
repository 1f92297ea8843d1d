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
from . import language
from .config import Config, from_dict
from .data import DatasetError, Windows, read_dataset, write_heatmaps
from .losses import monolift_loss
from .model import MonoLift, format_breakdown, parameter_breakdown


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def resolve(path: str) -> Path:
    """Config paths are relative to the repository root unless absolute."""
    p = Path(path)
    return p if p.is_absolute() else repo_root() / p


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
    every frame of the window and for every stream in ``frames`` ([B, H, h, w, 3] each)."""
    b, _, h, w, _ = frames[0].shape
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, b))
    out = []
    for x in frames:
        xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
        out.append(np.stack([xp[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(b)]))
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
        if self.fields is None:
            self.fields = list(row.keys())
            self.rows.append(row)
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)


def load_training_data(cfg: Config, rank: int, world: int):
    """The dataset as windows, with heatmaps made once (rank 0) if the variant needs them."""
    path = resolve(cfg.data.path)
    need_heat = cfg.loss.has_teacher
    if need_heat and rank == 0:
        try:
            read_dataset(path, cfg.data.camera, cfg.data.tasks or None, need_heatmap=True)
        except DatasetError as e:
            if "heatmap" not in str(e):
                raise
            n = write_heatmaps(path, cfg.data.camera, cfg.data.depth_source)
            print(f"heatmaps: wrote {n} demos to {path}", file=sys.stderr)
    if world > 1:
        dist.barrier()
    demos = read_dataset(path, cfg.data.camera, cfg.data.tasks or None, need_heatmap=need_heat)
    if demos.image_size != (cfg.model.image_size, cfg.model.image_size):
        raise DatasetError(f"{path}: frames are {demos.image_size[0]}x{demos.image_size[1]} but "
                           f"model.image_size is {cfg.model.image_size} ({cfg.source})")
    if demos.action_dim != cfg.model.action_dim:
        raise DatasetError(f"{path}: actions have {demos.action_dim} dims but model.action_dim is "
                           f"{cfg.model.action_dim} ({cfg.source})")
    emb = language.embed(demos.unique_instructions())
    return demos, Windows(demos, cfg.model.history, emb)


def train(cfg: Config, resume: bool = False, fresh: bool = False, stop_after: int | None = None,
          restart_if_changed: bool = False) -> Path:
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
        raise ckpt_io.CheckpointError(f"{last}: a checkpoint exists; pass --resume to continue it "
                                      f"or --fresh to start over")
    torch.manual_seed(cfg.train.seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)

    demos, windows = load_training_data(cfg, rank, world)
    model = MonoLift(cfg)
    if cfg.model.head == "discrete":  # bins over the action bounds, in the normalised space
        model.head.set_action_range((demos.action_low - demos.action_mean) / demos.action_std,
                                    (demos.action_high - demos.action_mean) / demos.action_std)
    model = model.to(device)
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
                print(f"train: {last} was trained with another config; moved to {aside}, starting over",
                      file=sys.stderr)
            if world > 1:
                dist.barrier()
            state = None
    if state is not None:
        saved = from_dict(state["config"], str(last))
        if saved.to_dict() != cfg.to_dict():
            raise ckpt_io.CheckpointError(f"{last}: was trained with another config "
                                          f"(sha {saved.sha256()[:12]} vs {cfg.sha256()[:12]} of {cfg.source})")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng_torch"])
        start = int(state["step"])
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(cfg.to_json())
        print(f"monolift train: {cfg.name} variant={cfg.loss.variant} device={device} world={world} "
              f"samples={len(windows)} demos={len(demos.demo_names)} steps {start}->{cfg.train.steps}",
              file=sys.stderr)
        print(format_breakdown(parameter_breakdown(model)), file=sys.stderr)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    log = MetricsLog(out_dir / "metrics.csv", start) if main else None

    def save(step: int):
        if not main:
            return
        ckpt_io.save_atomic({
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
        }, last)

    end = cfg.train.steps if stop_after is None else min(cfg.train.steps, start + stop_after)
    bar = tqdm(total=cfg.train.steps, initial=start, disable=not main, desc="train", mininterval=1.0,
               dynamic_ncols=True, file=sys.stderr)
    net.train()
    t0 = time.perf_counter()
    for step in range(start, end):
        rng = np.random.default_rng([cfg.train.seed, rank, step])
        idx = rng.integers(0, len(windows), size=cfg.train.batch_size)
        rgb, heat, instr, target = windows.batch(idx, cfg.loss.has_teacher)
        if cfg.train.augment_shift:
            streams = random_shift([rgb] + ([heat] if heat is not None else []), cfg.train.augment_shift, rng)
            rgb, heat = streams[0], (streams[1] if heat is not None else None)
        rgb_t = torch.from_numpy(rgb).to(device)
        heat_t = torch.from_numpy(heat).to(device) if heat is not None else None
        out = net(rgb_t, heat_t, torch.from_numpy(instr).to(device))
        loss, parts = monolift_loss(out, torch.from_numpy(target).to(device), cfg.loss, cfg.model.history, step)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"step {step}: non-finite loss {loss.item()} "
                                     f"({ {k: v.item() for k, v in parts.items()} })")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        sched.step()
        done = step + 1
        if main:
            bar.update(1)
            if done % cfg.train.log_every == 0 or done == end:
                dt = time.perf_counter() - t0
                row = {"step": done, "loss": f"{loss.item():.6f}",
                       **{k: f"{v.item():.6f}" for k, v in parts.items()},
                       "lr": f"{sched.get_last_lr()[0]:.3e}", "grad_norm": f"{gnorm.item():.4f}",
                       "samples_per_s": f"{cfg.train.batch_size * world * (done - start) / dt:.1f}"}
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
