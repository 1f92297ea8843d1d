"""scripts/study_units.py: a study run as recorded units gives run_study's own table."""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import os
import sys
import time

import h5py
import numpy as np
import pytest

from monolift_train import study as S

from conftest import REPO


@pytest.fixture(autouse=True)
def _environment_restored():
    """study_units sets OMP_NUM_THREADS, MKL_NUM_THREADS, HDF5_USE_FILE_LOCKING and
    LD_PRELOAD in os.environ for its unit processes. The whole environment is put back
    after each test: an OMP_NUM_THREADS=1 left behind made a later test's subprocess train
    on other threads than its in-process reference (and differ in the last bits)."""
    saved = dict(os.environ)
    yield
    os.environ.clear()
    os.environ.update(saved)


def _units():
    spec = importlib.util.spec_from_file_location("study_units", REPO / "scripts/study_units.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


TASKS = ["box-close-v3", "assembly-v3"]
BASE_RATE = {"rgb-only": 0.3, "rgbd": 0.6, "trikd": 0.4, "joint": 0.35}


def _fake_build_and_evaluate(calls):
    """Stands in for build + closed loop: outcomes drawn from (variant, seed), as a real
    run's record."""

    def fake(config_path, d, all_sets, eval_cfg, episodes, compiler, runtime, workers):
        variant = (
            "rgb-only"
            if "loss.variant=rgb-only" in all_sets
            else "rgbd"
            if "loss.variant=rgbd" in all_sets
            else "joint"
            if "loss.spatial=false" in all_sets
            else "trikd"
        )
        seed = int([a for a in all_sets if a.startswith("train.seed=")][0].split("=")[1])
        calls.append((variant, seed, list(all_sets), eval_cfg.sha256(), episodes))
        rng = np.random.default_rng(1000 * seed + list(BASE_RATE).index(variant))
        out = (rng.random((len(TASKS), episodes)) < BASE_RATE[variant] + 0.05 * seed).astype(int).tolist()
        per = {t: float(np.mean(o)) for t, o in zip(TASKS, out)}
        seg = [{"commit": "c0ffee" * 6 + "abcd", "clean": True, "from_step": 0}]
        return {
            "sets": all_sets,
            "average": {"rate": float(np.mean(out))},
            "per_task": per,
            "successes": {t: [int(sum(o)), episodes] for t, o in zip(TASKS, out)},
            "outcomes": out,
            "provenance": seg,
            "commit": seg[0]["commit"],
            "clean": True,
            "checkpoint_sha256": f"ck-{variant}-{seed}",
            "artifact_sha256": f"art-{variant}-{seed}",
        }

    return fake


@pytest.fixture
def study_setup(tmp_path, monkeypatch):
    data = tmp_path / "d.hdf5"
    with h5py.File(data, "w") as f:
        f["x"] = np.arange(10)
    cfg = tmp_path / "hard.toml"
    cfg.write_text(
        f'name = "t"\n[data]\npath = "{data}"\ntasks = {json.dumps(TASKS)}\n'
        f'[train]\nsteps = 10\nout_dir = "{tmp_path / "runs"}"\n'
    )
    calls = []
    monkeypatch.setattr(S, "build_and_evaluate", _fake_build_and_evaluate(calls))
    return tmp_path, cfg, calls


def _args(cfg, tmp, *extra):
    return ["--config", str(cfg), "--seeds", "0,1,2", "--episodes", "5", "--records", str(tmp / "records"), *extra]


def test_units_give_run_studys_table_and_skip_what_is_recorded(study_setup):
    tmp, cfg, calls = study_setup
    u = _units()
    whole = S.run_study("hard", str(cfg), tmp / "whole", [0, 1, 2], 5, log=tmp / "log-whole.jsonl")
    whole_calls = sorted((v, s, tuple(a), e, n) for v, s, a, e, n in calls)
    calls.clear()

    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    # the same units, each with run_study's own arguments and evaluation config
    assert sorted((v, s, tuple(a), e, n) for v, s, a, e, n in calls) == whole_calls
    # seed-major: every variant of seed 0 before any of seed 1
    assert [(v, s) for v, s, *_ in calls][:5] == [
        ("rgb-only", 0),
        ("rgbd", 0),
        ("trikd", 0),
        ("joint", 0),
        ("rgb-only", 1),
    ]
    rec = json.loads((tmp / "records/trikd-seed1/record.json").read_text())
    assert rec["data"]["content_sha256"] == u.h5_content_sha256(tmp / "d.hdf5")
    assert "error" in rec["validate"]  # no checkpoint here: recorded, not fatal

    calls.clear()
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    assert calls == []  # everything recorded: nothing runs again

    log = tmp / "log.jsonl"
    assert u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "table"), "--log", str(log))]) == 0
    mine = json.loads((tmp / "table/study.json").read_text())
    for k in ("summary", "paired", "decision", "provenance", "seeds", "tasks", "config_sha256"):
        assert mine[k] == whole[k], k
    row = json.loads(log.read_text().splitlines()[-1])
    assert row["decision"] == whole["decision"] and len(row["runs"]) == 12


def test_a_record_of_another_protocol_or_a_missing_unit_is_refused(study_setup, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    p = tmp / "records/rgbd-seed2/record.json"
    r = json.loads(p.read_text())
    r["protocol"]["episodes_per_task"] = 6
    p.write_text(json.dumps(r))
    assert u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "l"))]) == 2
    assert "episodes_per_task: 6 -> 5" in capsys.readouterr().err
    p.unlink()
    assert u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "l"))]) == 2
    assert "1 units not recorded yet: ['rgbd-seed2']" in capsys.readouterr().err


def test_a_new_session_refuses_data_other_than_the_records(study_setup, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    soon = (dt.datetime.now() + dt.timedelta(minutes=71)).isoformat(timespec="minutes")
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"), "--deadline", soon)]) == 0
    n = len(calls)
    with h5py.File(tmp / "d.hdf5", "a") as f:  # heatmaps added by a teacher's data stage: the same data
        f["x_heatmap"] = np.zeros(3)
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"), "--deadline", soon)]) == 0
    with h5py.File(tmp / "d.hdf5", "a") as f:  # other demonstrations: refused before anything trains
        f["x"][0] = 5
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 2
    assert "its demonstrations (content sha256" in capsys.readouterr().err
    assert len(calls) == n


def test_a_missing_held_out_file_is_collected_before_the_lanes_and_checked(study_setup, monkeypatch, capsys):
    """A session cut off after the data file and before the held-out one: the next session's
    data stage runs first (not each lane's build at once), and the held-out data must be the
    records' as the training data must."""
    tmp, cfg, calls = study_setup
    heldout = tmp / "h.hdf5"
    cfg.write_text(cfg.read_text().replace("[train]", f'heldout_path = "{heldout}"\n[train]'))
    u = _units()
    real, stages = u.subprocess.run, []

    def run(argv, *a, **k):
        if argv[1:4] == ["-m", "monolift_train", "data"]:  # the frozen data stage: writes what is missing
            stages.append(argv)
            if not heldout.exists():
                with h5py.File(heldout, "w") as f:
                    f["x"] = np.arange(4)
            return u.subprocess.CompletedProcess(argv, 0)
        return real(argv, *a, **k)

    monkeypatch.setattr(u.subprocess, "run", run)
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    assert len(stages) == 1 and "loss.variant=rgb-only" in stages[0]  # no heatmaps: builds add them
    assert len(calls) == 12  # every unit, each recorded with the held-out data's hash
    for p in (tmp / "records").glob("*/record.json"):
        assert json.loads(p.read_text())["heldout"]["content_sha256"] == u.h5_content_sha256(heldout)
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    assert len(stages) == 1 and len(calls) == 12  # both files there: no stage; nothing left
    with h5py.File(heldout, "a") as f:  # other held-out demonstrations: refused before anything trains
        f["x"][0] = 7
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 2
    assert f"{heldout}: its held-out demonstrations (content sha256" in capsys.readouterr().err
    assert len(calls) == 12
    heldout.unlink()  # gone: collected again (seeded: the records' data), checked, nothing left to run
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    assert len(stages) == 2 and len(calls) == 12


def test_a_second_run_of_the_same_study_is_refused_while_one_runs(study_setup, capsys):
    """Two runs of one study's records would claim the same units into the same directories
    (a session script started twice, or a study's session chained into while another of its
    sessions runs): the second is refused at once, naming the holder."""
    import fcntl

    tmp, cfg, calls = study_setup
    u = _units()
    lock = tmp / ".records.run.lock"
    with open(lock, "a+") as held:  # a run in progress: its lock, its line
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("pid 4242 on host, since 2026-12-25T13:00:00\n")
        held.flush()
        assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 2
        err = capsys.readouterr().err
        assert "another study_units.py run of this study is running (pid 4242 on host" in err
        assert calls == [] and not (tmp / "work").exists()
        fcntl.flock(held, fcntl.LOCK_UN)
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0  # it ended: this one runs
    assert len(calls) == 12
    assert lock.read_text().startswith(f"pid {os.getpid()} on ")  # the holder's line, for the next refusal
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0  # the lock is let go at the end


def test_no_unit_starts_that_would_end_after_the_deadline(study_setup, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    soon = (dt.datetime.now() + dt.timedelta(minutes=71)).isoformat(timespec="minutes")
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"), "--deadline", soon)]) == 0
    # only rgb-only units are expected to fit in 71 minutes (70 before any is recorded); once
    # one is recorded its own (fake, ~0 s) duration is the estimate, so the others follow
    assert [v for v, *_ in calls][0] == "rgb-only"
    assert {v for v, *_ in calls} == {"rgb-only"}
    assert "none of the 9 left fits" in capsys.readouterr().out
    calls.clear()  # a given expectation overrides the recorded one
    assert (
        u.main(
            [
                "run",
                *_args(
                    cfg,
                    tmp,
                    "--out",
                    str(tmp / "work"),
                    "--deadline",
                    soon,
                    "--expect",
                    "rgbd=5",
                    "--expect",
                    "trikd=80",
                ),
            ]
        )
        == 0
    )
    assert {v for v, *_ in calls} == {"rgbd"} and "left fits" in capsys.readouterr().out
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"), "--expect", "rgbd")]) == 2


def test_h5_content_hash_ignores_file_metadata(tmp_path):
    u = _units()
    for name in ("a", "b"):
        with h5py.File(tmp_path / f"{name}.h5", "w", track_order=True) as f:
            f.create_dataset("obs/rgb", data=np.arange(24, dtype=np.uint8).reshape(2, 3, 4), track_times=True)
            f["actions"] = np.ones((2, 4), np.float32)
        time.sleep(1.1)
    assert (tmp_path / "a.h5").read_bytes() != (tmp_path / "b.h5").read_bytes()
    assert u.h5_content_sha256(tmp_path / "a.h5") == u.h5_content_sha256(tmp_path / "b.h5")
    with h5py.File(tmp_path / "b.h5", "a") as f:
        f["actions"][0, 0] = 2.0
    assert u.h5_content_sha256(tmp_path / "a.h5") != u.h5_content_sha256(tmp_path / "b.h5")


def _record_units(cfg, tmp, u):
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    return sorted((tmp / "records").glob("*/record.json"))


def test_a_record_names_its_machine_and_another_precision_is_refused(study_setup, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    paths = _record_units(cfg, tmp, u)
    here = u.machine_facts(u.config_mod.load(str(cfg)))
    r = json.loads(paths[0].read_text())
    assert r["machine"] == here and here["precision"] in ("fp32", "bf16") and here["cpu"]
    assert [x["seconds"] for x in r["sessions"]] == [r["seconds"]]
    # a unit that trained at the other precision: no unit trains here, and no table is made
    other = "bf16" if here["precision"] == "fp32" else "fp32"
    r["machine"]["precision"] = other
    paths[0].write_text(json.dumps(r))
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 2
    err = capsys.readouterr().err
    assert f"this host would train at {here['precision']}" in err and f"'{paths[0].parent.name}': '{other}'" in err
    assert u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "l"))]) == 2
    assert "the units trained at 2 precisions" in capsys.readouterr().err
    # a record made before records named their machine: refused until `machine` adds it
    del r["machine"]
    paths[0].write_text(json.dumps(r))
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 2
    assert "records without the machine they trained on" in capsys.readouterr().err
    unit = paths[0].parent.name
    assert u.main(["machine", *_args(cfg, tmp, "--unit", unit, "--evidence", "same boot")]) == 0
    noted = json.loads(paths[0].read_text())["machine"]
    assert noted["evidence"] == "same boot" and {k: noted[k] for k in here} == here
    assert u.main(["machine", *_args(cfg, tmp, "--unit", unit, "--evidence", "again")]) == 2
    assert "already names its machine" in capsys.readouterr().err
    n = len(calls)
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0 and len(calls) == n


