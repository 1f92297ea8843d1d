import os
import subprocess

import h5py
import numpy as np
import pytest

from monolift_train import collect as collect_mod
from monolift_train.collect import collect, rollout
from monolift_train.dataset import read_dataset

from conftest import PYTHON, REPO, write_toml


def assert_same_file(a, b):
    if a.read_bytes() == b.read_bytes():
        return
    diffs = []
    with h5py.File(a) as fa, h5py.File(b) as fb:

        def visit(name, o):
            if isinstance(o, h5py.Dataset):
                p = fb[name]
                if (
                    not np.array_equal(o[()], p[()])
                    or o.dtype != p.dtype
                    or o.chunks != p.chunks
                    or o.id.get_storage_size() != p.id.get_storage_size()
                ):
                    diffs.append(
                        (name, o.dtype, p.dtype, o.chunks, p.chunks, o.id.get_storage_size(), p.id.get_storage_size())
                    )
            for k in o.attrs:
                if str(o.attrs[k]) != str(fb[name].attrs.get(k)):
                    diffs.append((name, k, o.attrs[k], fb[name].attrs.get(k)))

        fa.visititems(visit)
        attrs = [k for k in fa["data"].attrs if str(fa["data"].attrs[k]) != str(fb["data"].attrs.get(k))]
    raise AssertionError(
        f"files differ: datasets {diffs}, data attrs {attrs}, sizes {a.stat().st_size} {b.stat().st_size}"
    )


@pytest.mark.parametrize("task", ["reach-v3", "button-press-topdown-v3"])
def test_scripted_expert_succeeds_on_easy_tasks(task):
    wins = [rollout(task, 0, k, "corner2", 32, 500, record=False)[0] for k in range(3)]
    assert all(wins), wins


def test_collection_is_deterministic_and_complete(tmp_path):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    collect(["reach-v3"], 2, 5, a, "corner2", 32, 500, workers=2)
    collect(["reach-v3"], 2, 5, b, "corner2", 32, 500, workers=1)
    assert_same_file(a, b)
    d = read_dataset(a, "corner2")
    assert d.tasks == ["reach-v3", "reach-v3"]
    assert d.instructions[0] == "reach the goal position"
    with h5py.File(a) as f:
        g = f["data/demo_0"]
        t = g.attrs["num_samples"]
        assert g["obs/corner2_rgb"].shape == (t, 32, 32, 3)
        assert g["obs/corner2_depth"].shape == (t, 32, 32)
        assert g["obs/proprio"].shape == (t, 4)
        assert g["actions"].shape == (t, 4) and np.abs(g["actions"][()]).max() <= 1.0
        depth = g["obs/corner2_depth"][()]
        assert 0.1 < depth.min() < depth.max()  # metres, a real scene
        assert "expert_stats" in f["data"].attrs
    assert not (tmp_path / "a.hdf5.parts").exists()
    # The same collection again keeps the file (no recollection, same bytes, same stats);
    # other arguments collect afresh, and the collection that was there is kept beside it
    # and comes back, untouched, when its arguments are asked for again.
    before = a.stat().st_mtime_ns
    stats = collect(["reach-v3"], 2, 5, a, "corner2", 32, 500, workers=1)
    assert a.stat().st_mtime_ns == before and stats["reach-v3"]["demos"] == 2
    collect(["reach-v3"], 1, 5, a, "corner2", 32, 500, workers=1)
    assert len(read_dataset(a, "corner2").tasks) == 1
    (aside,) = tmp_path.glob("a.collect-*.hdf5")
    assert_same_file(aside, b)
    stats = collect(["reach-v3"], 2, 5, a, "corner2", 32, 500, workers=1)
    assert a.stat().st_mtime_ns == before and stats["reach-v3"]["demos"] == 2
    assert_same_file(a, b)
    assert len(list(tmp_path.glob("a.collect-*.hdf5"))) == 1  # the 1-demo one waits there now


