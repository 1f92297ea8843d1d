"""The study machinery that needs no simulator: paired statistics against hand
computations, the pilot's task rule, the protocol lock, provenance and the hard study's
decision rule."""

import json
import math
import subprocess

import numpy as np
import pytest

from monolift_train import stats
from monolift_train.provenance import git_state
from monolift_train.study import (
    StudyError,
    _lock_protocol,
    choose_tasks,
    decide,
    markdown,
    paired,
    provenance_check,
    summarise,
)


def test_t_interval_by_hand():
    m, lo, hi = stats.t_interval([0.1, 0.3, 0.2])
    # mean 0.2, sample sd 0.1, t(0.975, 2 df) = 4.302653: half-width 4.302653 * 0.1 / sqrt(3)
    assert m == pytest.approx(0.2)
    assert hi - m == pytest.approx(4.302653 * 0.1 / math.sqrt(3), rel=1e-6)
    assert m - lo == pytest.approx(hi - m)
    m1, lo1, hi1 = stats.t_interval([0.4])
    assert m1 == pytest.approx(0.4) and math.isnan(lo1) and math.isnan(hi1)


def test_exact_mcnemar_by_hand():
    a = np.array([1] * 8 + [0] * 2 + [1] * 5 + [0] * 5)
    b = np.array([0] * 8 + [1] * 2 + [1] * 5 + [0] * 5)
    r = stats.mcnemar_exact(a, b)
    # 8 vs 2 discordant: p = 2 * (C(10,0) + C(10,1) + C(10,2)) / 2^10 = 112 / 1024
    assert (r["a_only"], r["b_only"]) == (8, 2) and r["p"] == pytest.approx(112 / 1024)
    assert stats.mcnemar_exact(a, a)["p"] == 1.0


def test_bootstrap_keeps_pairs_and_resamples_seeds_then_episodes():
    rng = np.random.default_rng(1)
    a = (rng.random((4, 3, 10)) < 0.5).astype(float)
    lo, hi = stats.bootstrap_paired(a, a.copy(), reps=500)
    assert lo == hi == 0.0, "identical paired outcomes never differ, whatever is resampled"
    assert stats.bootstrap_paired(np.ones((3, 2, 5)), np.zeros((3, 2, 5)), reps=200) == (1.0, 1.0)
    b = (rng.random((4, 3, 10)) < 0.5).astype(float)
    lo, hi = stats.bootstrap_paired(a, b, reps=2000)
    per_seed = (a - b).mean(axis=(1, 2))
    assert lo < per_seed.mean() < hi and per_seed.min() - 0.5 < lo and hi < per_seed.max() + 0.5
    with pytest.raises(ValueError, match="seeds, tasks, episodes"):
        stats.bootstrap_paired(a, b[:, :2])


def test_pilot_rule():
    tasks = list("abcdef")
    rates = {"a": 0.05, "b": 0.2, "c": 0.9, "d": 0.5, "e": 0.6, "f": 0.65}
    # b (0.2) and e (0.6) are equally far from 0.4: config order
    assert choose_tasks(rates, tasks, final=False) == (["d", "b", "e", "f"], "4 tasks in 10%-70%")
    five = dict(rates, c=0.4)  # five in range: the four closest to 40%
    assert choose_tasks(five, tasks, final=False)[0] == ["c", "d", "b", "e"]
    three = dict(rates, e=0.0)
    assert choose_tasks(three, tasks, final=False) == (None, "only 3 tasks in range")
    chosen, rule = choose_tasks(three, tasks, final=True)
    # |rate - 0.4|: d .1, b .2, f .25, a .35, e .4, c .5
    assert chosen == ["d", "b", "f", "a"] and "closest to 40%" in rule
    tie = {"a": 0.3, "b": 0.5, "c": 0.0, "d": 1.0}
    assert choose_tasks(tie, list("abcd"), final=True, keep=2)[0] == ["a", "b"], "ties in config order"


