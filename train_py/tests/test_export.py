import json
import os
import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from monolift_train import names
from monolift_train.config import from_dict
from monolift_train.depth import depth_to_heatmap
from monolift_train.export import ExportError, export
from monolift_train.train import train

from conftest import PYTHON, REPO, tiny_dict, write_toml


def _run(path, feeds):
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return dict(zip([o.name for o in s.get_outputs()], s.run(None, {i.name: feeds[i.name] for i in s.get_inputs()})))


def test_trained_export_matches_torch(tiny):
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 5})
    last = train(cfg)
    rep = export(cfg, tmp / "exp", checkpoint=last)
    model = onnx.load(rep["onnx"])
    assert [i.name for i in model.graph.input] == [names.RGB, names.DEPTH_HEATMAP, names.INSTRUCTION]
    assert [o.name for o in model.graph.output] == [
        *names.STUDENT_OUTPUTS,
        names.ENCODER_BOUNDARY,
        *names.TEACHER_OUTPUTS,
    ]
    assert len(model.functions) == 0
    rgb = model.graph.input[0].type.tensor_type
    assert rgb.elem_type == onnx.TensorProto.UINT8
    assert [d.dim_value or d.dim_param for d in rgb.shape.dim] == ["batch", 3, 16, 16, 3]
    golden = np.load(rep["golden"])
    got = _run(rep["onnx"], golden)
    for name in [*names.STUDENT_OUTPUTS, *names.TEACHER_OUTPUTS, names.ENCODER_BOUNDARY]:
        assert np.abs(got[name] - golden[name]).max() <= 1e-4, name
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta[names.META_HISTORY] == "3" and meta[names.META_IMAGE_SIZE] == "16,16"
    assert meta[names.META_ACTION_DIM] == "4" and meta[names.META_TRAIN_STEP] == "5"
    assert json.loads(meta[names.META_CONFIG])["model"]["d_model"] == 32
    assert len(json.loads(meta[names.META_ACTION_STD])) == 4
    table = json.loads(meta[names.META_INSTRUCTIONS])
    assert sorted(table) == ["reach the blue block", "reach the red block"]
    assert all(len(v) == 384 for v in table.values())


def test_student_outputs_do_not_depend_on_depth(tiny):
    cfg, tmp = tiny
    rep = export(cfg, tmp / "exp")  # fresh weights
    golden = dict(np.load(rep["golden"]))
    a = _run(rep["onnx"], golden)
    golden[names.DEPTH_HEATMAP] = 255 - golden[names.DEPTH_HEATMAP]
    b = _run(rep["onnx"], golden)
    np.testing.assert_array_equal(a[names.STUDENT_ACTION_MEAN], b[names.STUDENT_ACTION_MEAN])
    assert not np.allclose(a[names.TEACHER_ACTION_MEAN], b[names.TEACHER_ACTION_MEAN])


def test_batch_axis_is_dynamic(tiny):
    cfg, tmp = tiny
    rep = export(cfg, tmp / "exp")
    g = np.load(rep["golden"])
    one = {k: g[k][:1] for k in (names.RGB, names.DEPTH_HEATMAP, names.INSTRUCTION)}
    got = _run(rep["onnx"], one)
    np.testing.assert_allclose(got[names.STUDENT_ACTION_MEAN], g[names.STUDENT_ACTION_MEAN][:1], atol=1e-5)


