"""Is a task's goal where its frames show it?

A policy that sees only images can reach a goal that moves between task variations only if
something in the frame moves with it. For each task this module resets ``variations`` of
MT1's seeded task variations and finds the goal's carriers: the sites that sit on the goal
(``env._target_pos``) in every variation, and the bodies that keep one offset to it (the
hoop of basketball, the peg of assembly, the box of box-close). A carrier counts if hiding
it (its geoms or the site moved to a hidden render group) changes at least ``min_pixels``
pixels of the frame at the config's size and camera, in every variation. Verdicts:

- ``fixed``: the goal is the same in every variation (hammer's nail, bin-picking's bin);
  nothing needs to show it.
- ``shown``: the goal moves and a visible carrier moves with it.
- ``hidden``: the goal moves and nothing visible does: the task is dropped from a study.
"""

from __future__ import annotations

import numpy as np

from .render import Camera, make_env

HIDDEN_GROUP = 5  # MuJoCo renders geom and site groups 0-2 by default
MOVES_M = 0.01  # the goal "moves" if two variations' goals are this far apart
SITE_ON_GOAL_M = 0.02
BODY_OFFSET_STD_M = 0.005
BODY_NEAR_M = 0.3
PIXEL_DELTA = 30  # summed |RGB| change for a pixel to count as changed


def _subtree_geoms(model, body: int) -> list[int]:
    bodies = {body}
    for b in range(model.nbody):  # parents come before children in MuJoCo's body order
        if model.body_parentid[b] in bodies and b != 0:
            bodies.add(b)
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies]


def _changed_pixels(cam: Camera, hide) -> int:
    before = cam.rgb().astype(np.int32)
    restore = hide()
    try:
        after = cam.rgb().astype(np.int32)
    finally:
        restore()
    return int((np.abs(before - after).sum(-1) > PIXEL_DELTA).sum())


def _hide_site(model, s: int):
    def hide():
        old = int(model.site_group[s])
        model.site_group[s] = HIDDEN_GROUP

        def restore():
            model.site_group[s] = old

        return restore

    return hide


def _hide_geoms(model, geoms: list[int]):
    def hide():
        old = model.geom_group[geoms].copy()
        model.geom_group[geoms] = HIDDEN_GROUP

        def restore():
            model.geom_group[geoms] = old

        return restore

    return hide


def goal_check(task: str, camera: str, size: int, task_seed: int = 0, variations: int = 8, min_pixels: int = 1) -> dict:
    """The verdict for one task (see the module docstring), with the evidence: the goals'
    spread, each carrier and its fewest changed pixels over the variations."""
    env, tasks = make_env(task, task_seed)
    cam = Camera(env, camera, size)
    try:
        model, data = env.unwrapped.model, env.unwrapped.data
        goals, site_pos, body_pos = [], [], []
        for v in range(variations):
            env.set_task(tasks[v % len(tasks)])
            env.reset(seed=v)
            goals.append(np.array(env.unwrapped._target_pos, float))
            site_pos.append(data.site_xpos.copy())
            body_pos.append(data.xpos.copy())
        goals, site_pos, body_pos = np.array(goals), np.array(site_pos), np.array(body_pos)
        spread = float(max(np.linalg.norm(a - b) for a in goals for b in goals))
        out = {
            "task": task,
            "camera": camera,
            "size": size,
            "variations": variations,
            "goal_spread_m": round(spread, 4),
            "carriers": {},
        }
        if spread < MOVES_M:
            out["verdict"] = "fixed"
            return out
        cands = {}
        for s in range(model.nsite):
            if np.all(np.linalg.norm(site_pos[:, s] - goals, axis=1) < SITE_ON_GOAL_M):
                cands[f"site:{model.site(s).name}"] = _hide_site(model, s)
        for b in range(1, model.nbody):
            off = body_pos[:, b] - goals
            geoms = _subtree_geoms(model, b)
            if geoms and np.all(off.std(0) < BODY_OFFSET_STD_M) and np.linalg.norm(off.mean(0)) < BODY_NEAR_M:
                cands[f"body:{model.body(b).name}"] = _hide_geoms(model, geoms)
        for name, hide in cands.items():
            fewest = None
            for v in range(variations):
                env.set_task(tasks[v % len(tasks)])
                env.reset(seed=v)
                n = _changed_pixels(cam, hide)
                fewest = n if fewest is None else min(fewest, n)
            out["carriers"][name] = fewest
        out["verdict"] = "shown" if any(n >= min_pixels for n in out["carriers"].values()) else "hidden"
        return out
    finally:
        cam.close()
