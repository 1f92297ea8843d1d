"""The int8 stage's calibration windows and its refusals (the graphs themselves are tested
end to end through monolift-compile in tests/tests/quantize.rs)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from monolift_train import names
from monolift_train.dataset import read_dataset
from monolift_train.quantize import QuantizeError, _quantize_one, calibration_windows, quantize
from monolift_train.synth import make_dataset


def _manifest(data, size: int, history: int = 3) -> dict:
    demos = read_dataset(data, "corner2")
    table = {t: [0.5] * 4 for t in demos.unique_instructions()}
    return {"image": {"height": size, "width": size, "channels": 3}, "history": history, "instructions": table}


def test_calibration_and_check_windows_are_disjoint_seeded_and_padded_like_training(tmp_path):
    data = make_dataset(tmp_path / "d.hdf5", 16, 1, 6, seed=3, camera="corner2")
    m = _manifest(data, 16)
    demos = read_dataset(data, "corner2")
    rgb, instr, c_rgb, c_instr = calibration_windows(m, data, frames=10, seed=0, check=5)
    # ceil(10 / H) windows of H frames; the check windows come from the other positions
    assert rgb.shape == (4, 3, 16, 16, 3) and rgb.dtype == np.uint8
    assert c_rgb.shape == (5, 3, 16, 16, 3) and instr.shape == (4, 4) and c_instr.shape == (5, 4)

    # each window is frames t-2, t-1, t of one demo, the first frame repeated before the start;
    # find every window among the dataset's (demo, step) positions to check it, and its position
    def position(w):
        for d in range(len(demos.demo_names)):
            lo, hi = demos.offsets[d], demos.offsets[d + 1]
            for t in range(hi - lo):
                idx = [lo + max(t + k, 0) for k in (-2, -1, 0)]
                if np.array_equal(demos.rgb[idx], w):
                    return (d, t)
        raise AssertionError("a window that is not a training window")

    calib = {position(w) for w in rgb}
    check = {position(w) for w in c_rgb}
    assert len(calib) == 4 and len(check) == 5 and not calib & check
    again = calibration_windows(m, data, frames=10, seed=0, check=5)
    assert all(np.array_equal(a, b) for a, b in zip(again, (rgb, instr, c_rgb, c_instr)))
    other = calibration_windows(m, data, frames=10, seed=1, check=5)
    assert not np.array_equal(other[0], rgb)


def test_calibration_data_of_another_size_or_without_frames_or_check_windows_is_refused(tmp_path):
    data = make_dataset(tmp_path / "d.hdf5", 24, 1, 4, seed=0, camera="corner2")
    with pytest.raises(QuantizeError, match=r"calibration frames are 24x24 .* the artifact takes 16x16"):
        calibration_windows(_manifest(data, 16), data, frames=8, seed=0)
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group(names.DS_DATA).attrs[names.DS_ATTR_CAMERA] = "corner2"
    with pytest.raises(QuantizeError, match="no demos"):
        calibration_windows(_manifest(data, 24), empty, frames=8, seed=0)
    total = len(read_dataset(data, "corner2").rgb)  # one window per frame
    with pytest.raises(QuantizeError, match=f"{total} windows, too few for {total} check windows"):
        calibration_windows(_manifest(data, 24), data, frames=8, seed=0, check=total)
    # a budget larger than the file: every window but the check ones, none of them twice
    rgb, _, c_rgb, _ = calibration_windows(_manifest(data, 24), data, frames=3 * total, seed=0, check=4)
    assert (len(rgb), len(c_rgb)) == (total - 4, 4)
    flat = np.concatenate([rgb, c_rgb]).reshape(total, -1)
    assert len(np.unique(flat, axis=0)) == total
    with pytest.raises(QuantizeError, match="--frames must be at least 1"):
        calibration_windows(_manifest(data, 24), data, frames=0, seed=0)


def test_quantize_refuses_what_it_cannot_make_before_reading_any_graph(tmp_path):
    data = make_dataset(tmp_path / "d.hdf5", 16, 1, 4, seed=0, camera="corner2")
    art = tmp_path / "art"
    art.mkdir()
    (art / "manifest.json").write_text('{"target": "rgbd-sensor"}')
    with pytest.raises(QuantizeError, match="only student artifacts"):
        quantize(art, data, tmp_path / "out")
    (art / "manifest.json").write_text('{"target": "student", "precision": "int8"}')
    with pytest.raises(QuantizeError, match="already int8"):
        quantize(art, data, tmp_path / "out")
    with pytest.raises(QuantizeError, match="method must be one of"):
        quantize(art, data, tmp_path / "out", method="mse")
    with pytest.raises(QuantizeError, match="backends must be among"):
        quantize(art, data, tmp_path / "out", backends=("tensorrt",))
    with pytest.raises(QuantizeError, match="ort weight bits must be one of"):
        quantize(art, data, tmp_path / "out", ort_weight_bits=6)
    with pytest.raises(QuantizeError, match="ort activations must be s8 or u8"):
        quantize(art, data, tmp_path / "out", ort_activations="u16")


def test_bf16_calibrates_nothing_and_writes_only_the_check_windows(tmp_path):
    import json

    data = make_dataset(tmp_path / "d.hdf5", 16, 1, 6, seed=3, camera="corner2")
    m = _manifest(data, 16) | {"target": "student", "tensors": {"rgb": "rgb", "instruction": "instr"}}
    art = tmp_path / "art"
    art.mkdir()
    (art / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(QuantizeError, match="precision must be int8 or bf16"):
        quantize(art, data, tmp_path / "x", precision="fp16")
    out = tmp_path / "out"
    r = quantize(art, data, out, frames=10, backends=("tract",), check_windows=5, precision="bf16")
    assert r["calibration"] is None and r["graphs"] == {} and r["check"] == {"file": "check.npz", "windows": 5}
    assert sorted(x.name for x in out.iterdir()) == ["check.npz", "quantize.json"]
    assert json.loads((out / "quantize.json").read_text()) == r
    # the same check windows an int8 quantisation of the same budget and seed is verified on
    _, _, c_rgb, c_instr = calibration_windows(m, data, frames=10, seed=0, check=5)
    got = np.load(out / "check.npz")
    assert np.array_equal(got["rgb"], c_rgb) and np.array_equal(got["instr"], c_instr)


def _input_scale(path) -> float:
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    (q,) = [n for n in m.graph.node if n.op_type == "QuantizeLinear" and n.input[0] == "x"]
    return float(init[q.input[1]])


def _outlier_model(tmp_path):
    """A MatMul on x (1, 64), and 200 calibration inputs of N(0, 1) with one value at 200."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((64, 8)).astype(np.float32), "w")
    g = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"])],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 64])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8])],
        [w],
    )
    src = tmp_path / "m.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(src))
    x = rng.standard_normal((200, 1, 64)).astype(np.float32)
    x[17, 0, 5] = 200.0  # one value in 12,800, 50 sigma out
    return src, x, [{"x": x[i]} for i in range(len(x))]


