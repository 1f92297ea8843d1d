"""int8 post-training quantisation of a packaged artifact's graphs, calibrated on
demonstration frames (``monolift-compile quantize`` runs this stage and packages,
verifies and hashes what it writes).

Per float32 graph of the artifact (``student.onnx``, ``encoder.onnx``, ``temporal.onnx``)
and per backend, one int8 graph in the form that backend runs in integer kernels:

- ``ort``: QDQ, int8 activations and weights (S8S8), weights per output channel. Only Conv,
  MatMul and Gemm are quantised; onnxruntime fuses each DequantizeLinear -> op ->
  QuantizeLinear group into one integer kernel (VNNI where the CPU has it). Its weights are
  7-bit by default (``ort_weight_bits``): on an x86 CPU without VNNI onnxruntime multiplies
  with VPMADDUBSW, which adds two u8 x s8 products into a saturating int16, and 255 x 127 x 2
  overflows it (7 bits, [-64, 64]: 255 x 64 x 2 does not). Measured on a trained reduced-protocol student on an
  AVX2 CPU: 8-bit weights put the action mean 0.14 off the float32 one, 7-bit weights 0.047.
  8 is for targets with VNNI or an ARM dot product, which accumulate in int32.
- ``tract``: QLinearConv / QLinearMatMul (tract lowers a QDQ convolution to a float one
  between the quantise and dequantise steps, so only this form runs in its int8 kernels).
  Gemm stays float32 (its quantised form is a com.microsoft op tract does not have).

Everything else (GroupNorm's arithmetic, LayerNorm, softmax, GELU, the head's softplus)
stays float32. Weights are quantised symmetrically per channel; activations per tensor, with
ranges from the calibration windows: ``minmax``, ``percentile`` (the central
``percentile`` % of the values: (100 - p) / 2 % clipped at each end) or ``entropy``
(onnxruntime's calibrators). ``entropy`` picks, per tensor, the clipping range whose
int8 version of the value histogram is closest (KL divergence) to the histogram itself.
onnxruntime's ``quantize_static`` builds that calibrator with 128 histogram bins and 128
quantised bins, for which its threshold search has a single candidate, the whole range: its
"entropy" is min-max. So this stage runs the entropy calibrator itself with
``ENTROPY_BINS`` histogram bins and ``ENTROPY_QUANTIZED_BINS`` (one per int8 level), and the
percentile one too (in chunks, to bound memory), and hands the ranges to ``quantize_static``
through its calibration cache. The entropy threshold search is onnxruntime's, written as array
operations (:func:`entropy_threshold`: the same thresholds, 12× faster per tensor).

Calibration windows are drawn with a seeded generator from the dataset's (demo, step)
positions and padded the way training and the runtime pad (the first frame repeated). The
encoder sees every frame of those windows; the temporal head sees the float32 encoder's
tokens of each window; the full-window model sees the windows. ``check.npz`` holds further
windows from the positions the calibration did not draw: the compiler verifies the int8
graphs against the float32 ones on them.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import h5py
import numpy as np

from . import names
from .dataset import DatasetError, read_dataset
from .provenance import sha256_file
from .windows import Windows

METHODS = ("minmax", "percentile", "entropy")
BACKENDS = ("ort", "tract")
WEIGHT_BITS = (7, 8)
DEFAULT_PERCENTILE = 99.99
# results/calibration-methods.md: 4,096 frames put int8 closer to float32 than 256 or 1,024
DEFAULT_FRAMES = 4096
ENTROPY_BINS = 2048
ENTROPY_QUANTIZED_BINS = 256
CALIBRATION_CHUNK = 512  # inputs per collect_data call of the histogram calibrators
REPORT = "quantize.json"
CHECK = "check.npz"


class QuantizeError(ValueError):
    """A calibration set or artifact that cannot be quantised; the message names which."""


def _camera(path: Path) -> str:
    try:
        with h5py.File(path, "r") as f:
            cam = f[names.DS_DATA].attrs.get(names.DS_ATTR_CAMERA)
    except (OSError, KeyError) as e:
        raise QuantizeError(f"{path}: not a demonstration file ({e})") from None
    if cam is None:
        raise QuantizeError(f"{path}: data.attrs has no '{names.DS_ATTR_CAMERA}' (which camera's frames to use)")
    return cam.decode() if isinstance(cam, bytes) else str(cam)


class _Feeds:
    """onnxruntime's CalibrationDataReader protocol over a list of input dicts."""

    def __init__(self, feeds: list[dict]):
        self._feeds = feeds
        self._it = iter(feeds)

    def get_next(self):
        return next(self._it, None)

    def rewind(self):
        self._it = iter(self._feeds)


