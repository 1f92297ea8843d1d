"""Collection throughput: RGB + depth frames per second of `monolift_train collect`.

usage: .venv/bin/python benches/collect_fps.py [--tasks reach-v3,drawer-open-v3,...]
       [--demos 5] [--size 128] [--workers 2]

Times the whole collection (rollouts, rendering, expert, writing the file) and the render
calls alone, and prints frames/s for both.
"""

import argparse
import tempfile
import time
from pathlib import Path

import h5py

from monolift_train.collect import collect
from monolift_train.render import Camera, make_env


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default="reach-v3,drawer-open-v3,button-press-topdown-v3,door-open-v3")
    p.add_argument("--demos", type=int, default=5)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    tasks = a.tasks.split(",")

    env, variations = make_env(tasks[0], 0)
    env.set_task(variations[0])
    env.reset(seed=0)
    cam = Camera(env, "corner2", a.size)
    for _ in range(5):
        cam.rgb(), cam.depth()
    n, t0 = 50, time.perf_counter()
    for _ in range(n):
        cam.rgb()
        cam.depth()
    per = (time.perf_counter() - t0) / n
    print(
        f"render only, one process: {per * 1e3:.1f} ms per RGB+depth frame = {1 / per:.1f} frames/s at {a.size}x{a.size}"
    )

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "bench.hdf5"
        t0 = time.perf_counter()
        collect(tasks, a.demos, 0, out, "corner2", a.size, 500, workers=a.workers)
        dt = time.perf_counter() - t0
        with h5py.File(out) as f:
            frames = sum(len(f["data"][k]["actions"]) for k in f["data"])
    print(
        f"collection: {frames} RGB+depth frames in {dt:.1f} s with {a.workers} processes = "
        f"{frames / dt:.1f} frames/s at {a.size}x{a.size} (startup included)"
    )


if __name__ == "__main__":
    main()