def test_a_resumed_study_with_another_protocol_is_refused(tmp_path):
    p = {"study": "hard", "seeds": [0, 1], "config": {"train": {"steps": 3500}}}
    _lock_protocol(tmp_path, p)
    _lock_protocol(tmp_path, json.loads(json.dumps(p)))  # the same protocol resumes
    with pytest.raises(StudyError, match=r"train\.steps: 3500 -> 7000"):
        _lock_protocol(tmp_path, {**p, "config": {"train": {"steps": 7000}}})
    with pytest.raises(StudyError, match=r"seeds: \[0, 1\] -> \[0, 1, 2\]"):
        _lock_protocol(tmp_path, {**p, "seeds": [0, 1, 2]})
    # a config key added to the code since the study started, at its default, is no change
    from monolift_train.config import from_dict

    full = from_dict({"train": {"steps": 3500}}).to_dict()
    older = json.loads(json.dumps(full))
    del older["data"]["heldout_path"]
    (tmp_path / "protocol.json").write_text(json.dumps({**p, "config": older}))
    _lock_protocol(tmp_path, {**p, "config": full})
    with pytest.raises(StudyError, match=r"data\.heldout_path: '' -> 'x\.hdf5'"):
        _lock_protocol(tmp_path, {**p, "config": {**full, "data": {**full["data"], "heldout_path": "x.hdf5"}}})


def _run(variant, seed, outcomes, commit="c1", clean=True):
    o = np.asarray(outcomes)
    tasks = [f"t{i}" for i in range(o.shape[0])]
    return {
        "variant": variant,
        "seed": seed,
        "outcomes": o.tolist(),
        "commit": commit,
        "clean": clean,
        "average": {"rate": float(o.mean(1).mean())},
        "per_task": {t: float(o[i].mean()) for i, t in enumerate(tasks)},
        "successes": {t: [int(o[i].sum()), o.shape[1]] for i, t in enumerate(tasks)},
    }


def test_mixed_commits_or_dirty_runs_are_refused_unless_allowed():
    runs = [_run("rgb-only", 0, [[1, 0]]), _run("trikd", 0, [[1, 1]], commit="c2")]
    with pytest.raises(StudyError, match="2 commit"):
        provenance_check(runs, allow_mixed=False)
    assert provenance_check(runs, allow_mixed=True)["mixed"]
    dirty = [_run("rgb-only", 0, [[1, 0]]), _run("trikd", 0, [[1, 1]], clean=False)]
    with pytest.raises(StudyError, match=r"dirty tree.*trikd-seed0"):
        provenance_check(dirty, allow_mixed=False)
    assert provenance_check([_run("rgb-only", 0, [[1]])], allow_mixed=False) == {
        "commits": ["c1"],
        "dirty_runs": [],
        "mixed": False,
    }


def test_paired_table_and_the_pre_registered_rule():
    rng = np.random.default_rng(0)
    order = ["rgb-only", "rgbd", "trikd", "joint"]
    p_success = {"rgb-only": 0.3, "rgbd": 0.8, "trikd": 0.8, "joint": 0.3}
    runs = [_run(v, s, (rng.random((2, 30)) < p_success[v]).astype(int)) for v in order for s in range(4)]
    p = paired(runs, order, [0, 1, 2, 3])
    assert list(p) == ["rgbd - rgb-only", "trikd - rgb-only", "joint - rgb-only", "trikd - joint"]
    x = p["trikd - rgb-only"]
    want = [np.mean(runs[8 + s]["outcomes"]) - np.mean(runs[s]["outcomes"]) for s in range(4)]
    assert x["per_seed"] == pytest.approx(want) and x["mean"] == pytest.approx(np.mean(want))
    assert decide(p) == {"precondition": True, "verdict": "evidence for the method (strong: TriKD also beats joint)"}
    # TriKD no better than RGB-only, depth helping: evidence against; depth not helping: inconclusive
    fake = {k: {"t95": [-0.02, 0.03]} for k in p}
    fake["rgbd - rgb-only"] = {"t95": [0.1, 0.3]}
    assert decide(fake)["verdict"] == "evidence against the method"
    fake["rgbd - rgb-only"] = {"t95": [-0.1, 0.3]}
    assert decide(fake) == {"precondition": False, "verdict": "inconclusive"}
    fake["trikd - rgb-only"] = {"t95": [float("nan"), float("nan")]}  # one seed: no interval
    assert decide(fake)["verdict"] == "inconclusive"
    r = {
        "study": "hard",
        "config": "c.toml",
        "config_sha256": "0" * 64,
        "git_commit": "c1",
        "seeds": [0, 1, 2, 3],
        "episodes_per_task": 30,
        "summary": summarise(runs, order),
        "paired": p,
        "decision": decide(p),
        "provenance": provenance_check(runs + [_run("joint", 9, [[1]], commit="c9")], allow_mixed=True),
    }
    md = markdown(r)
    assert "| trikd - rgb-only |" in md and "verdict: **evidence for the method" in md
    assert "**Mixed provenance**" in md and "c9" in md