def calibration_windows(manifest: dict, data: Path, frames: int, seed: int, check: int = 0):
    """(rgb (W, H, h, w, 3) uint8, instruction (W, D) float32) of W = ceil(frames / H) windows
    (or, in a smaller file, every window but ``check``), and ``check`` more windows drawn from
    the other positions (for verify), the same way."""
    if frames < 1:
        raise QuantizeError(f"--frames must be at least 1, got {frames}")
    try:
        demos = read_dataset(data, _camera(data))
    except DatasetError as e:
        raise QuantizeError(f"calibration data: {e}") from None
    want = (int(manifest["image"]["height"]), int(manifest["image"]["width"]))
    if demos.image_size != want:
        raise QuantizeError(
            f"{data}: calibration frames are {demos.image_size[0]}x{demos.image_size[1]} (h x w), "
            f"the artifact takes {want[0]}x{want[1]}"
        )
    if len(demos.rgb) == 0:
        raise QuantizeError(f"{data}: no frames to calibrate on")
    table = {t: np.asarray(e, np.float32) for t, e in manifest["instructions"].items()}
    try:
        win = Windows(demos, int(manifest["history"]), table)
    except DatasetError as e:
        raise QuantizeError(f"calibration data: {e} (the artifact's instruction table has {sorted(table)})") from None
    h = int(manifest["history"])
    if len(win) <= check:
        raise QuantizeError(
            f"{data}: {len(win)} windows, too few for {check} check windows and at least one to calibrate on "
            f"(lower --check-windows below {len(win)})"
        )
    # a budget, not a demand: a smaller file calibrates on every window the check leaves
    n = min(len(win) - check, -(-frames // h))
    order = np.random.default_rng(seed).permutation(len(win))
    rgb, _, instr, _ = win.batch(np.sort(order[:n]), need_heatmap=False)
    rest = np.sort(order[n : n + check])
    c_rgb, _, c_instr, _ = win.batch(rest, need_heatmap=False)
    return rgb, instr, c_rgb, c_instr


def _spec(manifest: dict, role: str) -> dict | None:
    return manifest["models"].get(role)


def _feeds(manifest: dict, artifact: Path, rgb: np.ndarray, instr: np.ndarray, threads: int) -> dict[str, list[dict]]:
    """Per role, the calibration inputs by input name."""
    import onnxruntime as ort

    t = manifest["tensors"]
    out = {}
    if _spec(manifest, "full"):
        out["full"] = [{t["rgb"]: rgb[i : i + 1], t["instruction"]: instr[i : i + 1]} for i in range(len(rgb))]
    enc = _spec(manifest, "encoder")
    if enc:
        frames = rgb.reshape(-1, 1, *rgb.shape[2:])  # every frame of every window, one per call
        out["encoder"] = [{t["rgb"]: frames[i : i + 1]} for i in range(len(frames))]
        tmp = _spec(manifest, "temporal")
        if tmp:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            s = ort.InferenceSession(str(artifact / enc["file"]), opts, providers=["CPUExecutionProvider"])
            h = rgb.shape[1]
            toks = np.concatenate([s.run(None, f)[0] for f in out["encoder"]])  # (W*H, N, D)
            toks = toks.reshape(len(rgb), h, *toks.shape[1:])
            out["temporal"] = [{t["boundary"]: toks[i], t["instruction"]: instr[i : i + 1]} for i in range(len(rgb))]
    return out


def _quantize_one(
    src: Path,
    dst: Path,
    feeds: list[dict],
    backend: str,
    method: str,
    percentile: float,
    weight_bits: int = 8,
    activations: str = "s8",
) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat
    from onnxruntime.quantization.calibrate import save_tensors_data

    calib = {
        "minmax": CalibrationMethod.MinMax,
        "percentile": CalibrationMethod.Percentile,
        "entropy": CalibrationMethod.Entropy,
    }[method]
    extra = {"WeightSymmetric": True}
    if method == "percentile":
        extra["CalibPercentile"] = percentile
    if backend == "ort":
        fmt, ops = QuantFormat.QDQ, ["Conv", "MatMul", "Gemm"]
        extra["QDQOpTypePerChannelSupportToAxis"] = {"MatMul": 1}
    else:
        fmt, ops = QuantFormat.QOperator, ["Conv", "MatMul"]
    with tempfile.TemporaryDirectory(prefix="monolift-calib.") as tmp:
        cache = None
        if method != "minmax":
            cache = Path(tmp) / "ranges.json"
            save_tensors_data(_histogram_ranges(src, feeds, ops, Path(tmp), method, percentile), cache)
        _quantize_static(src, dst, feeds, fmt, ops, weight_bits, calib, extra, cache, activations=activations)


def _histogram_ranges(src: Path, feeds: list[dict], ops: list[str], tmp: Path, method: str, percentile: float):
    """Per-tensor ranges from onnxruntime's percentile or entropy calibrator, fed
    ``CALIBRATION_CHUNK`` inputs at a time. Its histogram calibrators keep every calibrated
    activation of what one ``collect_data`` call reads until it ends (≈ 0.5 MB a frame for
    the reduced student's encoder, several times that at 128 px): in chunks the histograms
    grow chunk by chunk instead (onnxruntime merges them, adding bins of the first chunk's
    width where a later one reaches further), and a budget up to one chunk is calibrated
    exactly as in one call. The entropy calibrator gets enough bins that its search over
    clipping thresholds has candidates (``ENTROPY_BINS // 2 - ENTROPY_QUANTIZED_BINS // 2 +
    1``) instead of the one quantize_static's defaults leave."""
    from onnxruntime.quantization import CalibrationMethod, create_calibrator

    if method == "entropy":
        calib = CalibrationMethod.Entropy
        extra = {"num_bins": ENTROPY_BINS, "num_quantized_bins": ENTROPY_QUANTIZED_BINS}
    else:  # what quantize_static would build for CalibPercentile
        calib, extra = CalibrationMethod.Percentile, {"percentile": percentile}
    cal = create_calibrator(
        src, ops, augmented_model_path=str(tmp / "augmented.onnx"), calibrate_method=calib, extra_options=extra
    )
    for i in range(0, len(feeds), CALIBRATION_CHUNK):
        cal.collect_data(_Feeds(feeds[i : i + CALIBRATION_CHUNK]))
    if method == "entropy":
        # onnxruntime's compute_data, with the threshold search as array operations
        cal.collector.get_entropy_threshold = entropy_threshold
    return cal.compute_data()


def entropy_threshold(histogram, num_quantized_bins: int):
    """onnxruntime's ``HistogramCollector.get_entropy_threshold`` with its per-bin Python loops
    written as array operations: the same candidates (clipping ranges symmetric in bins about
    the histogram's middle bin, from ``num_quantized_bins`` bins wide to the whole histogram),
    the same reference p (the clipped bins, outliers added to the end bins) and candidate q
    (``num_quantized_bins`` merged bins of equal width, the remainder added to the last, each
    spread evenly, in integer counts, over the non-zero bins of p it covers, the remainder's own
    bins left 0), then onnxruntime's own ``smooth_distribution`` and ``entropy`` on them. The
    counts are int64, so the sums are exact in any order and the divergences are bit for bit
    onnxruntime's (tests/test_quantize.py); its loop makes about 2 * num_quantized_bins
    Python-level sums per candidate, which took ≈ 7.5 min per artifact at 2,048 bins."""
    from onnxruntime.quantization.calibrate import entropy
    from onnxruntime.quantization.quant_utils import smooth_distribution

    hist, edges = histogram[0], histogram[1]
    n = hist.size
    zero, half, nq = n // 2, num_quantized_bins // 2, num_quantized_bins
    below = np.concatenate([np.zeros(1, dtype=hist.dtype), np.cumsum(hist)])  # below[k] = sum(hist[:k])
    total = below[-1]
    kl = np.zeros(zero - half + 1)
    bounds = []
    for i in range(half, zero + 1):
        start, end = zero - i, min(zero + i + 1, n)
        bounds.append((start, end))
        sliced = hist[start:end]
        p = sliced.copy()
        p[0] += below[start]
        p[-1] += total - below[end]
        merged = sliced.size // nq
        covered = nq * merged
        counts = sliced[:covered].reshape(nq, merged).sum(axis=1).astype(np.int64)
        counts[-1] += sliced[covered:].sum()
        nonzero = (p[:covered] != 0).reshape(nq, merged).sum(axis=1)
        spread = np.zeros(nq, dtype=np.int64)
        has = nonzero != 0
        spread[has] = counts[has] / nonzero[has]  # truncated to an integer count, as onnxruntime's
        q = np.zeros(p.size, dtype=np.int64)
        q[:covered] = np.repeat(spread, merged)
        p, q = smooth_distribution(p), smooth_distribution(q)
        kl[i - half] = np.inf if p is None or q is None else np.array(entropy(p, q), dtype=edges.dtype)
    start, end = bounds[int(np.argmin(kl))]
    low, high = edges[start], edges[end]
    if low < histogram[2]:
        low = histogram[2]
    if high > histogram[3]:
        high = histogram[3]
    return low, high


def _quantize_static(
    src, dst, feeds, fmt, ops, weight_bits, calib, extra, cache, include=(), exclude=(), activations="s8"
) -> None:
    """onnxruntime's quantize_static with this stage's settings; ``include`` / ``exclude``
    name nodes to quantise alone / leave float32 (benches/quant_sensitivity.py);
    ``activations``: ``s8`` (int8, symmetric range about its zero point) or ``u8`` (uint8)."""
    from onnxruntime.quantization import QuantType, quantize_static

    quantize_static(
        str(src),
        str(dst),
        _Feeds(feeds),
        quant_format=fmt,
        op_types_to_quantize=ops,
        per_channel=True,
        reduce_range=weight_bits == 7,  # onnxruntime's name for 7-bit weights
        activation_type=QuantType.QUInt8 if activations == "u8" else QuantType.QInt8,
        weight_type=QuantType.QInt8,
        calibrate_method=calib,
        extra_options=extra,
        calibration_cache_path=cache,
        nodes_to_quantize=list(include),
        nodes_to_exclude=list(exclude),
    )


def op_counts(path: Path) -> dict[str, int]:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    counts: dict[str, int] = {}
    for n in m.graph.node:
        k = (n.domain + "::" if n.domain not in ("", "ai.onnx") else "") + n.op_type
        counts[k] = counts.get(k, 0) + 1
    return dict(sorted(counts.items()))


def quantize(
    artifact: str | Path,
    data: str | Path,
    out_dir: str | Path,
    frames: int = DEFAULT_FRAMES,
    method: str = "minmax",
    percentile: float = DEFAULT_PERCENTILE,
    backends: tuple[str, ...] = BACKENDS,
    seed: int = 0,
    threads: int = 1,
    check_windows: int = 64,
    ort_weight_bits: int = 7,
    precision: str = "int8",
    ort_activations: str = "s8",
) -> dict:
    """Write the int8 graphs of ``artifact`` for ``backends``, ``quantize.json`` and the
    check windows (``check.npz``: windows the calibration did not see) into ``out_dir``;
    return the report. ``precision="bf16"``: nothing is calibrated and no graph is written
    (a bf16 artifact runs its float32 graphs with bf16 products); only the check windows,
    drawn as for int8, and a report without calibration or graphs."""
    artifact, data, out_dir = Path(artifact), Path(data), Path(out_dir)
    if precision not in ("int8", "bf16"):
        raise QuantizeError(f"precision must be int8 or bf16, got {precision!r}")
    if method not in METHODS:
        raise QuantizeError(f"calibration method must be one of {METHODS}, got {method!r}")
    bad = [b for b in backends if b not in BACKENDS]
    if bad or not backends:
        raise QuantizeError(f"backends must be among {BACKENDS}, got {list(backends)}")
    if ort_activations not in ("s8", "u8"):
        raise QuantizeError(f"ort activations must be s8 or u8, got {ort_activations!r}")
    if ort_weight_bits not in WEIGHT_BITS:
        raise QuantizeError(f"ort weight bits must be one of {WEIGHT_BITS}, got {ort_weight_bits}")
    if not 50.0 < percentile <= 100.0:
        raise QuantizeError(f"--percentile must be in (50, 100], got {percentile}")
    try:
        manifest = json.loads((artifact / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise QuantizeError(f"{artifact}: no readable manifest.json ({e})") from None
    if manifest.get("target") != "student":
        raise QuantizeError(f"{artifact}: target {manifest.get('target')!r}; only student artifacts are quantised")
    if manifest.get("precision", "fp32") != "fp32":
        raise QuantizeError(f"{artifact}: already {manifest['precision']}; quantise the float32 artifact")
    if not data.is_file():
        raise QuantizeError(f"{data}: calibration data not found")
    rgb, instr, c_rgb, c_instr = calibration_windows(manifest, data, frames, seed, check_windows)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = manifest["tensors"]
    if precision == "bf16":
        np.savez(out_dir / CHECK, **{t["rgb"]: c_rgb, t["instruction"]: c_instr})
        report = {"calibration": None, "graphs": {}, "weight_bits": {}}
        report["check"] = {"file": CHECK, "windows": int(len(c_rgb))}
        (out_dir / REPORT).write_text(json.dumps(report, indent=2))
        return report
    feeds = _feeds(manifest, artifact, rgb, instr, threads)
    graphs: dict[str, dict] = {}
    weight_bits = {b: ort_weight_bits if b == "ort" else 8 for b in backends}
    for role, role_feeds in feeds.items():
        src = artifact / manifest["models"][role]["file"]
        stem = src.name.removesuffix(".onnx")
        graphs[role] = {}
        for b in backends:
            dst = out_dir / f"{stem}.int8.{b}.onnx"
            acts = ort_activations if b == "ort" else "s8"
            _quantize_one(src, dst, role_feeds, b, method, percentile, weight_bits[b], acts)
            graphs[role][b] = {"file": dst.name, "ops": op_counts(dst)}
            print(f"[quantize] {src.name} -> {dst.name} ({b}, {len(role_feeds)} calibration inputs)", flush=True)
    report = {
        "calibration": {
            "file": data.name,
            "sha256": sha256_file(data),
            "frames": int(rgb.shape[0] * rgb.shape[1]),
            "windows": int(rgb.shape[0]),
            "method": method,
            "percentile": percentile if method == "percentile" else None,
            "seed": seed,
        },
        "graphs": graphs,
        "weight_bits": weight_bits,
        "activations": {b: ort_activations if b == "ort" else "s8" for b in backends},
    }
    np.savez(out_dir / CHECK, **{t["rgb"]: c_rgb, t["instruction"]: c_instr})
    report["check"] = {"file": CHECK, "windows": int(len(c_rgb))}
    (out_dir / REPORT).write_text(json.dumps(report, indent=2))
    return report
