"""Meta-World environments and the one way we render them (collection and evaluation).

Render settings (training and evaluation must render identically, so both use this
module): one fixed camera (``data.camera``, default ``corner2``) rendered off-screen with
MuJoCo's own ``mujoco.Renderer`` at the config's image size — not gymnasium's renderer,
which spent ~80 ms a frame here on 4096-pixel shadow maps. Shadows, reflections and
multisampling are off. RGB and depth come from the same physics state. MuJoCo's off-screen
images are bottom-up; frames are flipped to be stored upright. Depth is in metres.

GL: ``MUJOCO_GL`` selects the backend (``egl`` default here, ``osmesa`` as the software
fallback). Without a working one, :class:`RenderError` says so.
"""

from __future__ import annotations

import os
import re

import numpy as np

# Natural-language instruction per task (MT15 and a few more); others fall back to the
# task name in words.
INSTRUCTIONS = {
    "button-press-topdown-v3": "press the button from the top",
    "door-open-v3": "open the door",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "reach-v3": "reach the goal position",
    "window-open-v3": "slide the window open",
    "plate-slide-v3": "slide the plate into the goal",
    "basketball-v3": "put the ball into the basket",
    "bin-picking-v3": "pick the cube out of one bin and place it in the other",
    "box-close-v3": "put the lid on the box",
    "coffee-push-v3": "push the mug under the coffee machine",
    "hammer-v3": "hammer the nail into the wall",
    "assembly-v3": "put the ring onto the peg",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "push-v3": "push the puck to the goal",
    "button-press-v3": "press the button",
    "window-close-v3": "slide the window closed",
    "door-close-v3": "close the door",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
}


class RenderError(RuntimeError):
    pass


def _gl_help(e: Exception) -> str:
    gl = os.environ.get("MUJOCO_GL", "<unset>")
    return (
        f"no working MuJoCo GL backend (MUJOCO_GL={gl}): {e}. Set MUJOCO_GL=egl (GPU or Mesa "
        f"EGL: apt-get install libegl1 libgles2) or MUJOCO_GL=osmesa (software: apt-get install "
        f"libosmesa6)"
    )


def instruction_for(task: str) -> str:
    return INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))


def _metaworld():
    """Import metaworld (and with it mujoco, which picks its GL backend at import)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import metaworld
        import metaworld.env_dict
        import metaworld.policies
    except (RuntimeError, ImportError, AttributeError) as e:
        raise RenderError(_gl_help(e)) from None
    return metaworld


def valid_tasks() -> list[str]:
    return sorted(_metaworld().env_dict.ALL_V3_ENVIRONMENTS)


def check_tasks(tasks: list[str]) -> None:
    valid = set(valid_tasks())
    bad = [t for t in tasks if t not in valid]
    if bad:
        raise ValueError(f"unknown Meta-World task(s) {bad}; valid tasks: {', '.join(sorted(valid))}")


def expert_for(task: str):
    """The scripted expert shipped with metaworld: sawyer_<task>_v3_policy."""
    policies = _metaworld().policies
    words = task.removesuffix("-v3").split("-")
    name = "Sawyer" + "".join(w.capitalize() for w in words) + "V3Policy"
    cls = getattr(policies, name, None)
    if cls is None:
        raise ValueError(f"metaworld ships no scripted expert {name} for task {task}")
    return cls()


def make_env(task: str, task_seed: int):
    """(env, tasks): a Meta-World env for ``task`` and its 50 seeded task variations
    (object and goal positions) from MT1 with ``task_seed``."""
    mt = _metaworld().MT1(task, seed=task_seed)
    env = mt.train_classes[task]()
    return env, mt.train_tasks


_SCENES: dict = {}


def cached_scene(task: str, task_seed: int, camera: str, size: int):
    """(env, task variations, :class:`Camera`) for a task, task seed, camera and size, made
    once per process: collection and evaluation workers reuse them across attempts (a MuJoCo
    renderer is slow to build)."""
    key = (task, task_seed, camera, size)
    if key not in _SCENES:
        env, variations = make_env(task, task_seed)
        _SCENES[key] = (env, variations, Camera(env, camera, size))
    return _SCENES[key]


class Camera:
    """RGB + depth of one camera at one size, shadows/reflections/multisampling off."""

    def __init__(self, env, camera: str, size: int):
        import mujoco

        self.mujoco = mujoco
        model = env.unwrapped.model
        model.vis.quality.offsamples = 0
        model.vis.quality.shadowsize = 0
        try:
            self.renderer = mujoco.Renderer(model, size, size)
        except Exception as e:  # noqa: BLE001 - GL errors come as several types
            raise RenderError(_gl_help(e)) from None
        self.env = env
        self.camera = camera
        names = [model.camera(i).name for i in range(model.ncam)]
        if camera not in names:
            raise ValueError(f"camera {camera!r} not in the model; cameras: {names}")

    def _scene(self):
        r = self.renderer
        r.update_scene(self.env.unwrapped.data, camera=self.camera)
        flags = r.scene.flags
        flags[self.mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[self.mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def rgb(self) -> np.ndarray:
        self._scene()
        return np.ascontiguousarray(self.renderer.render()[::-1])  # (h, w, 3) uint8, upright

    def depth(self) -> np.ndarray:
        r = self.renderer
        r.enable_depth_rendering()
        try:
            self._scene()
            d = r.render()
        finally:
            r.disable_depth_rendering()
        return np.ascontiguousarray(d[::-1]).astype(np.float32)  # (h, w) metres, upright

    def close(self):
        self.renderer.close()


def snake(task: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", task.lower()).strip("_")