def test_git_state_ignores_the_pipelines_outputs(tmp_path):
    def git(*a):
        subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "a")
    s = git_state(tmp_path)
    assert s["clean"] and len(s["commit"]) == 40
    (tmp_path / "results").mkdir()
    (tmp_path / "results/study.md").write_text("table")
    assert git_state(tmp_path)["clean"], "a study's own table does not taint its next run"
    (tmp_path / "b.py").write_text("y = 2\n")
    assert git_state(tmp_path) == {"commit": s["commit"], "clean": False, "dirty": ["b.py"]}
    assert git_state(tmp_path / "results")["commit"] == s["commit"]
    assert git_state(tmp_path.parent / "nowhere")["commit"] == "unknown"


def test_the_frozen_teacher_study_distils_each_seed_from_its_own_rgbd_run(tmp_path, monkeypatch):
    """``{rgbd-run}`` in a variant's overrides becomes the same seed's rgbd checkpoint of this
    study (built first); without that run the study stops before training anything."""
    from monolift_train import study as st

    cfg = tmp_path / "c.toml"
    cfg.write_text('name = "t"\n[data]\ntasks = ["reach-v3"]\n')
    built = []

    def fake_build(config_path, d, sets, eval_cfg, episodes, compiler, runtime, workers):
        built.append((d.name, sets))
        if "loss.variant=rgbd" in sets:
            (d / "run").mkdir(parents=True)
            (d / "run/last.pt").write_bytes(b"teacher")
        rec = _run("x", 0, [[1, 0]])
        return {k: rec[k] for k in ("outcomes", "commit", "clean", "average", "per_task", "successes")} | {
            "sets": sets,
            "checkpoint_sha256": "c",
            "artifact_sha256": "a",
        }

    monkeypatch.setattr(st, "build_and_evaluate", fake_build)
    out = tmp_path / "study"
    r = st.run_study("frozen-teacher", str(cfg), out, seeds=[6, 7], episodes=2, log=tmp_path / "log.jsonl")
    assert [b[0] for b in built] == [f"{v}-seed{s}" for v in ("rgb-only", "rgbd", "trikd-frozen") for s in (6, 7)]
    for name, sets in built[4:]:
        seed = name[-1]
        assert f"loss.teacher_checkpoint={(out / f'rgbd-seed{seed}/run/last.pt').resolve()}" in sets
    assert list(r["paired"]) == ["rgbd - rgb-only", "trikd-frozen - rgb-only"] and "decision" not in r
    assert json.loads((out / "protocol.json").read_text())["variants"][2] == [
        "trikd-frozen",
        ["loss.teacher_checkpoint={rgbd-run}"],
    ]
    built.clear()
    with pytest.raises(StudyError, match=r"trikd-frozen seed 8 distils from the rgbd run of seed 8, and .*rgbd-seed8"):
        st.run_study("frozen-teacher", str(cfg), tmp_path / "s2", [8], 2, variants=["trikd-frozen"], log=tmp_path / "l")
    assert built == []
