"""Training windows over a dataset read into memory.

The sample for step t of a demo is frames t-H+1 .. t, where indices before the first frame
repeat frame 0 (names.PAD_REPEAT_FIRST); the runtime pads the same way. Targets are the
normalised action a_t: (a - action_mean) / action_std.
"""

from __future__ import annotations

import numpy as np

from .dataset import DatasetError, Demos


class Windows:
    """Every (demo, step) of a :class:`Demos` as an H-frame training window."""

    def __init__(self, demos: Demos, history: int, embeddings: dict[str, np.ndarray]):
        self.demos = demos
        self.history = history
        starts, steps, demo_of = [], [], []
        for d in range(len(demos.demo_names)):
            n = demos.offsets[d + 1] - demos.offsets[d]
            starts.append(np.full(n, demos.offsets[d]))
            steps.append(np.arange(n))
            demo_of.append(np.full(n, d))
        self.start = np.concatenate(starts)  # (S,) first frame of the sample's demo
        self.step = np.concatenate(steps)  # (S,) step within the demo
        self.demo_of = np.concatenate(demo_of)
        table = demos.unique_instructions()
        missing = [t for t in table if t not in embeddings]
        if missing:
            raise DatasetError(f"{demos.path}: no embedding for instructions {missing}")
        self.instr_table = np.stack([embeddings[t] for t in table]).astype(np.float32)  # (I, 384)
        index = {t: i for i, t in enumerate(table)}
        self.instr_of_demo = np.array([index[t] for t in demos.instructions])
        self.norm_actions = ((demos.actions - demos.action_mean) / demos.action_std).astype(np.float32)

    def __len__(self) -> int:
        return len(self.step)

    def frame_indices(self, idx: np.ndarray) -> np.ndarray:
        """(B,) sample ids -> (B, H) global frame ids, repeating frame 0 before the start."""
        k = np.arange(-self.history + 1, 1)  # (H,) = -H+1 .. 0
        t = np.maximum(self.step[idx, None] + k[None, :], 0)
        return self.start[idx, None] + t

    def batch(self, idx: np.ndarray, need_heatmap: bool):
        fi = self.frame_indices(idx)
        rgb = self.demos.rgb[fi]  # (B, H, h, w, 3)
        heat = self.demos.heatmap[fi] if need_heatmap else None
        instr = self.instr_table[self.instr_of_demo[self.demo_of[idx]]]  # (B, 384)
        target = self.norm_actions[self.start[idx] + self.step[idx]]  # (B, A)
        return rgb, heat, instr, target
