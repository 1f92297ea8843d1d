import csv
import os
import signal
import subprocess
import time

import numpy as np
import pytest
import torch

from monolift_train import checkpoint as ckpt_io
from monolift_train.config import from_dict
from monolift_train.train import train

from conftest import PYTHON, REPO, tiny_dict, write_toml


def _metrics(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_short_training_lowers_the_loss(tiny):
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 60, "lr": 2e-3})
    train(cfg)
    rows = _metrics(tmp / "run")
    assert [int(r["step"]) for r in rows] == list(range(1, 61))
    for key in ("actor_student", "actor_teacher", "spatial", "temporal", "action"):
        assert all(np.isfinite(float(r[key])) for r in rows)
    first = np.mean([float(r["loss"]) for r in rows[:10]])
    last = np.mean([float(r["loss"]) for r in rows[-10:]])
    assert last < 0.7 * first, (first, last)


def test_distillation_waits_for_its_start_step(tiny):
    # metrics.csv rows are logged after step k (0-based) as "step" k + 1: with distill_start
    # = 4 and a ramp of 3, rows 1-4 carry no distillation, rows 5-7 a quarter to three
    # quarters of it, rows 8- all of it.
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 10}, loss={"distill_start": 4, "distill_ramp": 3})
    train(cfg)
    for r in _metrics(tmp / "run"):
        k = cfg.loss.distill_scale(int(r["step"]) - 1)
        p = {key: float(r[key]) for key in ("actor_student", "actor_teacher", "spatial", "temporal", "action")}
        want = (
            p["actor_student"]
            + p["actor_teacher"]
            + k
            * (
                cfg.loss.lambda_spatial * p["spatial"]
                + cfg.loss.lambda_temporal * p["temporal"]
                + cfg.loss.lambda_action * p["action"]
            )
        )
        assert float(r["loss"]) == pytest.approx(want, rel=1e-4, abs=1e-5), r["step"]
    assert [cfg.loss.distill_scale(s) for s in (3, 4, 7)] == [0.0, 0.25, 1.0]


def test_existing_checkpoint_is_not_overwritten_silently(tiny):
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 2})
    train(cfg)
    with pytest.raises(ckpt_io.CheckpointError, match="--resume"):
        train(cfg)


def _state(path):
    return ckpt_io.load(path)


def test_resume_of_an_edited_config(tiny):
    cfg, tmp = tiny
    a = cfg.replace(train={"steps": 2})
    train(a)
    b = a.replace(train={"lr": 5e-4})
    with pytest.raises(ckpt_io.CheckpointError, match="another config"):
        train(b, resume=True)
    # With restart_if_changed the old run is kept aside, whole, and b starts from step 0.
    last = train(b, resume=True, restart_if_changed=True)
    aside = tmp / f"run.{a.sha256()[:12]}"
    assert _state(aside / "last.pt")["config"] == a.to_dict()
    assert len(_metrics(aside)) == 2
    assert _state(last)["config"] == b.to_dict() and [int(r["step"]) for r in _metrics(tmp / "run")] == [1, 2]
    # Same config again: resumed (nothing to do), nothing moved.
    train(b, resume=True, restart_if_changed=True)
    assert sorted(p.name for p in tmp.iterdir() if p.name.startswith("run")) == ["run", aside.name]


