"""benches/precision_closed_loop.py --table-only: int8 closed-loop runs set against the
float32 run of their backend, on the episodes both ran."""

import json
import subprocess

from conftest import PYTHON, REPO

SCRIPT = REPO / "benches" / "precision_closed_loop.py"


def table_only(out, *args):
    """The bench with --table-only on OUT: the finished process."""
    return subprocess.run(
        [str(PYTHON), str(SCRIPT), "--out", str(out), *args, "--table-only"],
        capture_output=True,
        text=True,
        timeout=120,
    )


def write_eval(d, successes, task="door-open-v3", error_at=None):
    d.mkdir(parents=True)
    rows = []
    for k, s in enumerate(successes):
        rows.append({"task": task, "episode": k, "success": bool(s), "error": "died" if k == error_at else None})
    (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_table_pairs_episodes_and_uses_the_fp32_interval(tmp_path):
    run = tmp_path / "trikd-seed0"
    fp32 = [1, 1, 1, 1, 1, 1, 1, 0, 0, 0]  # 7/10: Wilson 95% 39.7%-89.2%
    write_eval(run / "eval-fp32-tract", fp32)
    # two successes lost (episodes 0, 1), one gained (episode 7): 6/10, inside
    write_eval(run / "eval-int8-tract", [0, 0, 1, 1, 1, 1, 1, 1, 0, 0])
    write_eval(run / "eval-fp32-ort", fp32)
    # 1/10 and one episode that failed to run (not counted, and not paired)
    write_eval(run / "eval-int8-ort", [1, 0, 0, 0, 0, 0, 0, 0, 0, 0], error_at=9)
    (run / "artifact-int8").mkdir()
    checks = [
        {
            "backend": "tract",
            "output": "streaming mean",
            "max_abs_diff": 0.0075,
            "mean_abs_diff": 0.001,
            "tolerance": 0.05,
        },
        {
            "backend": "tract",
            "output": "full window mean",
            "max_abs_diff": 0.0125,
            "mean_abs_diff": 0.002,
            "tolerance": 0.05,
        },
        {
            "backend": "tract",
            "output": "streaming std",
            "max_abs_diff": 0.03,
            "mean_abs_diff": 0.002,
            "tolerance": 0.05,
        },
        {
            "backend": "ort",
            "output": "streaming mean",
            "max_abs_diff": 0.0147,
            "mean_abs_diff": 0.002,
            "tolerance": 0.05,
        },
    ]
    (run / "artifact-int8" / "manifest.json").write_text(json.dumps({"quantization": {"checks": checks}}))
    r = table_only(tmp_path, "--variants", "trikd")
    assert r.returncode == 0, r.stderr
    rows = {(x["precision"], x["backend"]): x for x in json.loads((tmp_path / "table.json").read_text())}
    assert (rows[("fp32", "tract")]["success"], rows[("fp32", "tract")]["episodes"]) == (7, 10)
    lo, hi = rows[("fp32", "tract")]["ci95"]
    assert abs(lo - 0.3968) < 1e-3 and abs(hi - 0.8922) < 1e-3
    t = rows[("int8", "tract")]
    assert (t["success"], t["verify_max_abs_diff"]) == (6, 0.0125)
    assert t["against"] | {"reference_ci95": None} == {
        "reference": "fp32 tract",
        "episodes": 10,
        "reference_success": 7,
        "success": 6,
        "reference_ci95": None,
        "inside": True,
        "lost": 2,
        "gained": 1,
    }
    o = rows[("int8", "ort")]
    assert (o["success"], o["episodes"]) == (1, 9)
    # paired on the 9 episodes both ran: fp32 had 7 of them; 6 lost, none gained
    a = o["against"]
    assert a["reference"] == "fp32 ort"
    assert (a["episodes"], a["reference_success"], a["success"], a["inside"], a["lost"], a["gained"]) == (
        9,
        7,
        1,
        False,
        6,
        0,
    )
    # the backends against each other at float32: the same episodes, nothing flipped
    f = rows[("fp32", "ort")]["against"]
    assert (f["reference"], f["lost"], f["gained"], f["inside"]) == ("fp32 tract", 0, 0, True)
    assert "against" not in rows[("fp32", "tract")]
    md = (tmp_path / "table.md").read_text()
    assert "| trikd seed 0 | int8 | tract | 6/10 = 60% | " in md and "yes; 2 / 1" in md
    assert "NO; 6 / 0" in md


def test_runs_are_checked(tmp_path):
    r = table_only(tmp_path, "--runs", "int4:tract")
    assert r.returncode != 0 and "int4:tract" in r.stderr


def test_a_refused_quantisation_is_a_row_with_its_verify_figures(tmp_path):
    run = tmp_path / "trikd-seed1"
    write_eval(run / "eval-fp32-tract", [1, 0, 1])
    write_eval(run / "eval-fp32-ort", [1, 0, 1])
    # quantize's own lines (exit 3): ort within on std but over on mean; tract within
    (run / "quantize-refused.txt").write_text(
        "[quantize] int8 ort     streaming mean      max |diff| 5.081e-2  mean 1.526e-2  tolerance 5e-2  FAILED\n"
        "[quantize] int8 ort     streaming std       max |diff| 2.699e-2  mean 4.602e-3  tolerance 5e-2  ok\n"
        "[quantize] int8 tract   full window mean    max |diff| 4.040e-2  mean 1.066e-2  tolerance 5e-2  ok\n"
        "error: verification failed: ...\n"
    )
    r = table_only(tmp_path, "--variants", "trikd", "--seed", "1")
    assert r.returncode == 0, r.stderr
    rows = {(x["precision"], x["backend"]): x for x in json.loads((tmp_path / "table.json").read_text())}
    assert rows[("fp32", "tract")]["success"] == 2
    o, t = rows[("int8", "ort")], rows[("int8", "tract")]
    assert (o["not_packaged"], o["verify_max_abs_diff"], o["over_tolerance"]) == (True, 0.05081, True)
    assert (t["not_packaged"], t["verify_max_abs_diff"], t["over_tolerance"]) == (True, 0.0404, False)
    md = (tmp_path / "table.md").read_text()
    assert "| trikd seed 1 | int8 | ort | not packaged: verify refused it (this backend over the tolerance)" in md
    assert "(this backend within, but another backend's was not)" in md


def test_the_quantile_gate_s_figures_are_read_from_the_manifest_and_the_refusal(tmp_path):
    run = tmp_path / "rgb-only-seed0"
    write_eval(run / "eval-fp32-tract", [1, 1, 0])
    write_eval(run / "eval-int8-tract", [1, 0, 0])
    (run / "artifact-int8").mkdir()
    check = {"backend": "tract", "mean_abs_diff": 0.01, "tolerance": 0.05}
    checks = [
        check | {"output": "streaming mean", "max_abs_diff": 0.064, "quantile_abs_diff": 0.031},
        check | {"output": "full window mean", "max_abs_diff": 0.071, "quantile_abs_diff": 0.029},
        # the std is not the action the controller gets: not in the column
        check | {"output": "streaming std", "max_abs_diff": 0.2, "quantile_abs_diff": 0.04},
    ]
    manifest = {"quantization": {"gate_quantile": 0.95, "checks": checks}}
    (run / "artifact-int8" / "manifest.json").write_text(json.dumps(manifest))
    refused = tmp_path / "trikd-seed0"
    write_eval(refused / "eval-fp32-tract", [1, 0, 1])
    (refused / "quantize-refused.txt").write_text(
        "[quantize] int8 tract   streaming mean      max |diff| 1.250e-1  q95 6.100e-2  mean 1.3e-2  "
        "tolerance 5e-2  FAILED\n"
        "[quantize] int8 tract   full window mean    max |diff| 9.000e-2  q95 4.000e-2  mean 1.1e-2  "
        "tolerance 5e-2  ok\n"
    )
    r = table_only(tmp_path, "--variants", "rgb-only,trikd", "--runs", "fp32:tract,int8:tract")
    assert r.returncode == 0, r.stderr
    rows = {(x["variant"], x["precision"]): x for x in json.loads((tmp_path / "table.json").read_text())}
    g = rows[("rgb-only", "int8")]
    assert (g["verify_max_abs_diff"], g["verify_gated"], g["gate"]) == (0.071, 0.031, "q95")
    t = rows[("trikd", "int8")]
    assert (t["not_packaged"], t["verify_max_abs_diff"], t["verify_gated"], t["over_tolerance"]) == (
        True,
        0.125,
        0.061,
        True,
    )
    md = (tmp_path / "table.md").read_text()
    assert "| 0.0710 (q95 0.0310) |" in md and "| 0.1250 (q95 0.0610) |" in md


def test_bf16_and_u8_runs_are_set_against_float32_and_bf16_is_refused_on_ort(tmp_path):
    run = tmp_path / "trikd-seed0"
    write_eval(run / "eval-fp32-tract", [1, 1, 1, 0, 0])
    write_eval(run / "eval-bf16-tract", [1, 1, 0, 1, 0])  # one lost (episode 2), one gained (3)
    write_eval(run / "eval-int8u8-ort", [1, 0, 0, 0, 0])  # no fp32 ort run: against fp32 tract
    for name, backend, diff in (("artifact-bf16", "tract", 0.0004), ("artifact-int8u8", "ort", 0.03)):
        (run / name).mkdir()
        check = {"backend": backend, "output": "streaming mean", "max_abs_diff": diff, "mean_abs_diff": diff / 4}
        (run / name / "manifest.json").write_text(json.dumps({"quantization": {"checks": [check]}}))
    r = table_only(tmp_path, "--variants", "trikd", "--runs", "fp32:tract,bf16:tract,int8u8:ort")
    assert r.returncode == 0, r.stderr
    rows = {(x["precision"], x["backend"]): x for x in json.loads((tmp_path / "table.json").read_text())}
    b = rows[("bf16", "tract")]
    assert (b["success"], b["verify_max_abs_diff"]) == (3, 0.0004)
    assert (b["against"]["reference"], b["against"]["lost"], b["against"]["gained"]) == ("fp32 tract", 1, 1)
    u = rows[("int8u8", "ort")]
    assert (u["success"], u["verify_max_abs_diff"], u["against"]["reference"]) == (1, 0.03, "fp32 tract")
    assert (u["against"]["lost"], u["against"]["inside"]) == (2, False)
    md = (tmp_path / "table.md").read_text()
    assert "| trikd seed 0 | bf16 | tract | 3/5 = 60% | " in md
    r = table_only(tmp_path, "--runs", "bf16:ort")
    assert r.returncode != 0 and "onnxruntime has no bf16 CPU kernels" in r.stderr


def test_a_refused_bf16_quantisation_is_its_own_row(tmp_path):
    run = tmp_path / "rgb-only-seed0"
    write_eval(run / "eval-fp32-tract", [1, 0, 1])
    (run / "quantize-refused-bf16.txt").write_text(
        "[quantize] bf16 tract   streaming mean      max |diff| 2.500e-2  q95 1.200e-2  mean 3.0e-3  "
        "tolerance 1e-2  FAILED\n"
    )
    r = table_only(tmp_path, "--variants", "rgb-only", "--runs", "fp32:tract,bf16:tract,int8:tract")
    assert r.returncode == 0, r.stderr
    rows = {(x["precision"], x["backend"]): x for x in json.loads((tmp_path / "table.json").read_text())}
    t = rows[("bf16", "tract")]
    assert (t["not_packaged"], t["verify_max_abs_diff"], t["verify_gated"], t["over_tolerance"]) == (
        True,
        0.025,
        0.012,
        True,
    )
    # int8 was neither packaged nor refused here: an empty run, not a refusal
    assert "not_packaged" not in rows[("int8", "tract")] and rows[("int8", "tract")]["episodes"] == 0
    assert "| rgb-only seed 0 | bf16 | tract | not packaged: verify refused it" in (tmp_path / "table.md").read_text()


def test_every_training_seed_builds_and_calibrates_on_the_configs_demonstrations(tmp_path):
    """The build pins `data.seed` (else seed 1 would collect other demonstrations into the same
    file), and the data stage that runs first asks for the same collection."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("precision_closed_loop", SCRIPT)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    build = bench.build_command("mc", "models/reduced.toml", tmp_path, "rgb-only", 1, 0)
    sets = [build[i + 1] for i, x in enumerate(build) if x == "--set"]
    assert sets == ["loss.variant=rgb-only", "train.seed=1", "data.seed=0"]
    data = bench.data_command("py", "models/reduced.toml", 0)
    assert data[data.index("--set") + 1] == "data.seed=0" and data[:4] == ["py", "-m", "monolift_train", "data"]
    # the config's data seed is what main() pins: train.seed's when data.seed is not set
    from monolift_train.config import load

    cfg = load(REPO / "models" / "reduced.toml")
    assert cfg.data.seed is None and cfg.data_seed == cfg.train.seed == 0