def test_the_isa_limits_make_a_bf16_host_train_at_fp32_and_are_recorded(study_setup):
    """On a host with AVX-512-BF16 the frozen trainer would train bf16; with torch limited to
    its AVX2 kernels (oneDNN's ISA and ATen's dispatch, read when torch starts: a fresh
    process) it resolves fp32, as the units trained on AVX2 hosts did, and the record says why."""
    import subprocess

    tmp, cfg, _calls = study_setup
    code = (
        "import importlib.util, json, sys\n"
        f"spec = importlib.util.spec_from_file_location('u', {str(REPO / 'scripts/study_units.py')!r})\n"
        "u = importlib.util.module_from_spec(spec); spec.loader.exec_module(u)\n"
        f"print(json.dumps(u.machine_facts(u.config_mod.load({str(cfg)!r}))))\n"
    )
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    facts = json.loads(out.stdout.strip().splitlines()[-1])
    assert (facts["bf16"], facts["precision"], facts["isa"]) == (False, "fp32", "AVX2")
    assert facts["isa_limits"] == {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
    assert _units().machine_facts(_units().config_mod.load(str(cfg)))["isa_limits"] is None


def _isa_line(env: dict) -> str:
    """oneDNN's ISA line from a fresh process that runs one fp32 convolution."""
    import subprocess

    code = "import torch; torch.nn.Conv2d(32, 32, 3)(torch.randn(4, 32, 24, 24)).sum().backward()"
    out = subprocess.run(
        [sys.executable, "-c", code], env={**env, "ONEDNN_VERBOSE": "1"}, capture_output=True, text=True, check=True
    ).stdout
    return next(ln for ln in out.splitlines() if ",info,cpu,isa:" in ln)


def test_no_bf16_hides_bf16_from_the_trainer_and_its_children_and_leaves_the_kernels(study_setup, capsys):
    """MONOLIFT_NO_BF16=1: the frozen trainer resolves fp32 in this process and in every process
    a unit starts (the hook's directory first on PYTHONPATH), oneDNN keeps the ISA it picks
    unlimited, a process that never imports torch does not import it, and the record says why."""
    import subprocess

    tmp, cfg, _calls = study_setup
    plain = {k: v for k, v in os.environ.items() if k not in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")}
    code = (
        "import importlib.util, json, os, subprocess, sys\n"
        f"spec = importlib.util.spec_from_file_location('u', {str(REPO / 'scripts/study_units.py')!r})\n"
        "u = importlib.util.module_from_spec(spec); spec.loader.exec_module(u)\n"
        "assert u.no_bf16_environment()\n"
        f"facts = u.machine_facts(u.config_mod.load({str(cfg)!r}))\n"
        "child = subprocess.run([sys.executable, '-c', 'import sys; t = \"torch\" in sys.modules; import torch; "
        'from monolift_train import train as T; print(t, T.bf16_supported(torch.device("cpu")))\'], '
        "capture_output=True, text=True, check=True).stdout.split()\n"
        "print(json.dumps({'facts': facts, 'child': child, 'path': os.environ['PYTHONPATH']}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env={**plain, "MONOLIFT_NO_BF16": "1"}, capture_output=True, text=True, check=True
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    facts, here = got["facts"], _units().machine_facts(_units().config_mod.load(str(cfg)))
    assert (facts["bf16"], facts["precision"], facts["isa"]) == (False, "fp32", here["isa"])
    assert facts["isa_limits"] == {"MONOLIFT_NO_BF16": "1"}
    assert got["child"] == ["False", "False"]  # torch not imported at start-up; bf16 hidden once it is
    assert got["path"].split(os.pathsep)[0] == str(REPO / "scripts/no_bf16")
    shim = {**plain, "MONOLIFT_NO_BF16": "1", "PYTHONPATH": got["path"]}
    assert _isa_line(shim) == _isa_line(plain)  # the kernels torch picks are not limited
    # a value other than 0 or 1 is refused before anything runs
    os.environ["MONOLIFT_NO_BF16"] = "yes"
    assert _units().main(["status", *_args(cfg, tmp)]) == 2
    assert "MONOLIFT_NO_BF16='yes': give 1" in capsys.readouterr().err
    os.environ["MONOLIFT_NO_BF16"] = "0"
    assert _units().main(["status", *_args(cfg, tmp)]) == 0


def test_stop_due_at_the_deadline_or_after_the_last_checkpoint_before_it():
    u = _units()
    assert not u.stop_due(50, 100, [], False)
    assert u.stop_due(100, 100, [], False)  # the deadline, with or without a checkpoint
    assert not u.stop_due(60, 100, [40, 60], True)  # the next one (at ~80) lands before it
    assert u.stop_due(85, 100, [60, 85], True)  # the next one (at ~110) would not
    assert not u.stop_due(86, 100, [60, 85], False)  # between checkpoints: go on to the deadline
    assert not u.stop_due(90, 100, [90], True)  # one checkpoint: no interval known yet


def test_a_pause_does_not_count_toward_the_interval_between_checkpoints():
    u = _units()
    assert u.trained_seconds(5.0, 5.0) == 5.0
    assert u.trained_seconds(14.0, 5.0) == 14.0  # a slow poll under load still counts
    assert u.trained_seconds(2700.0, 5.0) == 5.0  # the driver was stopped: a pause
    # checkpoints 20 min of training apart, a 45-min pause between them, 50 min to the deadline:
    # on the wall clock the next one would land after it; on the training clock it lands before
    wall = [0.0, 20 * 60 + 45 * 60]
    trained = [0.0, 0.0]
    t, now = 0.0, 0.0
    for gap in [5.0] * 120 + [2705.0] + [5.0] * 119:
        now += gap
        t += u.trained_seconds(gap, 5.0)
    trained[1] = t
    assert now == wall[1] and abs(t - 20 * 60) < 1e-6
    end = now + 50 * 60
    assert u.stop_due(now, end, wall, True)  # what the wall clock said
    assert not u.stop_due(now, end, trained, True)


def test_carry_over_builds_what_build_and_evaluate_builds(monkeypatch, tmp_path):
    u = _units()
    seen = []

    class Ran(Exception):
        pass

    def fake_run(cmd, cwd=None, **kw):
        seen.append((cmd, cwd))
        raise Ran

    monkeypatch.setattr(S.subprocess, "run", fake_run)
    with pytest.raises(Ran):
        S.build_and_evaluate("m/hard.toml", tmp_path / "d", ["a.b=1", "c.d=x"], None, 5, "/bin/compile", None, None)
    assert seen == [(u.build_command("m/hard.toml", tmp_path / "d", ["a.b=1", "c.d=x"], "/bin/compile"), S.REPO)]


FAKE_COMPILER = """
import os, subprocess, sys
from pathlib import Path
a = sys.argv[1:]
assert a[0] == "build", a
cfg, out = a[a.index("--config") + 1], Path(a[a.index("--out") + 1])
sets = [x for i, x in enumerate(a) if i and a[i - 1] == "--set"]
(out / ".stamps").mkdir(parents=True, exist_ok=True)
(out / ".stamps/data").write_text("data")
cmd = [sys.executable, "-m", "monolift_train", "train", "--config", cfg, "--out-dir", str(out / "run"),
       "--resume", "--restart-if-changed"] + [y for x in sets for y in ("--set", x)]
with open(out / "train.log", "a") as log:
    r = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": "TRAIN_PY"}, stdout=log, stderr=log)
if r.returncode:
    sys.exit(r.returncode)
for s in ("train", "export", "package"):
    (out / ".stamps" / s).write_text(s)
"""


def _real_trainer_unit(u, tmp_path, steps):
    """A tiny config of ``steps`` (checkpoint every 20), its synthetic data, monolift-compile's
    stand-in whose build runs the real trainer, and a reference build of rgb-only seed 0 that
    was never stopped: (config, compiler, reference directory)."""
    import subprocess

    from monolift_train.config import from_dict
    from monolift_train.synth import make_dataset

    from conftest import tiny_dict, write_toml

    d = tiny_dict(tmp_path, train={"steps": steps, "checkpoint_every": 20, "threads": 1, "log_every": 10})
    cfg = write_toml(tmp_path / "hard.toml", d)
    c = from_dict(d, "t")
    make_dataset(c.data.path, c.model.image_size, c.data.synthetic_episodes, c.data.synthetic_steps, 0, c.data.camera)
    compiler = tmp_path / "compile.py"
    compiler.write_text(FAKE_COMPILER.replace("TRAIN_PY", str(REPO / "train_py")))
    wrapper = tmp_path / "compile"
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} {compiler} "$@"\n')
    wrapper.chmod(0o755)
    sets = [f"data.seed={c.data_seed}", "loss.variant=rgb-only", "train.seed=0"]
    ref = tmp_path / "ref"
    assert subprocess.run(u.build_command(cfg, ref, sets, str(wrapper)), cwd=S.REPO).returncode == 0
    return cfg, wrapper, ref


def test_a_carried_unit_resumes_on_a_fresh_checkout_to_the_weights_of_an_unstopped_one(tmp_path, monkeypatch, capsys):
    """Carry-over with the real trainer: stopped after a checkpoint, the working directory
    lost (a fresh checkout), restored from the carry and finished, the unit's checkpoint holds
    the weights, optimiser state and RNG of a run that was never stopped."""
    import shutil

    import torch

    from monolift_train import checkpoint as ckpt_io
    from monolift_train.provenance import sha256_file

    u = _units()
    cfg, wrapper, ref = _real_trainer_unit(u, tmp_path, 200)

    saves_at_stop = []

    def after_two(now, end, saves, fresh):
        if fresh and len(saves) >= 2:
            saves_at_stop.append(len(saves))
            return True
        return False

    stop_due = u.stop_due
    monkeypatch.setattr(u, "stop_due", after_two)
    carry, work = tmp_path / "carry", tmp_path / "work"
    soon = (dt.datetime.now() + dt.timedelta(minutes=30)).isoformat(timespec="minutes")
    common = [
        "--config",
        str(cfg),
        "--seeds",
        "0",
        "--episodes",
        "5",
        "--records",
        str(tmp_path / "records"),
        "--out",
        str(work),
        "--carry",
        str(carry),
        "--compiler",
        str(wrapper),
        "--poll",
        "0.02",
    ]
    assert u.main(["run", *common, "--deadline", soon, "--expect", "rgb-only=100"]) == 0
    meta = json.loads((carry / "rgb-only-seed0/carry.json").read_text())
    assert saves_at_stop and 0 < meta["step"] < 200 and meta["step"] % 20 == 0
    assert meta["last_pt_sha256"] == sha256_file(carry / "rgb-only-seed0/last.pt")
    assert not (tmp_path / "records").exists() or not list((tmp_path / "records").glob("*/record.json"))

    shutil.rmtree(work)  # a fresh checkout: only the committed carry is left
    monkeypatch.setattr(S, "build_and_evaluate", _building_fake(u))

    def later():  # the closed loop (EVAL_MINUTES) fits, a carry-over (CARRY_MIN_MINUTES) does not
        return (dt.datetime.now() + dt.timedelta(minutes=14)).isoformat(timespec="minutes")

    # expected to fit now, yet held to the deadline: its build, running late (stop_due says
    # so after two more checkpoints), is stopped and carried, and its closed loop not started
    capsys.readouterr()
    assert u.main(["run", *common, "--deadline", later(), "--expect", "rgb-only=1"]) == 0
    assert "== build: hard rgb-only seed 0" in capsys.readouterr().out
    second = json.loads((carry / "rgb-only-seed0/carry.json").read_text())
    assert meta["step"] < second["step"] < 200 and len(saves_at_stop) == 2
    assert [x["step"] for x in second["sessions"]] == [meta["step"], second["step"]]
    assert not (tmp_path / "records").exists() or not list((tmp_path / "records").glob("*/record.json"))
    monkeypatch.setattr(u, "stop_due", stop_due)  # on time: built to the end, then its closed loop
    assert u.main(["run", *common, "--deadline", later(), "--expect", "rgb-only=1"]) == 0
    rec = json.loads((tmp_path / "records/rgb-only-seed0/record.json").read_text())
    assert not (carry / "rgb-only-seed0").exists()  # recorded: nothing left in progress
    # one entry per session: this one's build and closed loop are one
    assert [x["step"] for x in rec["sessions"]] == [meta["step"], second["step"], 200]
    assert rec["seconds"] == sum(x["seconds"] for x in rec["sessions"])
    log = (work / "rgb-only-seed0/train.log").read_text()
    assert f"steps {second['step']}->200 " in log  # resumed, not redone
    a, b = ckpt_io.load(ref / "run/last.pt"), ckpt_io.load(work / "rgb-only-seed0/run/last.pt")
    assert a["step"] == b["step"] == 200
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert all(torch.equal(x, y) for x, y in zip(a["rng_torch"], b["rng_torch"]))
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"]) for k in sa)
    ma = (ref / "run/metrics.csv").read_text().splitlines()
    mb = (work / "rgb-only-seed0/run/metrics.csv").read_text().splitlines()
    assert [r.split(",")[:2] for r in ma] == [r.split(",")[:2] for r in mb]  # step, loss: one run


def _building_fake(u):
    from monolift_train.provenance import sha256_file

    def fake(config_path, d, all_sets, eval_cfg, episodes, compiler, runtime, workers):
        import subprocess

        assert subprocess.run(u.build_command(config_path, d, all_sets, compiler), cwd=S.REPO).returncode == 0
        seg = json.loads((d / "run/provenance.json").read_text())["segments"]
        out = [[1, 0, 1, 1, 0] for _ in TASKS]
        return {
            "sets": all_sets,
            "average": {"rate": 0.6},
            "per_task": {t: 0.6 for t in TASKS},
            "successes": {t: [3, 5] for t in TASKS},
            "outcomes": out,
            "provenance": seg,
            "commit": seg[0]["commit"],
            "clean": seg[0]["clean"],
            "checkpoint_sha256": sha256_file(d / "run/last.pt"),
            "artifact_sha256": "none",
        }

    return fake


def test_a_stopped_unit_is_carried_by_hand_as_carry_over_would(study_setup, capsys):
    from monolift_train import checkpoint as ckpt_io

    tmp, cfg, _ = study_setup
    u = _units()
    run = tmp / "out/rgbd-seed1/run"
    run.mkdir(parents=True)
    keys = ("model", "optimizer", "scheduler", "config", "rng_torch")
    ckpt_io.save_atomic({"format": ckpt_io.CHECKPOINT_FORMAT, "step": 6, **dict.fromkeys(keys, {})}, run / "last.pt")
    (run / "metrics.csv").write_text("step,loss\n5,1.0\n")
    common = ["--out", str(tmp / "out"), "--carry", str(tmp / "carry"), "--seconds", "123"]
    assert u.main(["carry", *_args(cfg, tmp), "--unit", "rgbd-seed1", *common]) == 0
    meta = json.loads((tmp / "carry/rgbd-seed1/carry.json").read_text())
    assert (meta["variant"], meta["seed"], meta["step"], meta["steps"]) == ("rgbd", 1, 6, 10)
    assert meta["last_pt_sha256"] == u.sha256_file(run / "last.pt")
    assert [s["seconds"] for s in meta["sessions"]] == [123] and "precision" in meta["sessions"][0]["machine"]
    assert (tmp / "carry/rgbd-seed1/metrics.csv").read_text() == "step,loss\n5,1.0\n"
    # what the next session's run restores: the same protocol
    ns = argparse.Namespace(study="hard", config=str(cfg), seeds="0,1,2", episodes=5, set=[])
    _, _, _, _, protocol = u.setup(ns)
    assert u.load_carry(tmp / "carry", protocol)[("rgbd", 1)]["step"] == 6
    capsys.readouterr()
    for unit, want in [
        ("teacher-seed1", "is not VARIANT-seedK"),
        ("rgbd-seed9", "seed 9 is not one of the study's seeds"),
        ("trikd-seed0", "no checkpoint, nothing to carry"),
    ]:
        assert u.main(["carry", *_args(cfg, tmp), "--unit", unit, *common]) == 2
        assert want in capsys.readouterr().err, unit
    (tmp / "records/rgbd-seed1").mkdir(parents=True)
    (tmp / "records/rgbd-seed1/record.json").write_text("{}")
    assert u.main(["carry", *_args(cfg, tmp), "--unit", "rgbd-seed1", *common]) == 2
    assert "is recorded: nothing to carry" in capsys.readouterr().err


def test_lanes_run_every_unit_once_side_by_side_and_give_the_same_table(study_setup, monkeypatch):
    import threading

    import torch

    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)  # this process keeps its threads
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "HDF5_USE_FILE_LOCKING"):
        monkeypatch.delenv(k, raising=False)  # lanes set them (the environment is put back after the test)
    fake = S.build_and_evaluate
    state = {"now": 0, "most": 0, "env": set()}
    guard = threading.Lock()

    def slow(*a, **kw):
        with guard:
            state["now"] += 1
            state["most"] = max(state["most"], state["now"])
            state["env"].add((os.environ.get("OMP_NUM_THREADS"), os.environ.get("HDF5_USE_FILE_LOCKING")))
        time.sleep(0.05)
        try:
            return fake(*a, **kw)
        finally:
            with guard:
                state["now"] -= 1

    monkeypatch.setattr(S, "build_and_evaluate", slow)
    prewritten = []
    monkeypatch.setattr(u, "prewrite_heatmaps", lambda base, todo: prewritten.append(len(todo)))
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "seq"), "--records", str(tmp / "r1"))]) == 0
    seq = sorted((v, s, tuple(a)) for v, s, a, *_ in calls)
    assert state["most"] == 1
    calls.clear()
    assert (
        u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "par"), "--records", str(tmp / "r2"), "--lanes", "2")]) == 0
    )
    assert sorted((v, s, tuple(a)) for v, s, a, *_ in calls) == seq  # each unit once, with its arguments
    assert state["most"] == 2  # two at a time
    assert prewritten == [12]  # before the lanes start, for every unit left (none in one lane)
    threads = str(max((os.cpu_count() or 1) // 2, 1))
    assert (threads, "FALSE") in state["env"]
    rec = json.loads((tmp / "r2/joint-seed2/record.json").read_text())
    assert rec["machine"]["threads"] == torch.get_num_threads()  # what this process reported
    tables = []
    for r in ("r1", "r2"):
        t = tmp / f"table-{r}"
        assert (
            u.main(["table", *_args(cfg, tmp, "--records", str(tmp / r), "--out", str(t), "--log", str(tmp / "l"))])
            == 0
        )
        tables.append(json.loads((t / "study.json").read_text()))
    for k in ("summary", "paired", "decision"):
        assert tables[0][k] == tables[1][k], k
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "par"), "--lanes", "0")]) == 2
    lib = tmp / "libfake-malloc.so"
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "par"), "--preload", str(lib))]) == 2  # missing
    lib.write_bytes(b"")
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    calls.clear()
    state["env"] = set()
    monkeypatch.setattr(S, "build_and_evaluate", lambda *a: state["env"].add(os.environ.get("LD_PRELOAD")) or fake(*a))
    args = _args(cfg, tmp, "--out", str(tmp / "pre"), "--records", str(tmp / "r3"), "--preload", str(lib))
    assert u.main(["run", *args]) == 0
    assert state["env"] == {str(lib)} and len(calls) == 12
    assert json.loads((tmp / "r3/rgbd-seed1/record.json").read_text())["machine"]["preload"] == str(lib)
    monkeypatch.delenv("LD_PRELOAD")  # (an empty file is no library: not for the rest of this process)
    # a record another lane is writing (its .tmp directory, half written) is not read
    (tmp / "r2/.rgbd-seed0.tmp").mkdir()
    (tmp / "r2/.rgbd-seed0.tmp/record.json").write_text('{"variant": "rgbd", "se')
    ns = argparse.Namespace(study="hard", config=str(cfg), seeds="0,1,2", episodes=5, set=[])
    assert len(u.load_records(tmp / "r2", u.setup(ns)[4])) == 12