def test_entropy_calibration_clips_an_outlier_that_minmax_keeps(tmp_path):
    # onnxruntime's quantize_static gives its entropy calibrator 128 bins for 128 quantised
    # bins: one candidate threshold, the whole range, i.e. min-max. Ours must search.
    src, x, feeds = _outlier_model(tmp_path)
    scale = {}
    for method in ("minmax", "entropy"):
        dst = tmp_path / f"{method}.onnx"
        _quantize_one(src, dst, feeds, "ort", method, 99.99, 7)
        scale[method] = _input_scale(dst)
    # min-max, asymmetric int8: the range [min(x, 0), max(x)] over 255 steps
    assert scale["minmax"] == pytest.approx((200.0 - min(float(x.min()), 0.0)) / 255, rel=1e-5)
    # entropy clips the outlier yet keeps the bulk (+-4 sigma). Its candidate thresholds step
    # by one histogram bin (range / 2048) from 256 bins (ENTROPY_QUANTIZED_BINS) up, so here
    # the smallest is about 200 / 8 = 25: it cannot clip tighter than that.
    assert 8.0 / 255 < scale["entropy"] < scale["minmax"] / 2


def test_percentile_calibration_is_onnxruntimes_in_one_chunk_and_close_to_it_in_many(tmp_path, monkeypatch):
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    from monolift_train import quantize as q

    src, x, feeds = _outlier_model(tmp_path)
    # onnxruntime's own percentile path, as this stage called it before it ran the calibrator
    quantize_static(
        str(src),
        str(tmp_path / "ort.onnx"),
        q._Feeds(feeds),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=["Conv", "MatMul", "Gemm"],
        per_channel=True,
        reduce_range=True,
        activation_type=QuantType.QInt8,
        weight_type=QuantType.QInt8,
        calibrate_method=CalibrationMethod.Percentile,
        extra_options={"WeightSymmetric": True, "CalibPercentile": 99.9},
    )
    theirs = _input_scale(tmp_path / "ort.onnx")
    _quantize_one(src, tmp_path / "one.onnx", feeds, "ort", "percentile", 99.9, 7)  # 200 inputs: one chunk
    assert _input_scale(tmp_path / "one.onnx") == theirs
    # 99.9 keeps the central 99.9%: 6.4 values cut at each end, the outlier among them
    assert theirs < 10.0 / 255
    monkeypatch.setattr(q, "CALIBRATION_CHUNK", 30)  # 7 chunks, the outlier in the first
    _quantize_one(src, tmp_path / "many.onnx", feeds, "ort", "percentile", 99.9, 7)
    assert _input_scale(tmp_path / "many.onnx") == pytest.approx(theirs, rel=0.03)


