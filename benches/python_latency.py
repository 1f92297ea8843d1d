"""The student as a user would otherwise run it: PyTorch eager (from the checkpoint) and
onnxruntime-Python (the artifact's student.onnx, and its encoder.onnx + temporal.onnx
streaming pair), on the same frames, 1 and 2 threads. Put beside
`benches/runtime_latency.py` (monolift-run, tract and ort) for the README.

usage: .venv/bin/python benches/python_latency.py --checkpoint RUN/last.pt --artifact DIR [--steps 100]
"""

import argparse
import json
import time
from collections import deque
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from monolift_train import checkpoint
from monolift_train.config import from_dict
from monolift_train.model import MonoLift


def stats(ms):
    a = np.sort(np.asarray(ms))
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def windows(frames, h):
    """The runtime's window: the first frame repeated until H frames exist."""
    ring = deque(maxlen=h)
    for f in frames:
        if not ring:
            ring.extend([f] * h)
        else:
            ring.append(f)
        yield np.stack(ring)[None]


def load_student(checkpoint_path):
    ck = checkpoint.load(checkpoint_path)
    model = MonoLift(from_dict(ck["config"]))
    model.load_state_dict(ck["model"])
    return model.eval()


def step_flops(model, h, ih, iw, instr):
    """FLOPs of one step by torch's own counter (matmuls, convolutions, attention):
    {"full window": ..., "streaming": ..., "encoder": ...}; streaming encodes one frame."""
    from torch.utils.flop_counter import FlopCounterMode

    win0 = torch.zeros((1, h, ih, iw, 3), dtype=torch.uint8)
    with torch.inference_mode():
        with FlopCounterMode(display=False) as fc:
            model.student(win0, torch.from_numpy(instr))
        full_flops = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            model.encoder(win0[:, :1])
        enc_flops = fc.get_total_flops()
    return {"full window": full_flops, "streaming": full_flops - (h - 1) * enc_flops, "encoder": enc_flops}


def torch_full_window_ms(model, frames, h, instr, threads, warmup):
    """PyTorch eager on the full window of every step (the runtime's padding): per-step ms
    after `warmup` steps."""
    torch.set_num_threads(threads)
    wins = [torch.from_numpy(w) for w in windows(frames, h)]
    ti = torch.from_numpy(instr)
    ms = []
    with torch.inference_mode():
        for i, w in enumerate(wins):
            t = time.perf_counter()
            model.student(w, ti)
            if i >= warmup:
                ms.append((time.perf_counter() - t) * 1e3)
    return ms


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--artifact", required=True)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--json", help="also write the rows here")
    a = p.parse_args()
    art = Path(a.artifact)
    m = json.loads((art / "manifest.json").read_text())
    h, (ih, iw) = m["history"], (m["image"]["height"], m["image"]["width"])
    instr = np.asarray(next(iter(m["instructions"].values())), np.float32)[None]
    model = load_student(a.checkpoint)
    n = a.warmup + a.steps
    frames = list(np.random.default_rng(0).integers(0, 256, (n, ih, iw, 3), dtype=np.uint8))
    names = m["tensors"]
    rows = []

    def timed(label, threads, step):
        ms = []
        for i, f in enumerate(frames):
            t = time.perf_counter()
            step(i, f)
            if i >= a.warmup:
                ms.append((time.perf_counter() - t) * 1e3)
        report(label, threads, ms)

    def report(label, threads, ms):
        p50, p99 = stats(ms)
        f = flops["streaming" if "streaming" in label else "full window"]
        rows.append({"runner": label, "threads": threads, "p50_ms": p50, "p99_ms": p99, "gflops": f / p50 / 1e6})
        print(
            f"{label:<34} {threads} thread(s): p50 {p50:7.2f} ms  p99 {p99:7.2f} ms  {f / p50 / 1e6:6.1f} GFLOP/s",
            flush=True,
        )

    flops = step_flops(model, h, ih, iw, instr)
    print(
        f"FLOPs per step: full window {flops['full window'] / 1e9:.3f} G, streaming (1 frame encoded) "
        f"{flops['streaming'] / 1e9:.3f} G (encoder {flops['encoder'] / 1e9:.3f} G per frame)"
    )

    for threads in (1, 2):
        report("pytorch eager, full window", threads, torch_full_window_ms(model, frames, h, instr, threads, a.warmup))
        wins = list(windows(frames, h))
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        full = ort.InferenceSession(str(art / m["models"]["full"]["file"]), so, providers=["CPUExecutionProvider"])
        timed(
            "onnxruntime-python, full window",
            threads,
            lambda i, f: full.run(None, {names["rgb"]: wins[i], names["instruction"]: instr}),
        )
        enc = ort.InferenceSession(str(art / m["models"]["encoder"]["file"]), so, providers=["CPUExecutionProvider"])
        tmp = ort.InferenceSession(str(art / m["models"]["temporal"]["file"]), so, providers=["CPUExecutionProvider"])
        ring = deque(maxlen=h)
        tok_in = m["models"]["temporal"]["inputs"][0]["name"]

        def streaming(i, f):
            if i == 0:
                ring.clear()
            tok = enc.run(None, {names["rgb"]: f[None, None]})[0]
            if not ring:
                ring.extend([tok] * h)
            else:
                ring.append(tok)
            tmp.run(None, {tok_in: np.concatenate(ring), names["instruction"]: instr})

        timed("onnxruntime-python, streaming", threads, streaming)
    if a.json:
        Path(a.json).write_text(json.dumps({"flops": flops, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