def test_carry_over_takes_a_unit_in_progress_first_then_one_per_lane(study_setup, monkeypatch, capsys):
    from monolift_train import checkpoint as ckpt_io

    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(u, "lane_environment", lambda lanes: 1)
    monkeypatch.setattr(u, "prewrite_heatmaps", lambda base, todo: None)
    run = tmp / "out/joint-seed1/run"
    run.mkdir(parents=True)
    keys = ("model", "optimizer", "scheduler", "config", "rng_torch")
    ckpt_io.save_atomic({"format": ckpt_io.CHECKPOINT_FORMAT, "step": 6, **dict.fromkeys(keys, {})}, run / "last.pt")
    carried = []

    def fake_carry(v, vsets, s, *a, **kw):
        carried.append((v, s))
        return False  # stopped at the deadline

    monkeypatch.setattr(u, "carry_over", fake_carry)
    soon = (dt.datetime.now() + dt.timedelta(minutes=40)).isoformat(timespec="minutes")
    common = ["--out", str(tmp / "out"), "--carry", str(tmp / "carry"), "--deadline", soon]
    assert u.main(["run", *_args(cfg, tmp, *common)]) == 0
    assert carried == [("joint", 1)] and calls == []  # not rgb-only seed 0, the first of the order
    carried.clear()
    assert u.main(["run", *_args(cfg, tmp, *common, "--lanes", "2")]) == 0
    assert sorted(carried) == [("joint", 1), ("rgb-only", 0)]