@pytest.mark.parametrize(
    "variant,inputs,outputs",
    [
        ("rgb-only", [names.RGB, names.INSTRUCTION], [*names.STUDENT_OUTPUTS, names.ENCODER_BOUNDARY]),
        ("rgbd", [names.RGB, names.DEPTH_HEATMAP, names.INSTRUCTION], list(names.TEACHER_OUTPUTS)),
    ],
)
def test_variant_graphs(tmp_path, variant, inputs, outputs):
    cfg = from_dict(tiny_dict(tmp_path, loss={"variant": variant}))
    rep = export(cfg, tmp_path / "exp")
    m = onnx.load(rep["onnx"])
    assert [i.name for i in m.graph.input] == inputs
    assert [o.name for o in m.graph.output] == outputs
    g = np.load(rep["golden"])
    got = _run(rep["onnx"], g)
    for name in outputs:
        assert np.abs(got[name] - g[name]).max() <= 1e-4
    # A teacher's golden file carries sensor-like depth and its Python heatmaps, the
    # reference of an rgbd-sensor artifact; a student-only one does not.
    has_teacher = names.DEPTH_HEATMAP in inputs
    assert (names.SENSOR_DEPTH in g) == has_teacher and (names.GOLDEN_SENSOR_HEATMAP in g) == has_teacher
    if has_teacher:
        d, hm = g[names.SENSOR_DEPTH], g[names.GOLDEN_SENSOR_HEATMAP]
        assert d.dtype == np.float32 and d.shape == g[names.RGB].shape[:4]
        assert (d[0, 0] == 0).any() and d.max() < 3.0  # dropouts, metric range
        np.testing.assert_array_equal(hm, depth_to_heatmap(d))
        assert len(np.unique(hm[1].reshape(-1, 3), axis=0)) > 50  # a spread of colours, not a constant


def test_export_into_a_read_only_place_is_a_clear_error(tmp_path):
    cfg = from_dict(tiny_dict(tmp_path))
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(ExportError, match="cannot create the export directory"):
        export(cfg, blocker / "sub")
    cfg_path = write_toml(tmp_path / "c.toml", tiny_dict(tmp_path))
    env = {**os.environ, "PYTHONPATH": str(REPO / "train_py")}
    r = subprocess.run(
        [PYTHON, "-m", "monolift_train", "export", "--config", str(cfg_path), "--out", "/proc/monolift-export"],
        env=env,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "/proc/monolift-export" in r.stderr and "Traceback" not in r.stderr


def test_names_cli_lists_the_contract():
    env = {**os.environ, "PYTHONPATH": str(REPO / "train_py")}
    r = subprocess.run([PYTHON, "-m", "monolift_train", "names"], env=env, capture_output=True, text=True)
    d = json.loads(r.stdout)
    assert d["RGB"] == "rgb" and d["ENCODER_BOUNDARY"] == names.ENCODER_BOUNDARY


def test_the_cli_imports_only_what_a_command_needs_and_still_maps_bad_input_to_exit_2(tmp_path):
    """`names` and `synth` need neither torch nor onnx (seconds of start-up each); an error of a
    module a command imported is still bad input (exit 2), and others are not swallowed."""
    code = (
        "import sys\n"
        "from monolift_train.__main__ import main, is_bad_input\n"
        "assert main(['names']) == 0\n"
        "heavy = sorted(m for m in ('torch', 'onnx', 'onnxruntime', 'mujoco') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
        "from monolift_train.config import ConfigError\n"
        "assert is_bad_input(ConfigError('x')) and not is_bad_input(RuntimeError('x'))\n"
        f"assert main(['synth', '--config', {str(tmp_path / 'missing.toml')!r}, '--out', 'x.hdf5']) == 2\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO / "train_py")}
    r = subprocess.run([PYTHON, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr


def test_discrete_head_exports_and_matches_torch(tmp_path):
    # The RT-1-style head (transferability study): trains on the binned cross-entropy and
    # deploys under the same contract (mean = the most likely bin's centre), in onnxruntime
    # as in torch.
    from monolift_train.synth import make_dataset

    cfg = from_dict(
        tiny_dict(
            tmp_path, model={"head": "discrete", "action_bins": 16}, loss={"variant": "rgb-only"}, train={"steps": 5}
        )
    )
    make_dataset(
        cfg.data.path, cfg.model.image_size, cfg.data.synthetic_episodes, cfg.data.synthetic_steps, 0, cfg.data.camera
    )
    last = train(cfg)
    rep = export(cfg, tmp_path / "exp", checkpoint=last)
    golden = np.load(rep["golden"])
    got = _run(rep["onnx"], golden)
    for name in names.STUDENT_OUTPUTS:
        assert np.abs(got[name] - golden[name]).max() <= 1e-4, name
    import torch

    centres = torch.load(last, weights_only=False)["model"]["head.centres"].numpy()
    mean = golden[names.STUDENT_OUTPUTS[0]]
    assert all(np.isclose(mean[:, a, None], centres[a]).any(-1).all() for a in range(4))
