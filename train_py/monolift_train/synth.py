"""A small synthetic "reach" world in the same on-disk format as real demonstrations.

It lets training, export and the compiler run without a simulator (CI, the quickstart
without MuJoCo). Scene: a tilted table (depth grows down the image), a red and a blue
target block standing on it (closer to the camera than the table), and the gripper, a
white disc. The instruction names one target; the scripted expert moves the gripper
toward it with a proportional controller and closes the gripper when it is there. The
colour in the instruction decides the goal, so the policy must read the instruction.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import Episode, write_dataset

TASKS = {
    "synthetic-reach-red": "reach the red block",
    "synthetic-reach-blue": "reach the blue block",
}
_COLOURS = {"red": (220, 40, 40), "blue": (40, 70, 220)}


def _render(size: int, agent: np.ndarray, blocks: dict[str, np.ndarray]):
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size  # (h, w) in [0, 1)
    rgb = np.empty((size, size, 3), np.uint8)
    rgb[...] = (150 + 40 * yy[..., None]).astype(np.uint8)  # table shading
    depth = (1.0 + 0.5 * yy).astype(np.float32)  # metres: the table recedes upward
    for name, pos in blocks.items():
        inside = (np.abs(xx - pos[0]) < 0.08) & (np.abs(yy - pos[1]) < 0.08)
        rgb[inside] = _COLOURS[name]
        depth[inside] -= 0.15
    disc = (xx - agent[0]) ** 2 + (yy - agent[1]) ** 2 < 0.05**2
    rgb[disc] = 250
    depth[disc] -= 0.3
    return rgb, depth


def make_episode(rng: np.random.Generator, task: str, size: int, steps: int) -> Episode:
    colour = task.rsplit("-", 1)[-1]
    blocks = {c: rng.uniform(0.15, 0.85, 2).astype(np.float32) for c in _COLOURS}
    agent = rng.uniform(0.1, 0.9, 2).astype(np.float32)
    rgbs, depths, acts, props = [], [], [], []
    for _ in range(steps):
        rgb, depth = _render(size, agent, blocks)
        delta = blocks[colour] - agent
        near = float(np.linalg.norm(delta)) < 0.05
        a = np.array([*np.clip(6.0 * delta, -1, 1), 0.0, 1.0 if near else -1.0], np.float32)
        rgbs.append(rgb)
        depths.append(depth)
        acts.append(a)
        props.append(np.array([*agent, 0.0, a[3]], np.float32))
        agent = np.clip(agent + 0.05 * a[:2], 0.0, 1.0).astype(np.float32)
    return Episode(
        task=task,
        instruction=TASKS[task],
        rgb=np.stack(rgbs),
        actions=np.stack(acts),
        depth=np.stack(depths),
        proprio=np.stack(props),
    )


def make_dataset(out: str | Path, size: int, episodes_per_task: int, steps: int, seed: int, camera: str) -> Path:
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, task, size, steps) for _ in range(episodes_per_task) for task in TASKS]
    write_dataset(out, eps, camera, env="synthetic", action_low=-np.ones(4), action_high=np.ones(4))
    return Path(out)
