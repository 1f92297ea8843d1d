"""import-lerobot on datasets written by the lerobot package itself (v3.0 by 0.6.1, v2.1 by
0.3.3; scripts/setup-lerobot.sh makes their environment)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from monolift_train.dataset import DatasetError, read_dataset
from monolift_train.lerobot import LeRobotError, dequantize_depth, import_lerobot

from conftest import PYTHON, REPO

LEROBOT_PY = Path(os.environ.get("MONOLIFT_LEROBOT_PYTHON", REPO / ".venv-lerobot/bin/python"))
V21_PATH = REPO / ".lerobot-v21"
WRITER = Path(__file__).with_name("lerobot_writer.py")
# AV1 at LeRobot's default quality (crf 30) on 32x32 frames: mean |error| ~6 levels; a frame
# taken from the neighbouring row differs by ~24.
CODEC_MAE = 10.0
DEPTH_TOL_M = 0.002  # 12-bit log codes over 0.01-10 m: <= 0.8 mm at 1 m, plus lossless HEVC


def _write(version: str, out: Path) -> Path:
    if not LEROBOT_PY.exists():
        msg = f"{LEROBOT_PY} missing: run scripts/setup-lerobot.sh"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if version == "v2.1":
        env["PYTHONPATH"] = str(V21_PATH)
    r = subprocess.run([str(LEROBOT_PY), str(WRITER), version, str(out)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return out


@pytest.fixture(scope="module")
def v30(tmp_path_factory):
    return _write("v3.0", tmp_path_factory.mktemp("lerobot-v30"))


@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    return _write("v2.1", tmp_path_factory.mktemp("lerobot-v21"))


def _demos(path: Path):
    with h5py.File(path, "r") as f:
        data = f["data"]
        return dict(data.attrs), [
            {"attrs": dict(data[k].attrs), **{n: data[k][n][()] for n in _leaves(data[k])}}
            for k in sorted(data, key=lambda k: int(k.split("_")[1]))
        ]


def _leaves(g, prefix=""):
    out = []
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            out += _leaves(v, f"{prefix}{k}/")
        else:
            out.append(f"{prefix}{k}")
    return out


def _check_frames(got: np.ndarray, want: np.ndarray):
    got, want = got.astype(np.float64), want.astype(np.float64)
    assert got.shape == want.shape
    mae = np.abs(got - want).mean(axis=(1, 2, 3))
    assert mae.max() < CODEC_MAE, mae
    # each row has its own frame: its error is far below that of the next row's frame
    if len(got) > 1:
        shifted = np.abs(got[1:] - want[:-1]).mean(axis=(1, 2, 3))
        assert shifted.min() > 2 * mae.max(), (shifted.min(), mae.max())


def test_v30_round_trip_frames_actions_instructions_depth_and_provenance(v30, tmp_path):
    truth = np.load(v30 / "truth.npz")
    tasks = json.loads(str(truth["tasks"]))
    out = tmp_path / "imported.hdf5"
    r = import_lerobot(v30 / "dataset", out, "observation.images.front")
    assert (r.version, r.fps, r.episodes, r.action_dim, r.camera, r.depth_key) == (
        "v3.0",
        10.0,
        3,
        7,
        "front",
        "observation.images.front_depth",
    )
    attrs, demos = _demos(out)
    src = json.loads(attrs["source"])
    assert src == {
        "source": "lerobot",
        "dataset": "dataset",
        "codebase_version": "v3.0",
        "fps": 10.0,
        "camera_key": "observation.images.front",
        "action_key": "action",
        "state_key": "observation.state",
        "depth_key": "observation.images.front_depth",
        "stats": "recomputed",
    }
    for e, d in enumerate(demos):
        assert d["attrs"]["language_instruction"] == tasks[e] == d["attrs"]["task"]
        np.testing.assert_array_equal(d["actions"], truth[f"action_{e}"])  # exact
        np.testing.assert_array_equal(d["obs/proprio"], truth[f"state_{e}"])
        _check_frames(d["obs/front_rgb"], truth[f"front_{e}"])
        assert np.abs(d["obs/front_depth"] - truth[f"depth_{e}"]).max() < DEPTH_TOL_M
    acts = np.concatenate([truth[f"action_{e}"] for e in range(3)]).astype(np.float64)
    np.testing.assert_allclose(attrs["action_mean"], acts.mean(0), rtol=0, atol=1e-6)
    np.testing.assert_allclose(attrs["action_std"], acts.std(0), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(attrs["action_low"], acts.min(0).astype(np.float32))
    np.testing.assert_array_equal(attrs["action_high"], acts.max(0).astype(np.float32))
    # what training reads
    dm = read_dataset(out, "front")
    assert dm.source == src and dm.action_dim == 7 and dm.unique_instructions() == sorted(set(tasks))


def test_v30_second_camera_resized_subset_and_stats_from_file(v30, tmp_path):
    import cv2

    truth = np.load(v30 / "truth.npz")
    out = tmp_path / "wrist.hdf5"
    with pytest.raises(LeRobotError, match=r"24x40; MonoLift trains on square frames: give --size"):
        import_lerobot(v30 / "dataset", out, "observation.images.wrist")
    # the front camera's depth video is not the wrist's: no depth unless asked for
    r = import_lerobot(v30 / "dataset", out, "observation.images.wrist", episodes="0,2", size=16, stats_from_file=True)
    assert r.episodes == 2 and r.image_size == (16, 16) and r.depth_key is None and r.stats == "meta/stats.json"
    attrs, demos = _demos(out)
    for d, e in zip(demos, (0, 2)):
        want = np.stack([cv2.resize(f, (16, 16), interpolation=cv2.INTER_LINEAR) for f in truth[f"wrist_{e}"]])
        _check_frames(d["obs/wrist_rgb"], want)
        np.testing.assert_array_equal(d["actions"], truth[f"action_{e}"])
        assert "obs/wrist_depth" not in d
    stats = json.loads((v30 / "dataset/meta/stats.json").read_text())["action"]
    np.testing.assert_allclose(attrs["action_mean"], stats["mean"], rtol=1e-6)
    np.testing.assert_allclose(attrs["action_low"], stats["min"], rtol=1e-6)


def test_v21_round_trip(v21, tmp_path):
    truth = np.load(v21 / "truth.npz")
    tasks = json.loads(str(truth["tasks"]))
    out = tmp_path / "v21.hdf5"
    r = import_lerobot(v21 / "dataset", out, "observation.images.front")
    assert (r.version, r.episodes, r.action_dim, r.depth_key) == ("v2.1", 3, 7, None)
    _, demos = _demos(out)
    for e, d in enumerate(demos):
        assert d["attrs"]["language_instruction"] == tasks[e]
        np.testing.assert_array_equal(d["actions"], truth[f"action_{e}"])
        _check_frames(d["obs/front_rgb"], truth[f"front_{e}"])
    # an image feature (PNG in the rows): lossless
    import_lerobot(v21 / "dataset", out, "observation.images.side")
    _, demos = _demos(out)
    for e, d in enumerate(demos):
        np.testing.assert_array_equal(d["obs/side_rgb"], truth[f"side_{e}"])


def test_the_cli_writes_a_config_that_the_data_stage_accepts(v30, tmp_path):
    out, cfg = tmp_path / "cli.hdf5", tmp_path / "cli.toml"
    r = subprocess.run(
        [
            PYTHON,
            "-m",
            "monolift_train",
            "import-lerobot",
            str(v30 / "dataset"),
            "--camera",
            "observation.images.front",
            "--out",
            str(out),
            "--config-out",
            str(cfg),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    assert "3 episodes, 35 frames of observation.images.front at 32x32 with depth" in r.stdout
    text = cfg.read_text()
    assert (
        'origin = "file"' in text and "action_dim = 7" in text and "image_size = 32" in text and "rate_hz = 10" in text
    )
    from monolift_train import config

    c = config.load(cfg)
    assert (c.data.origin, c.data.camera, c.model.action_dim, c.control.rate_hz) == ("file", "front", 7, 10.0)
    r = subprocess.run(
        [PYTHON, "-m", "monolift_train", "data", "--config", str(cfg)], capture_output=True, text=True, cwd=REPO
    )
    assert r.returncode == 0, r.stderr
    assert "3 demos, 35 frames (data.origin = 'file': not collected)" in r.stdout
    assert "heatmaps written for 3 demos" in r.stdout  # from the dataset's depth video
    missing = tmp_path / "missing.toml"
    missing.write_text(text.replace(str(out), str(tmp_path / "nope.hdf5")))
    r = subprocess.run(
        [PYTHON, "-m", "monolift_train", "data", "--config", str(missing)], capture_output=True, text=True, cwd=REPO
    )
    assert r.returncode != 0 and "data.origin is 'file' but there is no such file" in r.stderr


def _fails(root, out, match, **kw):
    if out.exists():
        before = out.read_bytes()
    else:
        before = None
    with pytest.raises(LeRobotError, match=match):
        import_lerobot(root, out, kw.pop("camera", "observation.images.front"), **kw)
    # never half-written: the old file (or none) stays, no temporary file is left
    assert (out.read_bytes() if out.exists() else None) == before
    assert not out.with_name(out.name + ".tmp").exists()


def test_bad_input_is_refused_naming_the_file(v30, v21, tmp_path):
    import av

    out = tmp_path / "o.hdf5"
    _fails(tmp_path, out, r"not a LeRobot dataset \(no meta/info.json\)")
    _fails(
        v30 / "dataset",
        out,
        r"no camera 'observation.images.top'; the cameras are "
        r"\['observation.images.front', 'observation.images.wrist'\] \(depth: "
        r"\['observation.images.front_depth'\]\)",
        camera="observation.images.top",
    )
    _fails(v30 / "dataset", out, r"episode 3 out of range: the dataset has 3 episodes \(0-2\)", episodes="1,3")
    out.write_bytes(b"an older file")  # an error leaves an existing output as it was
    _fails(v30 / "dataset", out, "not a float vector", action_key="observation.images.front")

    bad = tmp_path / "version"
    shutil.copytree(v21 / "dataset", bad)
    info = json.loads((bad / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (bad / "meta/info.json").write_text(json.dumps(info))
    _fails(bad, out, r"info.json: codebase_version 'v1.6' is not one this importer reads \(v2.1, v3.0\)")

    def rewrite(dst: Path, frames: np.ndarray, rate: int):
        with av.open(str(dst), "w") as c:
            s = c.add_stream("mpeg4", rate=rate)
            s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
            for f in frames:
                for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)

    truth = np.load(v21 / "truth.npz")
    short = tmp_path / "short"
    shutil.copytree(v21 / "dataset", short)
    rewrite(short / "videos/chunk-000/observation.images.front/episode_000001.mp4", truth["front_1"][:5], 10)
    _fails(
        short,
        out,
        r"episode_000001.mp4: the video is shorter than its rows: row 5 wants 0.500 s, "
        r"the last frame is at 0.400 s",
    )
    slow = tmp_path / "slow"
    shutil.copytree(v21 / "dataset", slow)  # the video at 5 fps against rows at 10 fps
    rewrite(slow / "videos/chunk-000/observation.images.front/episode_000002.mp4", truth["front_2"][::2], 5)
    _fails(
        slow,
        out,
        r"episode_000002.mp4: mismatched timestamps: row 1 wants 0.100 s, the nearest frame "
        r"is at 0.(000|200) s",
    )
    assert out.read_bytes() == b"an older file"


def test_dequantisation_inverts_lerobots_log_and_linear_codes():
    p = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}
    # by hand: code c -> exp(log(3.51) + c/4095 * (log(13.5) - log(3.51))) - 3.5
    for c, want in ((0, 0.01), (4095, 10.0), (2048, np.exp(np.log(3.51) + 2048 / 4095 * np.log(13.5 / 3.51)) - 3.5)):
        assert dequantize_depth(np.array([c]), p)[0] == pytest.approx(want, rel=1e-6)
    lin = dict(p, use_log=False)
    assert dequantize_depth(np.array([4095 // 2]), lin)[0] == pytest.approx(0.01 + 2047 / 4095 * 9.99, rel=1e-6)


def test_a_file_that_is_not_a_dataset_names_itself(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"meta/info.json: not readable JSON"):
        import_lerobot(tmp_path, tmp_path / "o.hdf5", "observation.images.front")


TINY = [
    "model.stem_channels=8",
    "model.stage_channels=[8, 16]",
    "model.stage_blocks=[1, 1]",
    "model.norm_groups=4",
    "model.d_model=32",
    "model.decoder_layers=1",
    "model.decoder_heads=2",
    "model.ff_dim=64",
    "model.fusion_heads=2",
    "model.head_layers=2",
    "model.head_hidden=32",
    "train.steps=4",
    "train.batch_size=4",
    "train.warmup_steps=1",
    "train.checkpoint_every=2",
    "train.log_every=1",
    "train.device=cpu",
    "train.compile=false",
]


def _binary(name: str) -> Path:
    p = REPO / "target/release" / name
    if not p.exists():
        msg = f"{p} missing: cargo build --release first"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return p


def test_a_policy_trained_on_an_imported_dataset_builds_runs_and_names_its_data(v30, tmp_path):
    """import -> monolift-compile build (no collection; heatmaps from the depth video; TriKD)
    -> the manifest records the dataset -> monolift-run emits 7-D actions clamped to the
    data's bounds."""
    compile_, run = _binary("monolift-compile"), _binary("monolift-run")
    data, cfg = tmp_path / "imported.hdf5", tmp_path / "imported.toml"
    r = subprocess.run(
        [
            PYTHON,
            "-m",
            "monolift_train",
            "import-lerobot",
            str(v30 / "dataset"),
            "--camera",
            "observation.images.front",
            "--size",
            "16",
            "--out",
            str(data),
            "--config-out",
            str(cfg),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    text = cfg.read_text() + f'\n[train]\nout_dir = "{tmp_path / "run"}"\n'
    cfg.write_text(text)
    out = tmp_path / "build"
    cmd = [str(compile_), "build", "--config", str(cfg), "--out", str(out)]
    for s in TINY:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr[-4000:]
    assert "data.origin = 'file': not collected" in r.stdout + r.stderr
    m = json.loads((out / "artifact/manifest.json").read_text())
    assert m["dataset"] == {
        "source": "lerobot",
        "dataset": "dataset",
        "codebase_version": "v3.0",
        "fps": 10.0,
        "camera_key": "observation.images.front",
        "action_key": "action",
        "depth_key": "observation.images.front_depth",
    }
    assert m["action"]["dim"] == 7 and m["control_rate_hz"] == 10.0 and m["image"]["height"] == 16
    with h5py.File(data) as f:
        low, high = f["data"].attrs["action_low"], f["data"].attrs["action_high"]
        frames = f["data/demo_0/obs/front_rgb"][()]
    np.testing.assert_allclose(m["action"]["low"], low, rtol=0, atol=1e-7)
    np.testing.assert_allclose(m["action"]["high"], high, rtol=0, atol=1e-7)
    info = subprocess.run([str(run), "info", "--artifact", str(out / "artifact")], capture_output=True, text=True)
    assert (
        info.returncode == 0
        and "trained on: lerobot dataset dataset (v3.0, 10 fps), camera observation.images.front" in info.stdout
    )
    import cv2

    imgs = tmp_path / "frames"
    imgs.mkdir()
    for i, f in enumerate(frames[:5]):
        cv2.imwrite(str(imgs / f"{i:04d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    r = subprocess.run(
        [
            str(run),
            "run",
            "--artifact",
            str(out / "artifact"),
            "--source",
            f"images:{imgs}",
            "--instruction",
            "pick up the red cube",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    actions = [json.loads(line)["action"] for line in r.stdout.splitlines() if line.startswith("{")]
    assert len(actions) == 5 and all(len(a) == 7 for a in actions)
    a = np.asarray(actions)
    assert np.all(a >= low - 1e-6) and np.all(a <= high + 1e-6)
