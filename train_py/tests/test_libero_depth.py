"""LIBERO-schema fixture and the Depth Anything V2 depth source (tiny random weights)."""

import json

import h5py
import numpy as np
import pytest

from monolift_train.dataset import DatasetError, read_dataset
from monolift_train.depth import COLORMAP
from monolift_train.heatmaps import write_heatmaps
from monolift_train.libero import import_libero


def write_libero_file(path, n_demos=2, t=6, size=16, instruction="put the red mug on the left plate"):
    """A small file in LIBERO-90's exact layout. Frames are stored bottom-up ("opengl");
    the upright frame has a white top row, so the stored one has it at the bottom."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_90", "domain_name": "robosuite", "language_instruction": instruction}
        )
        data.attrs["env_args"] = json.dumps(
            {
                "type": 1,
                "env_name": "Libero_Living_Room_Tabletop_Manipulation",
                "env_kwargs": {"camera_heights": size, "camera_widths": size},
            }
        )
        data.attrs["bddl_file_name"] = "libero_90/LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate.bddl"
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["num_demos"] = n_demos
        data.attrs["total"] = n_demos * t
        g = np.random.default_rng(0)
        for i in range(n_demos):
            d = data.create_group(f"demo_{i}")
            d.attrs["num_samples"] = t
            d.attrs["init_state"] = np.zeros(10)
            d["actions"] = g.uniform(-1, 1, (t, 7))  # float64, as LIBERO stores them
            d["dones"] = np.eye(1, t, t - 1, dtype=np.uint8)[0]
            d["rewards"] = np.eye(1, t, t - 1, dtype=np.uint8)[0]
            d["robot_states"] = g.standard_normal((t, 9))
            d["states"] = g.standard_normal((t, 47))
            obs = d.create_group("obs")
            upright = g.integers(0, 200, (t, size, size, 3), dtype=np.uint8)
            upright[:, 0] = 255
            obs["agentview_rgb"] = upright[:, ::-1]
            obs["eye_in_hand_rgb"] = upright
            for k, dim in (("ee_ori", 3), ("ee_pos", 3), ("ee_states", 6), ("gripper_states", 2), ("joint_states", 7)):
                obs[k] = g.standard_normal((t, dim))
    return path


def test_libero_file_opens_with_the_same_reader(tmp_path):
    p = write_libero_file(tmp_path / "LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate_demo.hdf5")
    d = read_dataset(p, "agentview")
    assert d.instructions == ["put the red mug on the left plate"] * 2
    assert d.action_dim == 7 and d.rgb.shape == (12, 16, 16, 3)
    assert (d.rgb[:, 0] == 255).all(), "frames are upright after reading"
    assert not (d.rgb[:, -1] == 255).all()
    out = tmp_path / "libero.hdf5"
    assert import_libero([p], out, size=8) == 2
    m = read_dataset(out, "agentview")
    assert m.tasks == ["LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate"] * 2
    assert m.rgb.shape == (12, 8, 8, 3)
    assert m.rgb[:, 0].mean() > m.rgb[:, -1].mean() + 20  # the bright row stays on top
    with pytest.raises(DatasetError, match="depth-anything-v2"):
        write_heatmaps(out, "agentview", "sim")


@pytest.fixture
def tiny_depth_anything(tmp_path):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    bb = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=28,
        out_indices=[1, 2, 3, 4],
        reshape_hidden_states=False,
    )
    cfg = DepthAnythingConfig(
        backbone_config=bb,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
        depth_estimation_type="relative",
        reassemble_hidden_size=32,
    )

    d = tmp_path / "da-tiny"
    DepthAnythingForDepthEstimation(cfg).save_pretrained(d)
    return d


def test_depth_anything_source_loads_local_weights_and_makes_heatmaps(tmp_path, tiny_depth_anything, monkeypatch):
    monkeypatch.setenv("MONOLIFT_DA_SIZE", "28")
    p = write_libero_file(tmp_path / "x_demo.hdf5", n_demos=1, t=3)
    n = write_heatmaps(p, "agentview", f"depth-anything-v2:{tiny_depth_anything}")
    assert n == 1
    d = read_dataset(p, "agentview", need_heatmap=True)
    assert d.heatmap.shape == d.rgb.shape and d.heatmap.dtype == np.uint8
    # Every pixel is a colormap entry; per-frame normalisation uses both ends of it.
    flat = d.heatmap.reshape(-1, 3)
    lut = {tuple(c) for c in COLORMAP.tolist()}
    assert all(tuple(c) in lut for c in flat[:: max(1, len(flat) // 500)].tolist())
    for frame in d.heatmap:
        colours = {tuple(c) for c in frame.reshape(-1, 3).tolist()}
        assert tuple(COLORMAP[0]) in colours and tuple(COLORMAP[255]) in colours
    # Cached: a second call writes nothing.
    assert write_heatmaps(p, "agentview", f"depth-anything-v2:{tiny_depth_anything}") == 0


def test_depth_anything_without_weights_is_a_clear_error(tmp_path):
    p = write_libero_file(tmp_path / "x_demo.hdf5", n_demos=1, t=2)
    with pytest.raises(DatasetError, match="no config.json .* never downloaded"):
        write_heatmaps(p, "agentview", f"depth-anything-v2:{tmp_path / 'missing'}")


def test_depth_export_records_variant_weights_and_parameters(tmp_path, tiny_depth_anything):
    import onnx

    from monolift_train import depth_estimator as de
    from monolift_train import names

    model = de.load(f"{de.PREFIX}{tiny_depth_anything}")
    p = de.export_onnx(model, tmp_path / "d.onnx", 28, variant="", weights=str(tiny_depth_anything))
    meta = {m.key: m.value for m in onnx.load(str(p)).metadata_props}
    assert meta[names.META_DEPTH_WEIGHTS] == str(tiny_depth_anything)
    assert meta[names.META_DEPTH_INPUT] == "28" and meta[names.META_DEPTH_VARIANT] == ""
    assert int(meta[names.META_DEPTH_ARCH_PARAMS]) == sum(q.numel() for q in model.parameters())