def test_kill_and_resume_matches_an_uninterrupted_run(tiny):
    cfg, tmp = tiny
    base = tiny_dict(tmp, train={"steps": 40, "checkpoint_every": 10})
    # Uninterrupted reference.
    ref = from_dict({**base, "train": {**base["train"], "out_dir": str(tmp / "ref")}})
    train(ref)
    # Interrupted: a real process, killed with SIGKILL after its first checkpoint.
    cfg_path = write_toml(tmp / "cfg.toml", base)
    env = {**os.environ, "PYTHONPATH": str(REPO / "train_py")}
    cmd = [PYTHON, "-m", "monolift_train", "train", "--config", str(cfg_path)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = tmp / "run" / "last.pt"
    deadline = time.time() + 120
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = _state(last)["step"]
    assert killed_at < 40, "the run finished before it could be killed"
    # No half-written temporary file is ever taken for the checkpoint.
    assert not [p for p in (tmp / "run").iterdir() if p.name.endswith(".tmp") and p.name.startswith("last")]
    r = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = _state(tmp / "ref" / "last.pt"), _state(last)
    assert a["step"] == b["step"] == 40
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    # metrics.csv reads as one run: steps 1..40 once each.
    assert [int(r["step"]) for r in _metrics(tmp / "run")] == list(range(1, 41))


def test_stop_after_then_resume_equals_one_run(tiny):
    cfg, tmp = tiny
    ref = cfg.replace(train={"steps": 20, "out_dir": str(tmp / "ref")})
    train(ref)
    part = cfg.replace(train={"steps": 20})
    train(part, stop_after=7)
    assert _state(tmp / "run" / "last.pt")["step"] == 7
    train(part, resume=True)
    a, b = _state(tmp / "ref" / "last.pt"), _state(tmp / "run" / "last.pt")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert all(torch.equal(x, y) for x, y in zip(a["rng_torch"], b["rng_torch"]))


def _cli(args, **kw):
    env = {**os.environ, "PYTHONPATH": str(REPO / "train_py")}
    return subprocess.run([PYTHON, "-m", "monolift_train", *args], env=env, capture_output=True, text=True, **kw)


def test_corrupt_checkpoint_is_a_clear_error(tiny):
    cfg, tmp = tiny
    cfg_path = write_toml(tmp / "cfg.toml", tiny_dict(tmp, train={"steps": 2}))
    (tmp / "run").mkdir()
    (tmp / "run" / "last.pt").write_bytes(b"\x00garbage" * 100)
    r = _cli(["train", "--config", str(cfg_path), "--resume"])
    assert r.returncode == 2
    assert "last.pt: corrupt or not a MonoLift checkpoint" in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_bad_inputs(tmp_path):
    d = tiny_dict(tmp_path)
    d["train"]["bogus"] = 1
    r = _cli(["train", "--config", str(write_toml(tmp_path / "a.toml", d))])
    assert r.returncode == 2 and "unknown key 'train.bogus'" in r.stderr and "a.toml" in r.stderr
    r = _cli(["train", "--config", str(write_toml(tmp_path / "b.toml", tiny_dict(tmp_path)))])
    assert r.returncode == 2 and "tiny.hdf5: dataset not found" in r.stderr
    assert "Traceback" not in r.stderr


def test_dataset_of_the_wrong_shape(tiny):
    cfg, tmp = tiny
    cfg_path = write_toml(tmp / "c.toml", tiny_dict(tmp, model={"image_size": 32}))
    r = _cli(["train", "--config", str(cfg_path)])
    assert r.returncode == 2
    assert "frames are 16x16 but model.image_size is 32" in r.stderr


def test_torchrun_two_cpu_processes(tiny):
    cfg, tmp = tiny
    cfg_path = write_toml(tmp / "ddp.toml", tiny_dict(tmp, train={"steps": 6, "checkpoint_every": 3}))
    env = {**os.environ, "PYTHONPATH": str(REPO / "train_py"), "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [
            PYTHON,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            "29517",
            "-m",
            "monolift_train",
            "train",
            "--config",
            str(cfg_path),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "world=2" in r.stderr
    state = ckpt_io.load(tmp / "run" / "last.pt")
    assert state["step"] == 6
    rows = _metrics(tmp / "run")
    # samples/s counts both ranks' batches: 2 x batch_size per step.
    assert len(rows) == 6


def test_a_teacher_without_its_heatmaps_stops_and_names_the_stage(tmp_path):
    """Training never writes the data file: heatmaps are the heatmap stage's."""
    import h5py

    from monolift_train.dataset import DatasetError
    from monolift_train.heatmaps import write_heatmaps
    from monolift_train.provenance import sha256_file
    from monolift_train.synth import make_dataset

    cfg = from_dict(tiny_dict(tmp_path, train={"steps": 1}), "tiny")
    assert cfg.loss.has_teacher and cfg.data.depth_source == "sim"
    path = cfg.data.path
    make_dataset(path, cfg.model.image_size, 1, 5, 0, cfg.data.camera)
    before = sha256_file(path)
    with pytest.raises(DatasetError, match=r"no obs/corner2_heatmap; run the heatmap stage"):
        train(cfg)
    assert sha256_file(path) == before  # nothing written
    assert not (tmp_path / "run/last.pt").exists()
    write_heatmaps(path, cfg.data.camera)
    with h5py.File(path, "a") as f:  # heatmaps of another depth source than the config's
        f["data/demo_0/obs/corner2_heatmap"].attrs["source"] = "depth-anything-v2:/m"
    with pytest.raises(DatasetError, match=r"made from depth source 'depth-anything-v2:/m', not 'sim'; run the heat"):
        train(cfg)
    write_heatmaps(path, cfg.data.camera)  # the stage remakes them from the config's source
    assert train(cfg).exists()
