import h5py
import numpy as np
import pytest

from monolift_train.dataset import DatasetError, Episode, read_dataset, write_dataset
from monolift_train.depth import COLORMAP, depth_to_heatmap
from monolift_train.heatmaps import write_heatmaps
from monolift_train.synth import make_dataset
from monolift_train.windows import Windows


def _episode(t=5, size=8, task="t", seed=0):
    g = np.random.default_rng(seed)
    return Episode(
        task=task,
        instruction=f"do {task}",
        rgb=g.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
        actions=g.standard_normal((t, 4)).astype(np.float32),
        depth=g.uniform(0.5, 2.0, (t, size, size)).astype(np.float32),
        proprio=g.standard_normal((t, 4)).astype(np.float32),
    )


def test_hdf5_round_trip(tmp_path):
    eps = [_episode(5, task="a", seed=1), _episode(7, task="b", seed=2)]
    p = tmp_path / "d.hdf5"
    write_dataset(p, eps, "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    with h5py.File(p) as f:  # the robomimic / LIBERO layout
        assert f["data/demo_1/obs/cam_rgb"].shape == (7, 8, 8, 3)
        assert f["data/demo_0/actions"].shape == (5, 4)
        assert f["data/demo_0"].attrs["language_instruction"] == "do a"
    d = read_dataset(p, "cam")
    assert d.demo_names == ["demo_0", "demo_1"] and d.tasks == ["a", "b"]
    np.testing.assert_array_equal(d.rgb, np.concatenate([e.rgb for e in eps]))
    np.testing.assert_array_equal(d.actions, np.concatenate([e.actions for e in eps]))
    all_a = np.concatenate([e.actions for e in eps]).astype(np.float64)
    np.testing.assert_allclose(d.action_mean, all_a.mean(0), rtol=1e-5)
    np.testing.assert_allclose(d.action_std, all_a.std(0), rtol=1e-5)
    assert read_dataset(p, "cam", tasks=["b"]).tasks == ["b"]


def test_same_seed_same_bytes_across_a_clock_second(tmp_path):
    # Regression: h5py groups record modification times (1 s resolution), so two writes of
    # the same data differed whenever they straddled a second.
    import time

    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    make_dataset(a, 16, 2, 6, seed=3, camera="cam")
    time.sleep(1.1)
    make_dataset(b, 16, 2, 6, seed=3, camera="cam")
    assert a.read_bytes() == b.read_bytes()


def test_windows_pad_by_repeating_the_first_frame(tmp_path):
    p = tmp_path / "d.hdf5"
    write_dataset(p, [_episode(5)], "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    d = read_dataset(p, "cam")
    w = Windows(d, history=3, embeddings={"do t": np.ones(384, np.float32)})
    assert w.frame_indices(np.array([0, 1, 4])).tolist() == [[0, 0, 0], [0, 0, 1], [2, 3, 4]]
    rgb, _, instr, target = w.batch(np.array([1]), need_heatmap=False)
    np.testing.assert_array_equal(rgb[0, 0], d.rgb[0])
    np.testing.assert_array_equal(rgb[0, 2], d.rgb[1])
    np.testing.assert_allclose(target[0], (d.actions[1] - d.action_mean) / d.action_std, rtol=1e-6)


def test_heatmap_on_a_known_ramp():
    # depth 1, 2, 4 m -> inverse 1, .5, .25 -> normalised 1, 1/3, 0 -> LUT 255, 85, 0
    depth = np.array([[[1.0, 2.0, 4.0]]], np.float32)
    heat = depth_to_heatmap(depth)
    assert heat.shape == (1, 1, 3, 3) and heat.dtype == np.uint8
    np.testing.assert_array_equal(heat[0, 0], COLORMAP[[255, 85, 0]])
    # The LUT is the Turbo polynomial: hand-evaluated at x = 0 and x = 1.
    assert COLORMAP[0].tolist() == [35, 23, 27]
    assert COLORMAP[255].tolist() == [144, 13, 0]
    # A constant frame has no relative depth: it maps to index 0.
    assert (depth_to_heatmap(np.full((1, 2, 2), 3.0)) == COLORMAP[0]).all()


def test_heatmap_on_a_fixed_range():
    # [near, far] = [0.5, 2] m: inverse depth 2 .. 0.5 maps to 1 .. 0. Depth 0.25 and 0.5 ->
    # 1 (clipped), 1 m -> (1 - 0.5) / 1.5 = 1/3 -> 85, 2 and 4 m -> 0, no return (0) -> 1.
    depth = np.array([[[0.25, 0.5, 1.0, 2.0, 4.0, 0.0]]], np.float32)
    heat = depth_to_heatmap(depth, [0.5, 2.0])
    np.testing.assert_array_equal(heat[0, 0], COLORMAP[[255, 255, 85, 0, 0, 255]])
    # A pixel's colour is its own depth's: bringing one pixel near leaves the others as they
    # were, where the per-frame min-max recolours them all.
    g = np.random.default_rng(0)
    frame = g.uniform(1.0, 1.8, (1, 8, 8)).astype(np.float32)
    near = frame.copy()
    near[0, 0, 0] = 0.3
    for r, same in [([0.5, 2.0], True), (None, False)]:
        a, b = depth_to_heatmap(frame, r), depth_to_heatmap(near, r)
        assert (a[0, 1:] == b[0, 1:]).all() == same, r
    with pytest.raises(ValueError, match="0 < near < far"):
        depth_to_heatmap(frame, [2.0, 1.0])


def test_heatmap_stage_rewrites_on_another_range_and_training_reads_only_its_own(tmp_path):
    p = tmp_path / "d.hdf5"
    write_dataset(p, [_episode(4)], "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    depth = _episode(4).depth
    assert write_heatmaps(p, "cam") == 1
    assert write_heatmaps(p, "cam", depth_range=[0.5, 2.0]) == 1  # another range: made again
    assert write_heatmaps(p, "cam", depth_range=[0.5, 2.0]) == 0
    with h5py.File(p) as f:
        assert f["data/demo_0/obs/cam_heatmap"].attrs["range"].tolist() == [0.5, 2.0]
    d = read_dataset(p, "cam", need_heatmap=True, heatmap_source="sim", heatmap_range=[0.5, 2.0])
    np.testing.assert_array_equal(d.heatmap, depth_to_heatmap(depth, [0.5, 2.0]))
    assert not np.array_equal(d.heatmap, depth_to_heatmap(depth))
    with pytest.raises(DatasetError, match=r"made with the fixed range \[0.5, 2.0\] m, the config asks for per-frame"):
        read_dataset(p, "cam", need_heatmap=True, heatmap_source="sim")
    assert write_heatmaps(p, "cam") == 1  # back to per-frame: the attribute goes too
    with h5py.File(p) as f:
        assert "range" not in f["data/demo_0/obs/cam_heatmap"].attrs
    with pytest.raises(DatasetError, match="per-frame min-max, the config asks for the fixed range"):
        read_dataset(p, "cam", need_heatmap=True, heatmap_source="sim", heatmap_range=[0.5, 2.0])
    with pytest.raises(DatasetError, match="needs metric depth"):
        write_heatmaps(p, "cam", source="depth-anything-v2:/w", depth_range=[0.5, 2.0])


def test_range_report_on_hand_computed_depth(tmp_path):
    from monolift_train.heatmaps import levels_per_cm, range_report

    # 1 cm at 1.5 m on [1, 2] m: 255 * 0.01 / 1.5^2 / (1/1 - 1/2) = 2.2667 levels
    assert abs(float(levels_per_cm(1.5, 1.0, 2.0)) - 2.55 / 2.25 / 0.5) < 1e-12
    # Every frame: 1 m, one pixel at 0.5 m and one at 2 m. Of 256 pixels p1 and p99 fall on
    # those (4 each); each frame spans [0.5, 2]: at 1 m, 2.55 / 1.5 = 1.7 levels.
    ep = _episode(4)
    ep.depth[:] = 1.0
    ep.depth[:, 0, 0], ep.depth[:, 0, 1] = 0.5, 2.0
    p = tmp_path / "d.hdf5"
    write_dataset(p, [ep], "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    r = range_report(p, "cam", [0.8, 1.6])
    assert r["frames"] == 4
    rows = {row["percentile"]: row for row in r["rows"]}
    assert (rows[1]["depth_m"], rows[50]["depth_m"], rows[99]["depth_m"]) == (0.5, 1.0, 2.0)
    assert abs(rows[50]["per_frame"] - 1.7) < 1e-9
    # On [0.8, 1.6] at 1 m: 2.55 / (1.25 - 0.625) = 4.08; 0.5 and 2 m lie outside: 0 levels.
    assert abs(rows[50]["range"] - 4.08) < 1e-9 and rows[1]["range"] == 0.0 == rows[99]["range"]
    assert r["clipped_near"] == r["clipped_far"] == 1 / 64
    # Frames that move their near point: per-frame spans differ, the fixed range's do not.
    ep.depth[2:, 0, 0] = 0.25
    write_dataset(p, [ep], "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    rows = {row["percentile"]: row for row in range_report(p, "cam")["rows"]}
    assert abs(rows[50]["per_frame"] - (1.7 + 2.55 / 3.5) / 2) < 1e-9  # spans [0.5, 2] and [0.25, 2]


def test_heatmap_stage_is_cached(tmp_path):
    p = tmp_path / "d.hdf5"
    write_dataset(p, [_episode(4)], "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    assert write_heatmaps(p, "cam") == 1
    assert write_heatmaps(p, "cam") == 0  # already there: nothing recomputed
    d = read_dataset(p, "cam", need_heatmap=True)
    np.testing.assert_array_equal(d.heatmap, depth_to_heatmap(_episode(4).depth))


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(DatasetError, match="dataset not found"):
        read_dataset(tmp_path / "none.hdf5", "cam")
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not hdf5 at all")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        read_dataset(bad, "cam")


def test_truncated_file_names_the_file(tmp_path):
    p = tmp_path / "d.hdf5"
    write_dataset(
        p,
        [_episode(30, size=32, seed=s) for s in range(3)],
        "cam",
        env="test",
        action_low=-np.ones(4),
        action_high=np.ones(4),
    )
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as e:
        read_dataset(p, "cam")
    assert str(p) in str(e.value)


def test_length_mismatch_and_missing_stream(tmp_path):
    p = tmp_path / "d.hdf5"
    write_dataset(p, [_episode(4)], "cam", env="test", action_low=-np.ones(4), action_high=np.ones(4))
    with h5py.File(p, "r+") as f:
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = np.zeros((3, 4), np.float32)
    with pytest.raises(DatasetError, match="demo_0: actions .* differ in length"):
        read_dataset(p, "cam")
    with pytest.raises(DatasetError, match="no obs/other_rgb"):
        read_dataset(p, "other")
    with pytest.raises(DatasetError, match="frames but actions"):
        write_dataset(
            tmp_path / "x.hdf5",
            [Episode("t", "i", np.zeros((3, 2, 2, 3), np.uint8), np.zeros((4, 4), np.float32))],
            "cam",
            env="t",
            action_low=-np.ones(4),
            action_high=np.ones(4),
        )


def test_libero_style_instruction(tmp_path):
    # LIBERO keeps the instruction in data.attrs["problem_info"] and names streams agentview_rgb.
    p = tmp_path / "libero.hdf5"
    with h5py.File(p, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = '{"language_instruction": "put the mug on the plate"}'
        g = data.create_group("demo_0")
        g["actions"] = np.zeros((3, 7), np.float32)
        g.create_group("obs")["agentview_rgb"] = np.zeros((3, 4, 4, 3), np.uint8)
    d = read_dataset(p, "agentview")
    assert d.instructions == ["put the mug on the plate"] and d.action_dim == 7
