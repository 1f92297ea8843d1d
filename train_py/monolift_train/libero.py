"""LIBERO files: the same robomimic layout, read by ``dataset.read_dataset``; this module
imports them into a MonoLift dataset.

LIBERO-90 schema (one file per task): ``data.attrs`` holds ``problem_info`` (JSON with the
``language_instruction``), ``env_args``, ``bddl_file_name`` and
``macros_image_convention``; each ``data/demo_<i>`` has ``actions`` (T, 7), ``dones``,
``rewards``, ``robot_states``, ``states`` and ``obs/agentview_rgb``,
``obs/eye_in_hand_rgb`` and proprio streams. Orientation: files made with the
``opengl`` convention (LIBERO's default; assumed when the attribute is missing) store
images bottom-up; they are flipped upright when read. LIBERO has no depth: use a Depth
Anything V2 depth source for the teacher's heatmaps.

The paper's LIBERO protocol is the 8 tasks of LIVING_ROOM_SCENE5 and LIVING_ROOM_SCENE6.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import Episode, read_dataset, write_dataset

SCENES = ("LIVING_ROOM_SCENE5", "LIVING_ROOM_SCENE6")


def task_of(path: Path) -> str:
    """LIBERO names files <SCENE>_<task words>_demo.hdf5."""
    return path.stem.removesuffix("_demo")


def resize(frames: np.ndarray, size: int) -> np.ndarray:
    """Bilinear resize of [T, h, w, 3] uint8 frames (the runtime resizes the same way)."""
    if frames.shape[1] == size and frames.shape[2] == size:
        return frames
    import cv2

    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_LINEAR) for f in frames])


def import_libero(files: list[Path], out: Path, camera: str = "agentview", size: int | None = None) -> int:
    """Convert LIBERO task files into one MonoLift dataset; returns the demo count."""
    eps = []
    for f in files:
        d = read_dataset(f, camera)
        task = task_of(Path(f))
        for i in range(len(d.demo_names)):
            a, b = d.offsets[i], d.offsets[i + 1]
            rgb = d.rgb[a:b] if size is None else resize(d.rgb[a:b], size)
            eps.append(Episode(task=task, instruction=d.instructions[i], rgb=rgb, actions=d.actions[a:b]))
    dim = eps[0].actions.shape[1]
    write_dataset(out, eps, camera, env="libero", action_low=-np.ones(dim), action_high=np.ones(dim))
    return len(eps)