def test_a_unit_that_fits_is_built_under_the_deadline_and_its_closed_loop_starts_only_if_it_fits(
    study_setup, monkeypatch, capsys
):
    import types

    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(u, "prewrite_heatmaps", lambda base, todo: None)

    class Clock(dt.datetime):  # the session's clock, moved on by each (fake) build
        shift = dt.timedelta(0)

        @classmethod
        def now(cls, tz=None):
            return dt.datetime.now(tz) + cls.shift

    monkeypatch.setattr(u, "dt", types.SimpleNamespace(datetime=Clock, timedelta=dt.timedelta))
    builds = []

    def fake_build(v, vsets, s, *a, fits=False, **kw):
        builds.append((v, s, fits))
        Clock.shift += dt.timedelta(minutes=took)
        return fits  # a unit that fits is built; a carry-over is stopped at the deadline

    monkeypatch.setattr(u, "carry_over", fake_build)
    soon = (dt.datetime.now() + dt.timedelta(minutes=71)).isoformat(timespec="minutes")
    common = ["--out", str(tmp / "out"), "--carry", str(tmp / "carry"), "--deadline", soon, "--expect", "rgb-only=30"]
    took = 25  # as expected: built, evaluated, and the next one fits as well
    assert u.main(["run", *_args(cfg, tmp, *common)]) == 0
    assert builds == [("rgb-only", 0, True), ("rgb-only", 1, True), ("rgbd", 0, False)]
    assert [(v, s) for v, s, *_ in calls] == [("rgb-only", 0), ("rgb-only", 1)]  # closed loops: after the builds
    builds.clear()
    calls.clear()
    Clock.shift = dt.timedelta(0)
    took = 65  # far slower than expected: 10 min of closed loop would end after the deadline
    assert u.main(["run", *_args(cfg, tmp, *common)]) == 0
    assert builds == [("rgb-only", 2, True)] and calls == []
    assert "its closed loop (~10 min) would end after the deadline" in capsys.readouterr().out


def test_heatmaps_are_written_once_before_the_lanes_and_a_second_pass_leaves_the_bytes(tmp_path):
    from monolift_train import config as config_mod
    from monolift_train.synth import make_dataset

    u = _units()
    data, held = tmp_path / "d.hdf5", tmp_path / "h.hdf5"
    make_dataset(data, 16, 1, 4, 0, "corner2")
    make_dataset(held, 16, 1, 4, 1, "corner2")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'name = "t"\n[data]\npath = "{data}"\nheldout_path = "{held}"\ncamera = "corner2"\n')
    base = config_mod.load(cfg)

    def heat(p):
        with h5py.File(p, "r") as f:
            return sorted(n for n in f["data"] if "corner2_heatmap" in f["data"][n]["obs"])

    sets = dict(S.STUDIES["hard"])
    u.prewrite_heatmaps(base, [sets["rgb-only"]])  # no teacher left: nothing written
    assert heat(data) == [] and heat(held) == []
    u.prewrite_heatmaps(base, [sets["rgb-only"], sets["trikd"]])
    for p in (data, held):  # every demo of both files
        with h5py.File(p, "r") as f:
            assert heat(p) == sorted(f["data"]) and len(f["data"]) == 2
    before = [u.sha256_file(p) for p in (data, held)]
    u.prewrite_heatmaps(base, [sets["rgbd"]])  # what each build's data stage then does: no write
    assert [u.sha256_file(p) for p in (data, held)] == before


def test_status_names_each_units_state_and_the_hours_left_and_no_outcome(study_setup, capsys):
    from monolift_train import checkpoint as ckpt_io

    tmp, cfg, calls = study_setup
    u = _units()
    soon = (dt.datetime.now() + dt.timedelta(minutes=71)).isoformat(timespec="minutes")
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"), "--deadline", soon)]) == 0  # rgb-only only
    keys = ("model", "optimizer", "scheduler", "config", "rng_torch")
    for unit, step in (("rgbd-seed1", 5), ("trikd-seed2", 2)):
        run = tmp / "work" / unit / "run"
        run.mkdir(parents=True)
        ckpt_io.save_atomic(
            {"format": ckpt_io.CHECKPOINT_FORMAT, "step": step, **dict.fromkeys(keys, {})}, run / "last.pt"
        )
    hand = ["--unit", "rgbd-seed1", "--carry", str(tmp / "carry"), "--seconds", "60", "--out", str(tmp / "work")]
    assert u.main(["carry", *_args(cfg, tmp), *hand]) == 0
    (tmp / "work/rgbd-seed1/run/last.pt").unlink()  # a fresh checkout: only the carry has it
    capsys.readouterr()
    st = ["status", *_args(cfg, tmp), "--carry", str(tmp / "carry"), "--out", str(tmp / "work")]
    assert u.main([*st, "--expect", "rgbd=100", "--expect", "trikd=50", "--expect", "joint=50"]) == 0
    out = capsys.readouterr().out
    rows = {tuple(c.strip() for c in ln.split("|")[1:3]): ln for ln in out.splitlines() if ln.startswith("| ")}
    assert "recorded" in rows["rgb-only", "0"] and rows["rgb-only", "0"].endswith("| 0 |")
    assert "carried at step 5/10" in rows["rgbd", "1"] and rows["rgbd", "1"].endswith("| 55 |")  # 10 + 90 x 0.5
    assert "in progress here at step 2/10" in rows["trikd", "2"] and rows["trikd", "2"].endswith(
        "| 42 |"
    )  # 10 + 40 x 0.8
    assert rows["joint", "0"].endswith("| to do | 50 |")
    # 3 rgb-only recorded; rgbd 55 + 2 x 100; trikd 42 + 2 x 50; joint 3 x 50
    assert "≈ 9.1 unit-hours left" in out
    rec = json.loads((tmp / "records/rgb-only-seed0/record.json").read_text())
    assert "average" in rec and "rate" not in out and "success" not in out  # no outcome is shown


def test_study_paused_stops_every_group_under_the_session_and_resumes_them(tmp_path):
    """scripts/study-paused.sh: the session's own process group and a carry-over build's (a
    new session, as carry_over starts it) are stopped while the command runs, and continue
    after it, also when it fails."""
    import subprocess

    fake = tmp_path / "fake-study-session.sh"
    fake.write_text("sleep 6071 &\nsetsid sleep 6072 &\nwait\n")
    top = subprocess.Popen(["bash", str(fake)], start_new_session=True)
    sleeps = []
    try:
        time.sleep(0.5)
        kids = subprocess.run(["pgrep", "-P", str(top.pid)], capture_output=True, text=True).stdout.split()
        for _ in range(20):  # setsid forks once more: find the sleeps by their arguments
            sleeps = subprocess.run(["pgrep", "-f", "^sleep 607[12]$"], capture_output=True, text=True).stdout.split()
            if len(sleeps) == 2:
                break
            time.sleep(0.1)
        assert len(sleeps) == 2 and kids
        groups = {os.getpgid(int(p)) for p in sleeps}
        assert len(groups) == 2  # two process groups
        probe = "ps -o stat= -p " + ",".join(sleeps)
        env = {**os.environ, "STUDY_PAUSED_MATCH": str(fake), "STUDY_PAUSED_LOG": str(tmp_path / "pause.log")}
        script = str(REPO / "scripts/study-paused.sh")
        r = subprocess.run(["bash", script, "test", "--", "sh", "-c", probe], capture_output=True, text=True, env=env)
        assert r.returncode == 0 and [x[0] for x in r.stdout.split()] == ["T", "T"], r
        after = subprocess.run(["sh", "-c", probe], capture_output=True, text=True).stdout.split()
        # continued: sleeping again, or still runnable on a busy host (R), not stopped (T)
        assert len(after) == 2 and all(x[0] in "SR" for x in after), after
        r = subprocess.run(["bash", script, "test", "--", "false"], capture_output=True, text=True, env=env)
        assert r.returncode == 1
        after = subprocess.run(["sh", "-c", probe], capture_output=True, text=True).stdout.split()
        assert len(after) == 2 and all(x[0] in "SR" for x in after), after
        assert subprocess.run(["bash", script, "no-command"], capture_output=True).returncode == 2
        log = (tmp_path / "pause.log").read_text().splitlines()
        assert len(log) == 4 and log[0].startswith("paused ") and "for test (groups " in log[0]
        # overlapping pauses: one that ends while an earlier one still runs leaves the study
        # stopped; it continues when the last one ends
        gate = tmp_path / "gate"
        first = subprocess.Popen(
            ["bash", script, "first", "--", "sh", "-c", f"while [ ! -e {gate} ]; do sleep 0.1; done"], env=env
        )
        for _ in range(50):
            if [x[0] for x in subprocess.run(["sh", "-c", probe], capture_output=True, text=True).stdout.split()] == [
                "T",
                "T",
            ]:
                break
            time.sleep(0.1)
        r = subprocess.run(["bash", script, "second", "--", "true"], capture_output=True, text=True, env=env)
        assert r.returncode == 0
        still = subprocess.run(["sh", "-c", probe], capture_output=True, text=True).stdout.split()
        assert [x[0] for x in still] == ["T", "T"], still
        assert f"still paused for pid {first.pid} (first)" in (tmp_path / "pause.log").read_text()
        gate.touch()
        assert first.wait(timeout=30) == 0
        after = subprocess.run(["sh", "-c", probe], capture_output=True, text=True).stdout.split()
        assert len(after) == 2 and all(x[0] in "SR" for x in after), after
        assert not list((tmp_path / "study-pauses.d").iterdir())
    finally:
        for p in sleeps:
            subprocess.run(["kill", p])
        top.kill()


