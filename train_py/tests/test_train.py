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


def _frozen_setup(tiny, teacher_steps=4, **model):
    """An rgbd run finished into tmp/teacher, and a trikd config that distils from it."""
    cfg, tmp = tiny
    cfg = cfg.replace(model={"dropout": 0.0, **model}, train={"steps": 3, "precision": "fp32"})
    teacher_cfg = cfg.replace(loss={"variant": "rgbd"}, train={"steps": teacher_steps, "out_dir": str(tmp / "teacher")})
    path = train(teacher_cfg)
    return cfg.replace(loss={"teacher_checkpoint": str(path)}), teacher_cfg, path


def test_a_frozen_teacher_distils_into_a_student_drawn_as_rgb_only(tiny):
    """loss.teacher_checkpoint: the logged step-0 loss is the hand total of the student's Eq. 1
    term and λ-weighted L_SD, L_TD, L_AD towards the frozen teacher's outputs (eval mode), for a
    student initialised exactly as rgb-only initialises it for the seed; the teacher has no
    term of its own and never reaches the optimiser."""
    from monolift_train.losses import action_distillation, actor_loss, spatial_distillation, temporal_distillation
    from monolift_train.model import MonoLift
    from monolift_train.provenance import sha256_file
    from monolift_train.train import draw_batch, load_frozen_teacher, load_training_data

    cfg, _, tpath = _frozen_setup(tiny)
    tmp = tiny[1]
    before = sha256_file(tpath)
    assert cfg.loss.frozen_teacher and not cfg.loss.has_teacher and cfg.loss.needs_heatmaps
    train(cfg)
    rows = _metrics(tmp / "run")
    assert "actor_teacher" not in rows[0] and {"spatial", "temporal", "action"} <= set(rows[0])
    state = _state(tmp / "run" / "last.pt")
    assert state["teacher_sha256"] == before == sha256_file(tpath)

    # By hand: the rgb-only student of this seed at init, the teacher from its file, batch 0.
    rgb_only = cfg.replace(loss={"variant": "rgb-only", "teacher_checkpoint": ""})
    torch.manual_seed(cfg.train.seed)
    student = MonoLift(rgb_only)
    assert set(student.state_dict()) == set(state["model"])  # no fusion: the student's modules only
    demos, windows = load_training_data(cfg, 0, 1)
    teacher, sha = load_frozen_teacher(cfg, demos, torch.device("cpu"))
    assert sha == before and not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    n_student = sum(1 for _ in student.parameters())
    assert len(state["optimizer"]["param_groups"][0]["params"]) == n_student  # the teacher is not optimised
    rgb, heat, instr, target = (torch.from_numpy(x) for x in draw_batch(cfg, windows, 0, 0))
    with torch.no_grad():
        s = student.student(rgb, instr)
        t = teacher.teacher(rgb, heat, instr)
        lc, h = cfg.loss, cfg.model.history
        want = (
            actor_loss(s, target)
            + lc.lambda_spatial * spatial_distillation(s["spa"], t["spa"], h, lc.spatial_norm)
            + lc.lambda_temporal * temporal_distillation(s["tem"], t["tem"])
            + lc.lambda_action * action_distillation(t["mean"], t["std"], s["mean"], s["std"])
        )
    assert float(rows[0]["loss"]) == pytest.approx(float(want), rel=1e-4)
    # A student distilling from a random teacher instead would log another loss.
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(123)
        other = MonoLift(cfg.replace(loss={"variant": "rgbd", "teacher_checkpoint": ""})).eval()
        t2 = other.teacher(rgb, heat, instr)
        assert float(spatial_distillation(s["spa"], t2["spa"], h, lc.spatial_norm)) != pytest.approx(
            float(spatial_distillation(s["spa"], t["spa"], h, lc.spatial_norm)), rel=1e-3
        )
    # It deploys as a student: the export has no heatmap input and no teacher output.
    import onnx

    from monolift_train import names
    from monolift_train.export import export

    rep = export(cfg, tmp / "exp", checkpoint=tmp / "run" / "last.pt")
    g = onnx.load(rep["onnx"]).graph
    assert [i.name for i in g.input] == [names.RGB, names.INSTRUCTION]
    assert [o.name for o in g.output] == [*names.STUDENT_OUTPUTS, names.ENCODER_BOUNDARY]