def _collected(arrays, num_bins, num_quantized_bins):
    """onnxruntime's own entropy histogram of ARRAYS, one collect call each (so a later, wider
    array grows the histogram the way the chunked calibration does)."""
    from onnxruntime.quantization.calibrate import HistogramCollector

    c = HistogramCollector("entropy", False, num_bins, num_quantized_bins, 99.99, "same")
    for a in arrays:
        c.collect({"t": [a.astype(np.float32)]})
    return c, c.histogram_dict["t"]


@pytest.mark.parametrize(
    "case,num_bins,num_quantized_bins",
    [("normal", 512, 128), ("outliers", 512, 128), ("relu", 512, 128), ("grown", 512, 128), ("normal", 2048, 256)],
)
def test_the_entropy_threshold_search_is_onnxruntimes_bit_for_bit(case, num_bins, num_quantized_bins):
    from monolift_train.quantize import entropy_threshold

    rng = np.random.default_rng(7)
    x = rng.standard_normal(20000)
    arrays = {
        "normal": [x],
        # a few values far out: the search has to trade the bulk's resolution against them
        "outliers": [np.concatenate([x, [40.0, -25.0, 60.0]])],
        # post-ReLU: half the mass in the zero bin, none below it, empty bins in between
        "relu": [np.maximum(x, 0.0) ** 3],
        # a second, wider batch grows the histogram by whole bins at each end (odd sizes)
        "grown": [x, 3.7 * rng.standard_normal(5000)],
    }[case]
    collector, h = _collected(arrays, num_bins, num_quantized_bins)
    if case == "grown":
        assert h[0].size > num_bins
    want = collector.get_entropy_threshold(h, num_quantized_bins)
    got = entropy_threshold(h, num_quantized_bins)
    assert (float(got[0]), float(got[1])) == (float(want[0]), float(want[1]))
    # a real search: not the whole range (min-max) for the heavy tails
    if case == "outliers":
        assert float(got[1]) < 0.5 * float(h[3])