def _teacher_writing_fake(calls, state):
    """The fake build and closed loop, plus what a real build leaves that a later unit reads:
    ``run/last.pt`` (its sha256 in the record). A unit that distils from its seed's rgbd run
    must find its checkpoint where run_study reads it and, under study_units (``state``'s
    records directory set), that run recorded."""
    import hashlib

    inner = _fake_build_and_evaluate(calls)
    seen = []

    def fake(config_path, d, all_sets, eval_cfg, episodes, compiler, runtime, workers):
        rec = inner(config_path, d, all_sets, eval_cfg, episodes, compiler, runtime, workers)
        seed = int([a for a in all_sets if a.startswith("train.seed=")][0].split("=")[1])
        teacher = [a.split("=", 1)[1] for a in all_sets if a.startswith("loss.teacher_checkpoint=")]
        if teacher:
            if state.get("records"):
                assert (state["records"] / f"rgbd-seed{seed}/record.json").exists()  # recorded before
            seen.append((seed, teacher[0], (d.parent / f"rgbd-seed{seed}/run/last.pt").read_bytes()))
        ck = d / "run/last.pt"
        ck.parent.mkdir(parents=True, exist_ok=True)
        ck.write_bytes(f"weights of {d.name}".encode())
        rec["checkpoint_sha256"] = hashlib.sha256(ck.read_bytes()).hexdigest()
        return rec

    return fake, seen


def test_a_frozen_teacher_unit_distils_from_its_seeds_recorded_rgbd_run_also_on_a_fresh_checkout(
    study_setup, monkeypatch, capsys
):
    import shutil

    tmp, cfg, calls = study_setup
    u = _units()
    records = tmp / "records"
    state = {}
    fake, seen = _teacher_writing_fake(calls, state)
    monkeypatch.setattr(S, "build_and_evaluate", fake)
    whole = S.run_study("frozen-teacher", str(cfg), tmp / "whole", [0, 1], 5, log=tmp / "log-whole.jsonl")
    whole_calls = sorted((v, s, tuple(a)) for v, s, a, *_ in calls)
    assert len(seen) == 2
    calls.clear()
    seen.clear()
    state["records"] = records
    ft = ["--study", "frozen-teacher", "--seeds", "0,1"]
    out = tmp / "whole"  # the same working directory: run_study's arguments name its teacher paths
    shutil.rmtree(out)
    assert u.main(["run", *_args(cfg, tmp, "--out", str(out)), *ft]) == 0
    assert sorted((v, s, tuple(a)) for v, s, a, *_ in calls) == whole_calls
    assert [(s, t) for s, t, _ in seen] == [(s, str((out / f"rgbd-seed{s}/run/last.pt").resolve())) for s in (0, 1)]
    # the rgbd records hold their checkpoints (the teacher for a later session); no other does
    assert (records / "rgbd-seed1/run__last.pt").read_bytes() == b"weights of rgbd-seed1"
    assert not (records / "rgb-only-seed1/run__last.pt").exists()
    assert u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "l")), *ft]) == 0
    assert json.loads((tmp / "t/study.json").read_text())["summary"] == whole["summary"]

    # a fresh checkout: the rgbd unit recorded, its working directory gone; the distilling
    # unit restores the teacher from the record (sha256 checked) and distils from it
    shutil.rmtree(records / "trikd-frozen-seed1")
    shutil.rmtree(out)
    calls.clear()
    seen.clear()
    assert u.main(["run", *_args(cfg, tmp, "--out", str(out)), *ft]) == 0
    assert [(v, s) for v, s, *_ in calls] == [("trikd", 1)]
    assert seen[0][2] == b"weights of rgbd-seed1"
    assert "rgbd seed 1's checkpoint restored" in capsys.readouterr().out
    # a copy that is not the recorded checkpoint is refused, naming it
    shutil.rmtree(records / "trikd-frozen-seed1")
    shutil.rmtree(out)
    (records / "rgbd-seed1/run__last.pt").write_bytes(b"other weights")
    assert u.main(["run", *_args(cfg, tmp, "--out", str(out)), *ft]) == 2
    assert "its sha256 is not the checkpoint_sha256 of rgbd seed 1's record" in capsys.readouterr().err
    # without its seed's rgbd unit recorded, a distilling unit waits (here: nothing else is left)
    shutil.rmtree(records / "rgbd-seed1")
    calls.clear()
    soon = (dt.datetime.now() + dt.timedelta(minutes=20)).isoformat(timespec="minutes")
    wait = ["--deadline", soon, "--expect", "rgbd=85", "--expect", "trikd-frozen=1"]
    assert u.main(["run", *_args(cfg, tmp, "--out", str(out), *wait), *ft]) == 0
    assert [v for v, *_ in calls] == []  # rgbd does not fit in 20 min, and trikd-frozen, which would, waits


def test_lanes_start_a_distilling_unit_only_after_its_seeds_rgbd_unit_is_recorded(study_setup, monkeypatch):
    import torch

    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)
    fake, seen = _teacher_writing_fake(calls, {"records": tmp / "records"})

    def slow_rgbd(*a, **kw):  # the rgbd unit is the slowest: the other lane reaches its seed's trikd-frozen first
        if "loss.variant=rgbd" in a[2]:
            time.sleep(0.3)
        return fake(*a, **kw)

    monkeypatch.setattr(S, "build_and_evaluate", slow_rgbd)
    monkeypatch.setattr(u, "prewrite_heatmaps", lambda base, todo: None)
    ft = ["--study", "frozen-teacher", "--seeds", "0,1", "--lanes", "2"]
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work")), *ft]) == 0
    assert sorted((v, s) for v, s, *_ in calls) == sorted((v, s) for v in ("rgb-only", "rgbd", "trikd") for s in (0, 1))
    assert sorted(s for s, *_ in seen) == [0, 1]  # each after its rgbd record (asserted in the fake)


def test_variants_take_a_subset_of_the_units_under_the_whole_tables_protocol(study_setup, monkeypatch, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    fake, seen = _teacher_writing_fake(calls, {"records": tmp / "records"})
    monkeypatch.setattr(S, "build_and_evaluate", fake)
    ft = ["--study", "frozen-teacher", "--seeds", "0,1"]
    run = ["run", *_args(cfg, tmp, "--out", str(tmp / "work")), *ft]

    def table(*extra):
        return u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "l")), *ft, *extra])

    # refused before any unit runs: an unknown variant; a distilling one without its teachers
    assert u.main([*run, "--variants", "rgbd,nope"]) == 2
    assert "unknown ['nope']; frozen-teacher has ['rgb-only', 'rgbd', 'trikd-frozen']" in capsys.readouterr().err
    assert u.main([*run, "--variants", "trikd-frozen"]) == 2
    err = capsys.readouterr().err
    assert "['trikd-frozen'] distil from their seed's rgbd unit" in err and "seed(s) [0, 1]" in err
    assert calls == []

    # the subset runs its units only, seed-major
    assert u.main([*run, "--variants", "rgbd,rgb-only"]) == 0
    assert [(v, s) for v, s, *_ in calls] == [("rgb-only", 0), ("rgbd", 0), ("rgb-only", 1), ("rgbd", 1)]
    # its table: those units, the pair between them, and what it left out, named
    assert table("--variants", "rgb-only,rgbd") == 0
    res = json.loads((tmp / "t/study.json").read_text())
    assert res["variants"] == ["rgb-only", "rgbd"] and res["variants_left_out"] == ["trikd-frozen"]
    assert list(res["paired"]) == ["rgbd - rgb-only"] and len(res["runs"]) == 4
    assert "left out (--variants): trikd-frozen." in (tmp / "t/study.md").read_text()
    assert json.loads((tmp / "l").read_text().splitlines()[-1])["variants_left_out"] == ["trikd-frozen"]
    # the whole table's is refused: two of its units are not recorded
    capsys.readouterr()
    assert table() == 2
    assert "2 units not recorded yet: ['trikd-frozen-seed0', 'trikd-frozen-seed1']" in capsys.readouterr().err

    # the records carry the whole table's protocol: its run takes only what is left, and the
    # distilling variant alone is accepted now that its teachers are recorded
    calls.clear()
    assert u.main([*run, "--variants", "trikd-frozen"]) == 0
    assert [(v, s) for v, s, *_ in calls] == [("trikd", 0), ("trikd", 1)]
    assert [s for s, *_ in seen] == [0, 1]
    calls.clear()
    assert u.main(run) == 0 and calls == []
    assert table() == 0
    res = json.loads((tmp / "t/study.json").read_text())
    assert res["variants_left_out"] == [] and len(res["runs"]) == 6


# success rates by (variant, seed) for the look's tests, the same on both tasks: 5 episodes each
LOOK_RATES = {
    "rgb-only": {0: 0.4, 1: 0.4, 2: 0.4},
    "rgbd": {0: 0.8, 1: 0.2, 2: 0.0},  # paired: +40, -20 points (seed 2: -40, outside the look)
    "trikd": {0: 0.2, 1: 0.6, 2: 1.0},  # paired: -20, +20: mean 0, which stops the arm
}


def _exact_rates_fake(calls, rate):
    """The teacher-writing fake with outcomes of exactly ``rate[variant][seed]``."""
    fake, _seen = _teacher_writing_fake(calls, {})

    def exact(config_path, d, all_sets, eval_cfg, episodes, compiler, runtime, workers):
        rec = fake(config_path, d, all_sets, eval_cfg, episodes, compiler, runtime, workers)
        v, s = calls[-1][0], calls[-1][1]
        k = round(rate[v][s] * episodes)
        out = [[1] * k + [0] * (episodes - k) for _ in TASKS]
        rec.update(
            outcomes=out,
            average={"rate": k / episodes},
            per_task={t: k / episodes for t in TASKS},
            successes={t: [k, episodes] for t in TASKS},
        )
        return rec

    return exact


