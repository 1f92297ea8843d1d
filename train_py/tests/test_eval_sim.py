"""The closed-loop evaluator on a real (tiny) compiled artifact in Meta-World: results,
resume, a runtime that dies mid-episode, and its bad inputs. Simulator tests: run in
their own interpreter (scripts/test.sh), like test_collect.py."""

import json
import shutil
import subprocess

import pytest

from monolift_train.config import from_dict
from monolift_train.evaluate import EvalError, evaluate
from monolift_train.provenance import git_state, sha256_file
from monolift_train.study import StudyError

from conftest import PYTHON, REPO, tiny_dict, write_toml

TASK = "button-press-topdown-v3"
COMPILER = REPO / "target/release/monolift-compile"
RUNTIME = REPO / "target/release/monolift-run"


def cli(*args):
    r = subprocess.run([PYTHON, "-m", "monolift_train", *args], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One collected demo, two training steps, export, package: a 16x16 artifact whose
    instruction table holds the task's instruction."""
    if not (COMPILER.exists() and RUNTIME.exists()):
        pytest.fail("needs the release binaries: cargo build --release -p monolift-converter -p monolift-runtime")
    tmp = tmp_path_factory.mktemp("eval")
    d = tiny_dict(
        tmp,
        data={"synthetic": False, "tasks": [TASK], "demos_per_task": 1, "max_episode_steps": 150},
        train={"steps": 2, "checkpoint_every": 2},
    )
    cfg_path = write_toml(tmp / "tiny.toml", d)
    cli("data", "--config", str(cfg_path))
    cli("train", "--config", str(cfg_path))
    cli("export", "--config", str(cfg_path), "--checkpoint", str(tmp / "run/last.pt"), "--out", str(tmp / "exp"))
    r = subprocess.run(
        [str(COMPILER), "package", str(tmp / "exp/joint.onnx"), "-o", str(tmp / "artifact")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    # Episodes of 8 steps: enough to exercise the loop, short enough for a test.
    return from_dict(d, str(cfg_path)).replace(data={"max_episode_steps": 8}), tmp / "artifact", tmp


def test_results_per_task_difficulty_and_average_with_intervals(built):
    cfg, art, tmp = built
    out = tmp / "res"
    r = evaluate(art, cfg, out, episodes=2, workers=2)
    t = r["per_task"][TASK]
    assert t["episodes"] == 2 and t["difficulty"] == "easy" and 0 <= t["rate"] <= 1
    lo, hi = t["ci95"]
    assert 0 <= lo <= t["rate"] <= hi <= 1 and hi - lo > 0.3  # two episodes: a wide interval
    assert r["per_difficulty"]["easy"]["episodes"] == 2 and r["average"]["episodes"] == 2
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(x["episode"] for x in rows) == [0, 1]
    assert all(x["artifact_sha256"] and x["error"] is None and 1 <= x["steps"] <= 8 for x in rows)
    for f in ("results.json", "results.md", "success.png", f"strips/{TASK}.png"):
        assert (out / f).stat().st_size > 0, f
    # Resume: the two finished episodes are kept, only the third runs.
    r = evaluate(art, cfg, out, episodes=3, workers=1)
    assert r["per_task"][TASK]["episodes"] == 3
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3


def test_a_runtime_that_dies_mid_episode_keeps_the_finished_ones(built, tmp_path):
    cfg, art, tmp = built
    out = tmp_path / "res"
    evaluate(art, cfg, out, episodes=1, workers=1)
    # A runtime that answers two frames and then dies.
    fake = tmp_path / "dying-run"
    fake.write_text(f"#!/bin/sh\n{RUNTIME} \"$@\" --max-steps 2\necho 'simulated crash' >&2\nexit 3\n")
    fake.chmod(0o755)
    with pytest.raises(EvalError, match=r"(?s)died at step 2.*simulated crash.*finished episodes are in"):
        evaluate(art, cfg, out, episodes=2, workers=1, runtime=str(fake))
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert [x["error"] is None for x in sorted(rows, key=lambda x: x["episode"])] == [True, False]
    res = json.loads((out / "results.json").read_text())
    assert res["per_task"][TASK]["episodes"] == 1, "the failed episode is not counted"
    # The failed episode runs again on the next call (with a working runtime).
    r = evaluate(art, cfg, out, episodes=2, workers=1)
    assert r["per_task"][TASK]["episodes"] == 2


def test_bad_inputs(built, tmp_path):
    cfg, art, _ = built
    other = cfg.replace(model={"image_size": 32})
    with pytest.raises(EvalError, match="takes 16x16 frames but the config renders 32x32"):
        evaluate(art, other, tmp_path / "a", episodes=1)
    with pytest.raises(Exception, match="no-such-task"):
        evaluate(art, cfg.replace(data={"tasks": ["no-such-task-v3"]}), tmp_path / "b", episodes=1)
    bad = tmp_path / "art"
    shutil.copytree(art, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["action"]["dim"] = 3
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(EvalError, match="3-d actions; Meta-World takes 4"):
        evaluate(bad, cfg, tmp_path / "c", episodes=1)
    with pytest.raises(EvalError, match="monolift-run not built"):
        evaluate(art, cfg, tmp_path / "d", episodes=1, runtime=str(tmp_path / "nothing"))


def test_ablation_study_trains_compiles_and_evaluates_each_variant_and_seed(built, tmp_path):
    from monolift_train.study import run_study

    cfg, _, tmp = built
    log = tmp_path / "log.jsonl"
    # allow_mixed: a developer's tree may be dirty; what the runs recorded is checked below
    r = run_study(
        "ablation",
        cfg.source,
        tmp_path / "study",
        seeds=[0, 1],
        episodes=1,
        variants=["trikd", "rgb-only", "joint"],
        log=log,
        allow_mixed=True,
    )
    assert [(x["variant"], x["seed"]) for x in r["runs"]] == [
        (v, s) for v in ("trikd", "rgb-only", "joint") for s in (0, 1)
    ]
    assert all("data.seed=0" in x["sets"] for x in r["runs"]), "the same demonstrations for every run"
    here = git_state()
    for x in r["runs"]:
        assert x["commit"] == here["commit"] and x["clean"] == here["clean"]
        assert x["checkpoint_sha256"] == sha256_file(tmp_path / f"study/{x['variant']}-seed{x['seed']}/run/last.pt")
        assert len(x["outcomes"]) == 1 and len(x["outcomes"][0]) == 1  # one task, one episode
    assert list(r["paired"]) == ["trikd - rgb-only", "joint - rgb-only", "trikd - joint"]
    assert r["provenance"]["mixed"] == (not here["clean"])
    for v in ("trikd", "rgb-only", "joint"):
        m = json.loads((tmp_path / f"study/{v}-seed1/artifact/manifest.json").read_text())
        assert m["provenance"]["variant"] == {"joint": "trikd"}.get(v, v)  # joint: TriKD with no distillation
        s = r["summary"][v]
        assert s["episodes"] == 2 and len(s["seed_rates"]) == 2 and 0 <= s["ci95"][0] <= s["pooled"] <= s["ci95"][1]
    # The two seeds trained different networks from the same data.
    a, b = (json.loads((tmp_path / f"study/trikd-seed{k}/artifact/manifest.json").read_text()) for k in (0, 1))
    assert a["files"]["student.onnx"]["sha256"] != b["files"]["student.onnx"]["sha256"]
    for f in ("study.json", "study.md", "study.png"):
        assert (tmp_path / "study" / f).stat().st_size > 0
    row = json.loads(log.read_text().splitlines()[-1])
    assert row["study"] == "ablation" and row["config_sha256"] == r["config_sha256"] and row["git_commit"]
    assert [x["artifact_sha256"] for x in row["runs"]] == [x["artifact_sha256"] for x in r["runs"]]
    # the joint control trains the teacher beside the student with no distillation term
    with open(tmp_path / "study/joint-seed0/run/metrics.csv") as f:
        cols = f.readline().strip().split(",")
    assert "actor_teacher" in cols and not {"spatial", "temporal", "action"} & set(cols)
    # a resumed study with another protocol is refused, naming the change
    with pytest.raises(StudyError, match=r"seeds: \[0, 1\] -> \[0\]"):
        run_study(
            "ablation",
            cfg.source,
            tmp_path / "study",
            seeds=[0],
            episodes=1,
            variants=["trikd", "rgb-only", "joint"],
            log=log,
            allow_mixed=True,
        )
    assert "MonoLift (TriKD)" in (tmp_path / "study/study.md").read_text()


def test_the_rgbd_study_deploys_the_baseline_on_simulator_depth(built, tmp_path):
    """`study rgbd`: the RGB+Depth variant builds into an rgbd-sensor artifact and the
    evaluator sends the simulator's depth with each frame (monolift-run refuses a frame
    without one, so every episode running to its end shows the depth arrived)."""
    from monolift_train.study import run_study

    cfg, _, _ = built
    r = run_study(
        "rgbd",
        cfg.source,
        tmp_path / "study",
        seeds=[0],
        episodes=2,
        variants=["rgbd"],
        log=tmp_path / "log.jsonl",
        allow_mixed=True,
    )
    m = json.loads((tmp_path / "study/rgbd-seed0/artifact/manifest.json").read_text())
    assert m["target"] == "rgbd-sensor" and m["tensors"]["depth"] == "depth"
    rows = [json.loads(x) for x in (tmp_path / "study/rgbd-seed0/eval/episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(x["error"] is None and x["steps"] > 1 for x in rows)
    assert r["summary"]["rgbd"]["episodes"] == 2
    assert "RGB+Depth (depth at inference)" in (tmp_path / "study/study.md").read_text()


def test_frames_with_depth_use_the_documented_framing():
    import numpy as np

    from monolift_train.evaluate import _frame_bytes

    rgb = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    depth = np.array([[0.5, 1.0, 0.0], [2.0, 0.25, 3.5]], np.float32)
    b = _frame_bytes(rgb, depth)
    assert b[:4] == b"MLD1" and int.from_bytes(b[4:8], "little") == 3 and int.from_bytes(b[8:12], "little") == 2
    assert b[12:30] == rgb.tobytes() and len(b) == 12 + 18 + 24
    np.testing.assert_array_equal(np.frombuffer(b[30:], "<f4").reshape(2, 3), depth)
    assert _frame_bytes(rgb)[:4] == b"MLF1" and len(_frame_bytes(rgb)) == 30


def test_the_depth_quality_study_trains_on_estimated_heatmaps_where_weights_exist(built, tmp_path, monkeypatch):
    """`study depth-quality` with local weights for one variant only (a tiny random Depth
    Anything V2 as `vits`): simulator depth and that variant run, the other two are listed
    as not run; the estimator's heatmaps change what the student learns."""
    import h5py

    from monolift_train.study import run_study

    # Written by another interpreter: importing transformers' model code into this one, which
    # already holds MuJoCo's EGL context, crashed it (segfault in torch's lazy CUDA probing).
    tiny = f"""
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                  patch_size=14, image_size=28, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
da = DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                         head_hidden_size=8, depth_estimation_type="relative", reassemble_hidden_size=32)
DepthAnythingForDepthEstimation(da).save_pretrained({str(tmp_path / "weights/vits")!r})
"""
    r = subprocess.run([PYTHON, "-c", tiny], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    monkeypatch.setenv("MONOLIFT_DA_SIZE", "28")  # the tiny model's input side (inherited by the stages)
    cfg, _, _ = built
    r = run_study(
        "depth-quality",
        cfg.source,
        tmp_path / "study",
        seeds=[0],
        episodes=1,
        log=tmp_path / "log.jsonl",
        depth_weights=tmp_path / "weights",
        allow_mixed=True,
    )
    assert [x["variant"] for x in r["runs"]] == ["depth-sim", "depth-vits"]
    assert set(r["skipped"]) == {"depth-vitb", "depth-vitl"}
    md = (tmp_path / "study/study.md").read_text()
    assert "Depth Anything V2 vitb | not run: no local weights at" in md
    with h5py.File(cfg.data.path) as f:  # the last variant's heatmaps are the estimator's
        demo = next(iter(f["data"].values()))
        assert demo["obs"][cfg.data.camera + "_heatmap"].attrs["source"].startswith("depth-anything-v2:")
    a, b = (
        json.loads((tmp_path / f"study/depth-{v}-seed0/artifact/manifest.json").read_text()) for v in ("sim", "vits")
    )
    assert a["files"]["student.onnx"]["sha256"] != b["files"]["student.onnx"]["sha256"]


def test_goal_check_finds_what_shows_each_goal():
    from monolift_train.goals import goal_check

    push = goal_check("push-v3", "corner2", 64, variations=4)
    assert push["verdict"] == "shown" and push["goal_spread_m"] > 0.05 and push["carriers"]["site:goal"] >= 1
    assert goal_check("hammer-v3", "corner2", 64, variations=3)["verdict"] == "fixed"
    basket = goal_check("basketball-v3", "corner2", 64, variations=4)
    assert basket["verdict"] == "shown" and basket["carriers"]["body:basket_goal"] > 5, basket
    # a marker too small to count at this size (here: a threshold no carrier meets) is hidden
    assert goal_check("push-v3", "corner2", 64, variations=2, min_pixels=10**6)["verdict"] == "hidden"