def test_a_frozen_teacher_that_does_not_fit_is_refused(tiny):
    from monolift_train.config import ConfigError

    cfg, teacher_cfg, tpath = _frozen_setup(tiny)
    _, tmp = tiny
    with pytest.raises(ConfigError, match=r"teacher_checkpoint .* needs loss.variant = \"trikd\", got 'rgb-only'"):
        from_dict({**cfg.to_dict(), "loss": {**cfg.to_dict()["loss"], "variant": "rgb-only"}}, "t")
    with pytest.raises(ckpt_io.CheckpointError, match="no such file"):
        train(cfg.replace(loss={"teacher_checkpoint": str(tmp / "nope.pt")}))
    # An unfinished teacher; a trikd run as teacher; a teacher of another model.
    train(teacher_cfg.replace(train={"steps": 8, "out_dir": str(tmp / "half")}), stop_after=2)
    with pytest.raises(ckpt_io.CheckpointError, match="stopped at step 2 of 8"):
        train(cfg.replace(loss={"teacher_checkpoint": str(tmp / "half/last.pt")}))
    train(cfg.replace(loss={"teacher_checkpoint": ""}, train={"steps": 1, "out_dir": str(tmp / "joint")}))
    with pytest.raises(ckpt_io.CheckpointError, match="is an rgbd run .* this one is 'trikd'"):
        train(cfg.replace(loss={"teacher_checkpoint": str(tmp / "joint/last.pt")}))
    with pytest.raises(ckpt_io.CheckpointError, match=r"another model or data: model.ff_dim 64 \(teacher\) vs 48"):
        train(cfg.replace(model={"ff_dim": 48}))
    assert not (tmp / "run/last.pt").exists()
    # A run resumed after its teacher's file changed.
    train(cfg, stop_after=1)
    train(teacher_cfg.replace(train={"seed": 7}), fresh=True)  # another teacher in the same file
    with pytest.raises(ckpt_io.CheckpointError, match="frozen teacher of sha256 .* is now"):
        train(cfg, resume=True)


def test_token_spread_is_zero_for_an_encoder_that_ignores_its_images(tiny):
    from monolift_train.model import MonoLift
    from monolift_train.train import COLLAPSE_SPREAD, token_spread

    cfg, _ = tiny
    torch.manual_seed(0)
    model = MonoLift(cfg).eval()
    rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (4, 3, 16, 16, 3), dtype=np.uint8))
    with torch.no_grad():
        f = model.encoder(rgb).numpy()  # (12, N, D): 4 windows of 3 frames
    std = np.linalg.norm(f.std(0, ddof=1), axis=-1).mean()  # per token over the frames, then over tokens
    mean = np.linalg.norm(f.mean(0), axis=-1).mean()
    assert token_spread(model, rgb) == pytest.approx(std / mean, rel=1e-5)
    assert token_spread(model, rgb) > 100 * COLLAPSE_SPREAD  # a fresh encoder follows its images
    with torch.no_grad():  # the last 1x1 projection ignores what it is given: every frame the same tokens
        model.encoder.proj.weight.zero_()
        model.encoder.proj.bias.fill_(2.0)
    assert token_spread(model, rgb) == 0.0


def test_a_run_whose_encoder_collapses_says_so_once(tiny, monkeypatch, capsys):
    import monolift_train.train as T

    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 10, "checkpoint_every": 5})
    monkeypatch.setattr(T, "COLLAPSE_SPREAD", float("inf"))  # every spread counts as collapsed
    train(cfg)
    lines = [x for x in capsys.readouterr().err.splitlines() if "no longer depend on the image" in x]
    assert len(lines) == 1 and lines[0].startswith("warning: step 5: ")
    assert 'loss.spatial_norm = "frame"' in lines[0]  # TriKD with Eq. 2 on raw tokens: the hint
    frozen = cfg.replace(loss={"spatial_norm": "frame"})
    assert "spatial_norm" not in T.collapse_warning(frozen, 5, 0.0)
    monkeypatch.setattr(T, "COLLAPSE_SPREAD", 1e-3)
    train(cfg.replace(train={"out_dir": str(tmp / "run2")}))
    assert "no longer depend on the image" not in capsys.readouterr().err  # 10 steps: no collapse