def test_the_look_reads_only_its_seeds_once_they_are_recorded_and_applies_the_plans_rule(
    study_setup, monkeypatch, capsys
):
    tmp, cfg, calls = study_setup
    u = _units()
    exact = _exact_rates_fake(calls, LOOK_RATES)
    monkeypatch.setattr(S, "build_and_evaluate", exact)
    ft = ["--study", "frozen-teacher"]
    run = ["run", *_args(cfg, tmp, "--out", str(tmp / "work")), *ft]

    def look(seeds="0,1", study=ft):
        return u.main(["look", *_args(cfg, tmp, "--out", str(tmp / "look")), *study, "--look-seeds", seeds])

    assert look(study=[]) == 2
    assert "no look is planned for study 'hard'" in capsys.readouterr().err
    for bad in ("0,1,2", "0,7", "0,0"):
        assert look(bad) == 2
        assert "not a proper subset of the protocol's seeds [0, 1, 2]" in capsys.readouterr().err
    # it reads no outcome while a unit of its seeds is missing
    assert u.main([*run, "--variants", "rgb-only,rgbd"]) == 0
    assert look() == 2
    assert "waits for 2 unit(s): ['trikd-frozen-seed0', 'trikd-frozen-seed1']" in capsys.readouterr().err
    assert not (tmp / "look").exists()
    assert u.main(run) == 0
    capsys.readouterr()

    assert look() == 0
    res = json.loads((tmp / "look/look.json").read_text())
    assert res["look_seeds"] == [0, 1] and res["seeds"] == [0, 1, 2]
    p = res["paired"]
    assert p["rgbd - rgb-only"]["per_seed"] == pytest.approx([0.4, -0.2])
    assert p["rgbd - rgb-only"]["mean"] == pytest.approx(0.1)
    assert p["trikd-frozen - rgb-only"]["per_seed"] == pytest.approx([-0.2, 0.2])
    assert p["trikd-frozen - rgb-only"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert res["arms"]["arm 1"]["stops"] is False and res["arms"]["arm 3"]["stops"] is True
    assert res["variants_next"] == ["rgb-only", "rgbd"]
    md = (tmp / "look/look.md").read_text()
    assert "| arm 1 | rgbd - rgb-only | +40.0, -20.0 | +10.0 |" in md and md.count("runs on |") == 1
    assert "| arm 3 | trikd-frozen - rgb-only | -20.0, +20.0 | +0.0 |" in md and "stops |" in md
    assert "Next: arm 3 stops" in capsys.readouterr().out
    # one look: the same seeds again give the same file; other seeds are refused
    before = (tmp / "look/look.json").read_text()
    assert look() == 0 and json.loads((tmp / "look/look.json").read_text())["arms"] == json.loads(before)["arms"]
    capsys.readouterr()
    assert look("0,2") == 2
    assert "the one look was taken at seeds [0, 1]" in capsys.readouterr().err


def test_the_looks_rule_in_each_case():
    u = _units()

    def dec(arm1, arm3):
        return u.look_decision(
            "frozen-teacher", {"rgbd - rgb-only": {"mean": arm1}, "trikd-frozen - rgb-only": {"mean": arm3}}
        )

    every = ["rgb-only", "rgbd", "trikd-frozen"]
    d = dec(0.05, 0.01)
    assert [a["stops"] for a in d["arms"].values()] == [False, False] and d["variants_next"] == every
    d = dec(-0.01, 0.10)
    assert [a["stops"] for a in d["arms"].values()] == [True, False] and d["variants_next"] == every
    assert "rgbd units as arm 3's teachers" in d["next"]
    d = dec(0.10, -0.30)
    assert [a["stops"] for a in d["arms"].values()] == [False, True] and d["variants_next"] == ["rgb-only", "rgbd"]
    d = dec(0.0, 0.0)
    assert [a["stops"] for a in d["arms"].values()] == [True, True] and d["variants_next"] == []
    d = dec(1e-17, -1e-17)  # an exact 0 in success counts, seen through float sums
    assert [a["stops"] for a in d["arms"].values()] == [True, True]
    assert "arm 2 starts" in d["next"]
    with pytest.raises(u.UnitError, match="the look needs 'trikd-frozen - rgb-only'"):
        u.look_decision("frozen-teacher", {"rgbd - rgb-only": {"mean": 0.1}})


def test_snapshots_keep_a_build_in_the_carry_and_a_session_cut_off_after_one_resumes_to_the_same_weights(
    tmp_path, monkeypatch, capsys
):
    """--snapshot-every: while a build trains, its run directory goes to the carry after fresh
    checkpoints, one session entry per process (a later save replaces it). A session cut off
    after a snapshot (nothing after it committed): the next one resumes from it and the unit
    ends with the weights of a run that was never stopped."""
    import shutil

    import torch

    from monolift_train import checkpoint as ckpt_io

    u = _units()
    cfg, wrapper, ref = _real_trainer_unit(u, tmp_path, 100)

    snaps, save_carry = [], u.save_carry

    def spy(carry, v, s, d, *a, snapshot=False, **k):
        m = save_carry(carry, v, s, d, *a, snapshot=snapshot, **k)
        if snapshot and m:  # what a mid-session commit would have kept
            keep = tmp_path / f"snap{len(snaps)}"
            shutil.copytree(carry / f"{v}-seed{s}", keep)
            snaps.append((m["step"], keep))
        return m

    monkeypatch.setattr(u, "save_carry", spy)
    monkeypatch.setattr(u, "stop_due", lambda now, end, saves, fresh: fresh and len(saves) >= 4)
    carry, work = tmp_path / "carry", tmp_path / "work"
    soon = (dt.datetime.now() + dt.timedelta(minutes=30)).isoformat(timespec="minutes")
    common = [
        *("--config", str(cfg), "--seeds", "0", "--episodes", "5", "--records", str(tmp_path / "records")),
        *("--out", str(work), "--carry", str(carry), "--compiler", str(wrapper), "--poll", "0.02"),
    ]
    every = ["--snapshot-every", "0.0001"]  # at every fresh checkpoint
    assert u.main(["run", *common, *every, "--deadline", soon, "--expect", "rgb-only=100"]) == 0
    assert "== snapshot: rgb-only seed 0 at step" in capsys.readouterr().out
    final = json.loads((carry / "rgb-only-seed0/carry.json").read_text())
    steps = [k for k, _ in snaps]
    assert steps and steps == sorted(set(steps)) and all(0 < k < final["step"] for k in steps)
    for k, keep in snaps:
        m = json.loads((keep / "carry.json").read_text())
        assert [(x["step"], x.get("snapshot")) for x in m["sessions"]] == [(k, True)]
        assert ckpt_io.load(keep / "last.pt")["step"] == k
    # the deadline's save replaced this process's snapshot entry
    assert [(x["step"], x.get("snapshot")) for x in final["sessions"]] == [(final["step"], None)]

    # cut off after the first snapshot: the commit holds only it, and no working directory
    k0, keep = snaps[0]
    shutil.rmtree(carry / "rgb-only-seed0")
    shutil.copytree(keep, carry / "rgb-only-seed0")
    shutil.rmtree(work)
    monkeypatch.setattr(u, "stop_due", lambda now, end, saves, fresh: False)
    monkeypatch.setattr(S, "build_and_evaluate", _building_fake(u))
    later = (dt.datetime.now() + dt.timedelta(minutes=14)).isoformat(timespec="minutes")
    assert u.main(["run", *common, *every, "--deadline", later, "--expect", "rgb-only=1"]) == 0
    rec = json.loads((tmp_path / "records/rgb-only-seed0/record.json").read_text())
    assert [(x["step"], x.get("snapshot")) for x in rec["sessions"]] == [(k0, True), (100, None)]
    assert f"steps {k0}->100 " in (work / "rgb-only-seed0/train.log").read_text()
    a, b = ckpt_io.load(ref / "run/last.pt"), ckpt_io.load(work / "rgb-only-seed0/run/last.pt")
    assert a["step"] == b["step"] == 100
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"]) for k in sa)


def test_study_commit_commits_the_records_carry_and_look_only_and_waits_for_a_move_in_progress(tmp_path):
    import shutil
    import subprocess
    import time as _time

    u = _units()
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copyfile(REPO / "scripts/study-commit.sh", repo / "scripts/study-commit.sh")

    def git(*a):
        return subprocess.run(["git", "-C", str(repo), *a], capture_output=True, text=True, check=True).stdout

    git("init", "-q")
    git("config", "user.email", "t@t")
    git("config", "user.name", "t")
    shutil.copyfile(REPO / ".gitignore", repo / ".gitignore")  # the lock and a unit being written: ignored
    git("add", ".")
    git("commit", "-q", "-m", "base")
    for p, text in (
        ("results/hard-explore-runs/rgbd-seed0/record.json", "{}"),
        ("results/hard-explore-carry/rgb-only-seed1/carry.json", "{}"),
        ("results/hard-explore-carry/.trikd-frozen-seed0.tmp/carry.json", "{}"),  # being written
        ("results/hard-explore-look/look.json", "{}"),
        ("results/other.txt", "not the study's"),
    ):
        (repo / p).parent.mkdir(parents=True, exist_ok=True)
        (repo / p).write_text(text)
    cmd = ["bash", str(repo / "scripts/study-commit.sh"), "hard-explore", "mid-session"]
    with u.carry_lock(repo / "results/hard-explore-carry"):  # a unit being moved: the commit waits
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        _time.sleep(1.0)
        assert proc.poll() is None and git("log", "--format=%s") == "base\n"
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "study-commit: committed" in out
    assert (
        git("log", "-1", "--format=%s")
        == "hard-explore: 1 units recorded; in progress (carried): rgb-only-seed1 (mid-session)\n"
    )
    assert git("ls-files", "results").split() == [
        "results/hard-explore-carry/rgb-only-seed1/carry.json",
        "results/hard-explore-look/look.json",
        "results/hard-explore-runs/rgbd-seed0/record.json",
    ]
    assert "results/other.txt" in git("status", "--short")
    # nothing changed: no commit; the carry's removal is committed
    assert subprocess.run(cmd, capture_output=True, text=True).stdout == ""
    (repo / "results/hard-explore-carry/rgb-only-seed1/carry.json").unlink()
    assert subprocess.run(["bash", str(repo / "scripts/study-commit.sh"), "hard-explore"]).returncode == 0
    assert git("log", "-1", "--format=%s") == "hard-explore: 1 units recorded\n"
    assert git("ls-files", "results").split() == [
        "results/hard-explore-look/look.json",
        "results/hard-explore-runs/rgbd-seed0/record.json",
    ]
    # another study's commit in progress in this checkout (its session beside this one): waits.
    # The carry now holds only an ignored unit being written: it is left out of the commit
    # (`commit --only` of a folder git does not know fails)
    (repo / "results/hard-explore-runs/rgbd-seed1").mkdir()
    (repo / "results/hard-explore-runs/rgbd-seed1/record.json").write_text("{}")
    import fcntl

    with open(repo / "results/.study-commit.lock", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        _time.sleep(1.0)
        assert proc.poll() is None and git("log", "-1", "--format=%s") == "hard-explore: 1 units recorded\n"
        fcntl.flock(held, fcntl.LOCK_UN)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and git("log", "-1", "--format=%s") == "hard-explore: 2 units recorded (mid-session)\n"
    assert "results/.study-commit.lock" not in git("ls-files", "results")


def test_the_table_reports_each_distilling_units_l_sd_from_its_metrics(study_setup):
    tmp, cfg, calls = study_setup
    u = _units()
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"))]) == 0
    rec = tmp / "records"
    head = "step,loss,actor_student,spatial,temporal,action,lr,grad_norm\n"
    # seed 0 healthy, seed 1 grows without bound, seed 2 never reached step 1000 (a short run)
    rows = {
        0: [(500, 149.0, 9.0), (950, 3.0, 5.0), (1000, 1.35, 4.0), (14000, 0.7, 2.0)],
        1: [(500, 2.0, 9.0), (1050, 22.9, 300.0), (7500, 8070.0, 2.07e4), (14000, 396.0, 50.0)],
        2: [(50, 5.0, 1.0), (100, 4.0, 2.0)],
    }
    for s, rs in rows.items():
        text = head + "".join(f"{st},0,0,{sd},0,0,1e-4,{g}\n" for st, sd, g in rs)
        (rec / f"trikd-seed{s}/run__metrics.csv").write_text(text)
    # no spatial column: rgb-only's metrics give no row
    (rec / "rgb-only-seed0/run__metrics.csv").write_text("step,loss,actor_student,lr,grad_norm\n50,1,1,1e-4,3\n")
    assert u.main(["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "l"))]) == 0
    inst = json.loads((tmp / "t/study.json").read_text())["instruments"]
    assert sorted(inst) == ["trikd-seed0", "trikd-seed1", "trikd-seed2"]
    assert inst["trikd-seed0"] == {
        "l_sd_at": {"step": 1000, "value": 1.35},
        "l_sd_max": {"step": 500, "value": 149.0},
        "l_sd_end": {"step": 14000, "value": 0.7},
        "grad_norm_max": 9.0,
    }
    assert inst["trikd-seed1"]["l_sd_at"] == {"step": 1050, "value": 22.9}  # the first row at or after 1000
    assert inst["trikd-seed1"]["l_sd_max"] == {"step": 7500, "value": 8070.0}
    assert inst["trikd-seed1"]["grad_norm_max"] == 2.07e4
    assert inst["trikd-seed2"]["l_sd_at"] is None
    md = (tmp / "t/study.md").read_text()
    assert "| trikd-seed1 | 22.9 | 8.07e+03 (7,500) | 396 (14,000) | 2.07e+04 |" in md
    assert "| trikd-seed2 | n/a | 5 (50) | 4 (100) | 2 |" in md


def test_the_instruments_read_back_the_main_studys_collapse_from_its_records():
    """README's figures for the main study's TriKD seeds, from the committed records."""
    u = _units()
    inst = u.training_instruments(REPO / "results/hard-study-runs", [("trikd", s) for s in range(6)])
    at = {k: round(x["l_sd_at"]["value"], 1) for k, x in inst.items()}
    assert at == {f"trikd-seed{s}": v for s, v in zip(range(6), (1.9, 22.9, 1.2, 19.2, 25.9, 1.4))}
    end = [inst[f"trikd-seed{s}"]["l_sd_end"]["value"] for s in (1, 3, 4)]
    assert [f"{x:.2g}" for x in end] == ["4e+02", "1.6e+05", "2.5e+04"]
    assert all(x["l_sd_end"]["step"] == 14000 for x in inst.values())


def test_run_takes_the_look_once_its_seeds_are_recorded_and_starts_only_what_its_rule_lets_run_on(
    study_setup, monkeypatch, capsys
):
    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(S, "build_and_evaluate", _exact_rates_fake(calls, LOOK_RATES))
    ft = ["--study", "frozen-teacher"]
    run = ["run", *_args(cfg, tmp, "--out", str(tmp / "work")), *ft, "--look-seeds", "0,1"]
    assert u.main(run) == 2
    assert "--look-seeds needs --look-out" in capsys.readouterr().err
    run += ["--look-out", str(tmp / "look")]
    assert u.main(run) == 0
    # seeds 0 and 1 whole, then the look (arm 3 stops: LOOK_RATES), then seed 2 without trikd-frozen
    assert [(v, s) for v, s, *_ in calls] == [
        ("rgb-only", 0),
        ("rgbd", 0),
        ("trikd", 0),
        ("rgb-only", 1),
        ("rgbd", 1),
        ("trikd", 1),
        ("rgb-only", 2),
        ("rgbd", 2),
    ]
    out = capsys.readouterr().out
    assert "== look: every unit of seeds [0, 1] is recorded" in out and "Next: arm 3 stops" in out
    assert "the look stopped trikd-frozen" in out
    taken = (tmp / "look/look.json").read_text()
    res = json.loads(taken)
    assert res["variants_next"] == ["rgb-only", "rgbd"] and res["arms"]["arm 3"]["stops"] is True
    # the look subcommand on the same records gives the same rule
    look = ["look", *_args(cfg, tmp, "--out", str(tmp / "look2")), *ft, "--look-seeds", "0,1"]
    assert u.main(look) == 0
    assert json.loads((tmp / "look2/look.json").read_text())["arms"] == res["arms"]
    # taken once: asked again, it reads the look back and rewrites nothing (not even its time)
    capsys.readouterr()
    assert u.main([*look, "--out", str(tmp / "look")]) == 0  # the last --out counts
    out = capsys.readouterr().out
    assert f"taken at {res['time']}" in out and "not taken again" in out and "Next: arm 3 stops" in out
    assert (tmp / "look/look.json").read_text() == taken
    # status names the stopped unit and leaves its hours out
    st = ["status", *_args(cfg, tmp), *ft, "--expect", "trikd-frozen=60", "--look-out", str(tmp / "look")]
    assert u.main(st) == 0
    out = capsys.readouterr().out
    assert f"| trikd-frozen | 2 | stopped by the look ({tmp / 'look/look.md'}) | 0 |" in out
    assert "≈ 0.0 unit-hours left" in out
    assert u.main(st[:-2]) == 0 and "| trikd-frozen | 2 | to do | 60 |" in capsys.readouterr().out
    # a later session: the look is read, not taken again; trikd-frozen seed 2 still does not start
    calls.clear()
    assert u.main(run) == 0
    assert calls == [] and (tmp / "look/look.json").read_text() == taken
    # the one look was taken at seeds 0, 1: a run naming others is refused before anything starts
    assert u.main([*run[:-4], "--look-seeds", "0,2", "--look-out", str(tmp / "look")]) == 2
    assert "the one look was taken at seeds [0, 1]" in capsys.readouterr().err


def test_run_before_its_look_seeds_are_recorded_takes_no_look_and_stops_nothing(study_setup, monkeypatch, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(S, "build_and_evaluate", _exact_rates_fake(calls, LOOK_RATES))
    ft = ["--study", "frozen-teacher", "--look-seeds", "0,1", "--look-out", str(tmp / "look")]
    # trikd-frozen left out: seeds 0 and 1 are never whole, so no outcome is read and nothing stops
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work")), *ft, "--variants", "rgb-only,rgbd"]) == 0
    assert [(v, s) for v, s, *_ in calls] == [(v, s) for s in (0, 1, 2) for v in ("rgb-only", "rgbd")]
    assert not (tmp / "look").exists() and "== look" not in capsys.readouterr().out


def test_the_table_after_the_look_reports_a_stopped_arm_on_the_looks_seeds_apart(study_setup, monkeypatch, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(S, "build_and_evaluate", _exact_rates_fake(calls, LOOK_RATES))
    ft = ["--study", "frozen-teacher"]
    look = ["--look-out", str(tmp / "look")]
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work")), *ft, "--look-seeds", "0,1", *look]) == 0
    head = "step,loss,actor_student,spatial,temporal,action,lr,grad_norm\n"
    (tmp / "records/trikd-frozen-seed0/run__metrics.csv").write_text(head + "1000,0,0,1.5,0,0,1e-4,3\n")
    table = ["table", *_args(cfg, tmp, "--out", str(tmp / "t"), "--log", str(tmp / "log.jsonl")), *ft]
    capsys.readouterr()
    assert u.main(table) == 2  # arm 3 stopped: seed 2 has no trikd-frozen unit
    err = capsys.readouterr().err
    assert (
        "1 units not recorded yet: ['trikd-frozen-seed2'] (a variant the plan's look stopped: give --look-out)" in err
    )
    assert u.main([*table, "--look-out", str(tmp / "nowhere")]) == 2
    assert "no look was taken there" in capsys.readouterr().err

    assert u.main([*table, *look]) == 0
    r = json.loads((tmp / "t/study.json").read_text())
    # arm 1 on every seed (LOOK_RATES: +40, -20, -40 points)
    assert r["variants"] == ["rgb-only", "rgbd"] and r["seeds"] == [0, 1, 2] and r["variants_left_out"] == []
    assert list(r["paired"]) == ["rgbd - rgb-only"]
    assert r["paired"]["rgbd - rgb-only"]["per_seed"] == pytest.approx([0.4, -0.2, -0.4])
    # arm 3 on the look's seeds, with the reference's units of those seeds: the look's own figures
    st = r["stopped_at_look"]
    assert st["variants"] == ["trikd-frozen"] and st["seeds"] == [0, 1] and st["look"] == str(tmp / "look/look.json")
    assert [(x["variant"], x["seed"]) for x in st["runs"]] == [
        ("rgb-only", 0),
        ("rgb-only", 1),
        ("trikd-frozen", 0),
        ("trikd-frozen", 1),
    ]
    assert list(st["paired"]) == ["trikd-frozen - rgb-only"]
    taken = json.loads((tmp / "look/look.json").read_text())["paired"]["trikd-frozen - rgb-only"]
    assert st["paired"]["trikd-frozen - rgb-only"]["per_seed"] == pytest.approx([-0.2, 0.2])
    assert st["paired"]["trikd-frozen - rgb-only"]["t95"] == pytest.approx(taken["t95"])
    assert st["summary"]["rgb-only"]["seed_rates"] == pytest.approx([0.4, 0.4])
    assert st["summary"]["trikd-frozen"]["success"] == 2 * 1 + 2 * 3  # 1 and 3 of 5 episodes (0.2, 0.6), 2 tasks
    assert list(r["instruments"]) == ["trikd-frozen-seed0"]  # a stopped unit's L_SD is still reported
    md = (tmp / "t/study.md").read_text()
    assert "## Stopped at the look: trikd-frozen" in md and "seeds [0, 1], 5 episodes" in md
    assert "| trikd-frozen - rgb-only | -20.0, +20.0 | " in md  # mean 0 (printed -0.0: float noise)
    assert "| rgbd - rgb-only | +40.0, -20.0, -40.0 | -6.7 |" in md
    row = json.loads((tmp / "log.jsonl").read_text().splitlines()[-1])
    assert len(row["runs"]) == 8 and set(row["paired"]) == {"rgbd - rgb-only"}
    assert row["stopped_at_look"]["variants"] == ["trikd-frozen"]
    assert set(row["stopped_at_look"]["paired"]) == {"trikd-frozen - rgb-only"}
    assert r["seconds"] == sum(
        json.loads((tmp / f"records/{v}-seed{s}/record.json").read_text())["seconds"]
        for v, s in [("rgb-only", 0), ("rgb-only", 1), ("rgb-only", 2), ("rgbd", 0), ("rgbd", 1), ("rgbd", 2)]
        + [("trikd-frozen", 0), ("trikd-frozen", 1)]
    )

    # a look that stopped both arms: every variant is reported on the look's seeds alone
    both = json.loads((tmp / "look/look.json").read_text())
    (tmp / "look2").mkdir()
    (tmp / "look2/look.json").write_text(json.dumps({**both, "variants_next": []}))
    assert u.main([*table, "--look-out", str(tmp / "look2")]) == 0
    r = json.loads((tmp / "t/study.json").read_text())
    assert r["variants"] == ["rgb-only", "rgbd", "trikd-frozen"] and r["seeds"] == [0, 1]
    assert r["paired"]["rgbd - rgb-only"]["per_seed"] == pytest.approx([0.4, -0.2])
    assert r["stopped_at_look"]["variants"] == ["rgbd", "trikd-frozen"] and "summary" not in r["stopped_at_look"]
    assert "The table above is on the look's seeds (0, 1) alone." in (tmp / "t/study.md").read_text()
    # a look of other seeds is not this study's
    (tmp / "look2/look.json").write_text(json.dumps({**both, "seeds": [0, 1, 2, 3]}))
    assert u.main([*table, "--look-out", str(tmp / "look2")]) == 2
    assert "not this one" in capsys.readouterr().err


def test_before_the_look_its_seeds_units_come_first_even_carried_over(study_setup, monkeypatch, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(u, "prewrite_heatmaps", lambda base, todo: None)
    carried = []

    def fake_carry(v, vsets, s, *a, fits=False, **kw):
        if fits:
            return True  # built under the deadline: its closed loop follows
        carried.append((v, s))
        return False  # stopped at the deadline

    monkeypatch.setattr(u, "carry_over", fake_carry)
    # an offset-aware deadline (…Z) is read as the same instant in local time
    soon = (dt.datetime.now(dt.timezone.utc) + dt.timedelta(minutes=45)).strftime("%Y-%m-%dT%H:%MZ")
    ft = ["--study", "frozen-teacher", "--look-out", str(tmp / "look")]
    ft += ["--expect", "rgb-only=30", "--expect", "rgbd=60", "--expect", "trikd-frozen=60"]
    common = ["--out", str(tmp / "out"), "--carry", str(tmp / "carry"), "--deadline", soon, *ft]
    # rgb-only fits at every seed and rgbd at none: seed 2's rgb-only waits while rgbd seed 0,
    # which the look waits on, is carried over
    assert u.main(["run", *_args(cfg, tmp, *common, "--look-seeds", "0,1")]) == 0
    assert [(v, s) for v, s, *_ in calls] == [("rgb-only", 0), ("rgb-only", 1)] and carried == [("rgbd", 0)]
    # without a look the first unit that fits goes first, as before
    calls.clear(), carried.clear()
    assert u.main(["run", *_args(cfg, tmp, *common)]) == 0
    assert [(v, s) for v, s, *_ in calls] == [("rgb-only", 2)] and carried == [("rgbd", 0)]
    assert u.main(["run", *_args(cfg, tmp, *[a if a != soon else "soon" for a in common])]) == 2
    assert "--deadline soon: not an ISO 8601 time" in capsys.readouterr().err


TICKING_COMPILER = """
import sys, time
from pathlib import Path
a = sys.argv[1:]
out = Path(a[a.index("--out") + 1])
if (out / ".stamps/package").exists():
    sys.exit(0)  # built: as monolift-compile build, nothing runs again (and at once)
sys.path.insert(0, "TRAIN_PY")
from monolift_train import checkpoint as ckpt_io
(out / "run").mkdir(parents=True, exist_ok=True)
(out / ".stamps").mkdir(exist_ok=True)
(out / ".stamps/data").write_text("data")
keys = ("model", "optimizer", "scheduler", "config", "rng_torch")
for step in range(10, 101, 10):  # a checkpoint every 10 steps, 0.25 s apart
    time.sleep(0.25)
    ckpt_io.save_atomic({"format": ckpt_io.CHECKPOINT_FORMAT, "step": step, **dict.fromkeys(keys, {})}, out / "run/last.pt")
for st in ("train", "export", "package"):
    (out / ".stamps" / st).write_text(st)
"""


def _ticking_compiler(tmp):
    """TICKING_COMPILER as an executable monolift-compile stand-in under ``tmp``."""
    compiler = tmp / "compile.py"
    compiler.write_text(TICKING_COMPILER.replace("TRAIN_PY", str(REPO / "train_py")))
    wrapper = tmp / "compile"
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} {compiler} "$@"\n')
    wrapper.chmod(0o755)
    return wrapper


def test_a_build_is_stopped_just_after_the_checkpoint_at_which_halt_says_so_and_carried(tmp_path, capsys):
    import types

    u = _units()
    wrapper = _ticking_compiler(tmp_path)
    args = types.SimpleNamespace(config="c.toml", study="frozen-teacher", snapshot_every=0)
    base = types.SimpleNamespace(train=types.SimpleNamespace(steps=100), sha256=lambda: "cfg")
    out, carry = tmp_path / "out", tmp_path / "carry"
    far = dt.datetime.now() + dt.timedelta(hours=1)
    asked = []

    def halt():  # the look is taken by the third checkpoint the build is seen to write
        asked.append(time.time())
        return len(asked) >= 3

    build = (out, carry, far, {"cpu": "x"}, str(wrapper))
    assert not u.carry_over("rgbd", [], 3, args, base, [], {"p": 1}, *build, poll=0.02, halt=halt)
    meta = json.loads((carry / "rgbd-seed3/carry.json").read_text())
    assert len(asked) == 3 and 30 <= meta["step"] < 100 and not (out / "rgbd-seed3/.stamps/train").exists()
    assert f"== carry-over: rgbd seed 3 stopped by the look at step {meta['step']}/100" in capsys.readouterr().out
    # never halted: the build ends by itself, asked after each checkpoint it is seen to write
    asked.clear()
    assert u.carry_over("rgbd", [], 4, args, base, [], {"p": 1}, *build, poll=0.02, halt=lambda: asked.append(1))
    assert len(asked) >= 3 and "rgbd seed 4 built at step 100/100" in capsys.readouterr().out


def test_a_carry_over_that_ends_by_itself_counts_in_its_sessions_record_time(study_setup, capsys):
    tmp, cfg, calls = study_setup
    u = _units()
    wrapper = _ticking_compiler(tmp)
    later = (dt.datetime.now() + dt.timedelta(hours=1)).isoformat(timespec="minutes")
    common = ["--out", str(tmp / "out"), "--carry", str(tmp / "carry"), "--deadline", later]
    common += ["--compiler", str(wrapper), "--poll", "0.02", "--variants", "rgb-only", "--expect", "rgb-only=600"]
    assert u.main(["run", *_args(cfg, tmp, *common), "--seeds", "0"]) == 0
    out = capsys.readouterr().out
    # expected not to fit: carried over; it ended by itself (2.5 s), then was held and recorded
    assert "== carry-over: rgb-only seed 0 built at step 100/10" in out and "== build: hard rgb-only seed 0" in out
    rec = json.loads((tmp / "records/rgb-only-seed0/record.json").read_text())
    assert len(rec["sessions"]) == 1 and rec["seconds"] == rec["sessions"][0]["seconds"] >= 2


# seed 0 paired: rgbd -20 points, trikd-frozen -20: the look at seed 0 stops both arms
BOTH_STOP = {"rgb-only": {0: 0.4, 1: 0.4}, "rgbd": {0: 0.2, 1: 0.2}, "trikd": {0: 0.2, 1: 0.2}}


def test_a_later_seeds_unit_in_another_lane_stops_when_the_look_stops_its_arm_and_is_not_recorded(
    study_setup, monkeypatch, capsys
):
    import threading

    tmp, cfg, calls = study_setup
    u = _units()
    monkeypatch.setattr(u, "lane_environment", lambda lanes: 1)
    monkeypatch.setattr(u, "prewrite_heatmaps", lambda base, todo: None)
    monkeypatch.setattr(S, "build_and_evaluate", _exact_rates_fake(calls, BOTH_STOP))
    filler_started, builds, halts = threading.Event(), [], []

    def fake_carry(v, vsets, s, *a, fits=False, halt=None, **kw):
        builds.append((v, s))
        if (v, s) == ("rgbd", 0):  # the look's seed waits until the other lane takes seed 1
            assert filler_started.wait(10)
        if s == 1:  # a later seed's unit: trains until the look (taken in the other lane) stops it
            filler_started.set()
            for _ in range(500):
                if halt():
                    halts.append((v, s))
                    return False
                time.sleep(0.02)
        return True

    monkeypatch.setattr(u, "carry_over", fake_carry)
    later = (dt.datetime.now() + dt.timedelta(hours=5)).isoformat(timespec="minutes")
    ft = ["--study", "frozen-teacher", "--seeds", "0,1", "--look-seeds", "0", "--look-out", str(tmp / "look")]
    common = ["--out", str(tmp / "out"), "--carry", str(tmp / "carry"), "--deadline", later, "--lanes", "2"]
    assert u.main(["run", *_args(cfg, tmp, *common), *ft, "--expect", "rgb-only=1"]) == 0
    assert halts == [("rgb-only", 1)] and sorted(builds) == [
        ("rgb-only", 0),
        ("rgb-only", 1),
        ("rgbd", 0),
        ("trikd-frozen", 0),
    ]
    assert [(v, s) for v, s, *_ in calls] == [("rgb-only", 0), ("rgbd", 0), ("trikd", 0)]
    assert json.loads((tmp / "look/look.json").read_text())["variants_next"] == []


def test_hard_explore_session_passes_the_look_and_starts_arm_2_when_the_look_stops_both_arms_or_arm_1_ends(tmp_path):
    import shutil
    import subprocess

    (tmp_path / "scripts").mkdir()
    shutil.copyfile(REPO / "scripts/hard-explore-session.sh", tmp_path / "scripts/hard-explore-session.sh")
    for name in ("study-session.sh", "hard-explore-128-session.sh"):  # stand-ins: their arguments, a line each
        (tmp_path / "scripts" / name).write_text(f'echo "{name} $*" >> "$(dirname "$0")/../calls"\n')

    def session():
        (tmp_path / "calls").unlink(missing_ok=True)
        cmd = ["bash", str(tmp_path / "scripts/hard-explore-session.sh"), "2026-12-25T06:04", "--lanes", "2"]
        assert subprocess.run(cmd, capture_output=True, text=True).returncode == 0
        return (tmp_path / "calls").read_text().splitlines()

    calls = session()  # no look yet
    assert len(calls) == 1 and calls[0].startswith("study-session.sh hard-explore 2f09240 2026-12-25T06:04 ")
    assert f"--look-seeds 6,7,8 --look-out {tmp_path}/results/hard-explore-look --lanes 2" in calls[0]
    look = tmp_path / "results/hard-explore-look/look.json"
    look.parent.mkdir(parents=True)
    look.write_text(json.dumps({"variants_next": ["rgb-only", "rgbd"]}))  # arm 3 stopped: arm 1 runs on
    assert len(session()) == 1
    # arm 1 runs on to seed 11: arm 2 follows once its last unit is recorded, not before
    for v in ("rgb-only", "rgbd"):
        for s in range(6, 12):
            if (v, s) != ("rgbd", 11):
                (tmp_path / f"results/hard-explore-runs/{v}-seed{s}").mkdir(parents=True)
                (tmp_path / f"results/hard-explore-runs/{v}-seed{s}/record.json").write_text("{}")
    (tmp_path / "results/hard-explore-runs/trikd-frozen-seed6").mkdir()  # a stopped arm's unit counts for nothing
    assert len(session()) == 1
    (tmp_path / "results/hard-explore-runs/rgbd-seed11").mkdir()
    assert len(session()) == 1  # a unit's directory without its record: not recorded
    (tmp_path / "results/hard-explore-runs/rgbd-seed11/record.json").write_text("{}")
    assert session()[1] == "hard-explore-128-session.sh 2026-12-25T06:04 --lanes 2"
    import fcntl

    with open(tmp_path / "results/.hard-explore-128-runs.run.lock", "a+") as held:  # arm 2 runs beside: not again
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("pid 4242 on host, since 2026-12-25T13:00:00\n")
        held.flush()
        assert len(session()) == 1
        fcntl.flock(held, fcntl.LOCK_UN)
    assert session()[1] == "hard-explore-128-session.sh 2026-12-25T06:04 --lanes 2"  # it ended: follows
    look.write_text(json.dumps({"variants_next": []}))  # both stopped
    shutil.rmtree(tmp_path / "results/hard-explore-runs")
    assert session()[1] == "hard-explore-128-session.sh 2026-12-25T06:04 --lanes 2"