def test_a_file_that_is_not_this_collection_is_moved_aside_never_overwritten(tmp_path, capsys):
    out = tmp_path / "data.hdf5"
    with h5py.File(out, "w") as f:  # a user's own file at the config's data.path
        f["mine"] = np.arange(5)
    mine = out.read_bytes()
    collect(["reach-v3"], 1, 3, out, "corner2", 32, 500, workers=1)
    (replaced,) = tmp_path.glob("data.replaced-*.hdf5")
    assert replaced.read_bytes() == mine and len(read_dataset(out, "corner2").tasks) == 1
    assert f"held a file that is not one: kept as {replaced.name}" in capsys.readouterr().err
    # another seed: the seed 3 collection waits beside it, named in the message
    collect(["reach-v3"], 1, 4, out, "corner2", 32, 500, workers=1)
    (aside,) = tmp_path.glob("data.collect-*.hdf5")
    assert f"held another collection (seed 3, not 4): kept as {aside.name}" in capsys.readouterr().err
    with h5py.File(aside) as f:
        assert f["data"].attrs["collect_seed"] == 3
    collect(["reach-v3"], 1, 3, out, "corner2", 32, 500, workers=1)
    assert f"{aside.name} holds this collection: moved back to {out}" in capsys.readouterr().err
    with h5py.File(out) as f:
        assert f["data"].attrs["collect_seed"] == 3
    assert replaced.read_bytes() == mine  # still there, still the user's


def test_interrupted_collection_resumes_to_the_same_file(tmp_path, monkeypatch):
    ref = tmp_path / "ref.hdf5"
    collect(["reach-v3"], 3, 1, ref, "corner2", 32, 500, workers=1)
    out = tmp_path / "out.hdf5"
    real_add = collect_mod.Shard.add
    calls = {"n": 0}

    def flaky(self, k, ok, ep):
        real_add(self, k, ok, ep)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(collect_mod.Shard, "add", flaky)
    with pytest.raises(KeyboardInterrupt):
        collect(["reach-v3"], 3, 1, out, "corner2", 32, 500, workers=1)
    (shard,) = (tmp_path / "out.hdf5.parts").glob("*/reach-v3.hdf5")  # this collection's own shards
    with h5py.File(shard) as f:  # the finished demos are readable
        assert len([k for k in f.keys() if k.startswith("attempt_")]) == 2
    monkeypatch.setattr(collect_mod.Shard, "add", real_add)
    collect(["reach-v3"], 3, 1, out, "corner2", 32, 500, workers=1)
    assert_same_file(out, ref)


def _cli(args, env=None):
    e = {**os.environ, "PYTHONPATH": str(REPO / "train_py"), **(env or {})}
    return subprocess.run([PYTHON, "-m", "monolift_train", *args], env=e, capture_output=True, text=True)


def test_unknown_task_lists_valid_ones(tmp_path):
    cfg = write_toml(tmp_path / "c.toml", {"data": {"path": str(tmp_path / "x.hdf5")}, "model": {"image_size": 32}})
    r = _cli(["collect", "--config", str(cfg), "--tasks", "fly-to-moon-v3", "--demos", "1"])
    assert r.returncode == 2
    assert "unknown Meta-World task(s) ['fly-to-moon-v3']" in r.stderr and "reach-v3" in r.stderr


def test_no_gl_backend_names_the_choices(tmp_path):
    cfg = write_toml(tmp_path / "c.toml", {"data": {"path": str(tmp_path / "x.hdf5")}, "model": {"image_size": 32}})
    r = _cli(["collect", "--config", str(cfg), "--tasks", "reach-v3", "--demos", "1"], env={"MUJOCO_GL": "nonsense"})
    assert r.returncode == 2, r.stderr[-2000:]
    assert "MUJOCO_GL" in r.stderr and "egl" in r.stderr and "osmesa" in r.stderr
    assert "Traceback" not in r.stderr
