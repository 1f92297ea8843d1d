"""Write a tiny LeRobot dataset with the `lerobot` package itself, and what was written.

Runs in LeRobot's own environment (scripts/setup-lerobot.sh), never imported by the tests:

    .venv-lerobot/bin/python lerobot_writer.py v3.0 OUT_DIR     # lerobot 0.6.1
    PYTHONPATH=.lerobot-v21 .venv-lerobot/bin/python lerobot_writer.py v2.1 OUT_DIR   # lerobot 0.3.3

OUT_DIR/dataset is the dataset; OUT_DIR/truth.npz holds, per episode e, ``front_e``,
``wrist_e`` (v3.0), ``depth_e`` (v3.0, metres), ``action_e``, ``state_e`` and the task texts.
Frames are smooth moving patterns, different from frame to frame, so that a codec keeps them
close and a frame matched to the wrong row is visible.
"""

import json
import sys
from pathlib import Path

import numpy as np

version, out = sys.argv[1], Path(sys.argv[2])
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

try:
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION
except ImportError:
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION
assert CODEBASE_VERSION == version, f"this lerobot writes {CODEBASE_VERSION}, asked for {version}"

FPS = 10
TASKS = ["pick up the red cube", "open the top drawer"]
LENGTHS = [12, 9, 14]
H, W = 32, 32


def pattern(h, w, e, t, phase):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.empty((h, w, 3), np.float32)
    for c in range(3):
        img[..., c] = 128 + 90 * np.sin(2 * np.pi * (x / w + 0.09 * t + 0.31 * e + c / 3 + phase)) * np.cos(
            2 * np.pi * (y / h * 0.5 + 0.05 * t)
        )
    return np.clip(img, 0, 255).astype(np.uint8)


def depth_map(h, w, e, t):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return (0.6 + 0.02 * t + 0.1 * e + 0.5 * x / w + 0.2 * y / h).astype(np.float32)[..., None]


feats = {
    "observation.images.front": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
    "action": {"dtype": "float32", "shape": (7,), "names": None},
}
if version == "v2.1":  # images in the rows (PNG), as LeRobot's LIBERO ports store them
    feats["observation.images.side"] = {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]}
if version == "v3.0":
    feats["observation.images.wrist"] = {
        "dtype": "video",
        "shape": (24, 40, 3),
        "names": ["height", "width", "channels"],
    }
    feats["observation.images.front_depth"] = {
        "dtype": "video",
        "shape": (H, W, 1),
        "names": ["height", "width", "channels"],
        "info": {"is_depth_map": True},
    }
ds = LeRobotDataset.create("monolift/tiny", fps=FPS, features=feats, root=out / "dataset", use_videos=True)
rng = np.random.default_rng(7)
truth = {}
for e, n in enumerate(LENGTHS):
    task = TASKS[e % 2]
    acts = rng.standard_normal((n, 7)).astype(np.float32)
    state = rng.standard_normal((n, 8)).astype(np.float32)
    fronts, wrists, depths, sides = [], [], [], []
    for t in range(n):
        frame = {"observation.images.front": pattern(H, W, e, t, 0.0), "observation.state": state[t], "action": acts[t]}
        fronts.append(frame["observation.images.front"])
        if version == "v2.1":
            frame["observation.images.side"] = pattern(H, W, e, t, 0.25)
            sides.append(frame["observation.images.side"])
        if version == "v3.0":
            frame["observation.images.wrist"] = pattern(24, 40, e, t, 0.5)
            frame["observation.images.front_depth"] = depth_map(H, W, e, t)
            wrists.append(frame["observation.images.wrist"])
            depths.append(frame["observation.images.front_depth"][..., 0])
        if version == "v3.0":
            frame["task"] = task
            ds.add_frame(frame)
        else:
            ds.add_frame(frame, task=task)
    ds.save_episode()
    truth[f"front_{e}"], truth[f"action_{e}"], truth[f"state_{e}"] = np.stack(fronts), acts, state
    if version == "v3.0":
        truth[f"wrist_{e}"], truth[f"depth_{e}"] = np.stack(wrists), np.stack(depths)
    else:
        truth[f"side_{e}"] = np.stack(sides)
if hasattr(ds, "finalize"):
    ds.finalize()
np.savez(out / "truth.npz", tasks=np.array(json.dumps([TASKS[e % 2] for e in range(len(LENGTHS))])), **truth)
print(f"wrote {version} dataset with {len(LENGTHS)} episodes to {out / 'dataset'}")
