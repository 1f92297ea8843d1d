"""scripts/study_units.py: a study run as recorded units gives run_study's own table."""

from __future__ import annotations

import datetime as dt
import importlib.util
import json
import time

import h5py
import numpy as np
import pytest

from monolift_train import study as S

from conftest import REPO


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
        variant = ("rgb-only" if "loss.variant=rgb-only" in all_sets else "rgbd" if "loss.variant=rgbd" in all_sets
                   else "joint" if "loss.spatial=false" in all_sets else "trikd")
        seed = int([a for a in all_sets if a.startswith("train.seed=")][0].split("=")[1])
        calls.append((variant, seed, list(all_sets), eval_cfg.sha256(), episodes))
        rng = np.random.default_rng(1000 * seed + list(BASE_RATE).index(variant))
        out = (rng.random((len(TASKS), episodes)) < BASE_RATE[variant] + 0.05 * seed).astype(int).tolist()
        per = {t: float(np.mean(o)) for t, o in zip(TASKS, out)}
        seg = [{"commit": "c0ffee" * 6 + "abcd", "clean": True, "from_step": 0}]
        return {"sets": all_sets, "average": {"rate": float(np.mean(out))}, "per_task": per,
                "successes": {t: [int(sum(o)), episodes] for t, o in zip(TASKS, out)}, "outcomes": out,
                "provenance": seg, "commit": seg[0]["commit"], "clean": True,
                "checkpoint_sha256": f"ck-{variant}-{seed}", "artifact_sha256": f"art-{variant}-{seed}"}
    return fake


@pytest.fixture
def study_setup(tmp_path, monkeypatch):
    data = tmp_path / "d.hdf5"
    with h5py.File(data, "w") as f:
        f["x"] = np.arange(10)
    cfg = tmp_path / "hard.toml"
    cfg.write_text(f'name = "t"\n[data]\npath = "{data}"\ntasks = {json.dumps(TASKS)}\n'
                   f'[train]\nsteps = 10\nout_dir = "{tmp_path / "runs"}"\n')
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
    assert [(v, s) for v, s, *_ in calls][:5] == [("rgb-only", 0), ("rgbd", 0), ("trikd", 0), ("joint", 0), ("rgb-only", 1)]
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
    assert "are not those the recorded units trained on" in capsys.readouterr().err
    assert len(calls) == n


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
    assert u.main(["run", *_args(cfg, tmp, "--out", str(tmp / "work"), "--deadline", soon, "--expect", "rgbd=5",
                           "--expect", "trikd=80")]) == 0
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
