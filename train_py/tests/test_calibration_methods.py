"""benches/calibration_methods.py --table-only: quantize's verify lines, per artifact and
method, read back into one table."""

import json
import subprocess

from conftest import PYTHON, REPO

SCRIPT = REPO / "benches" / "calibration_methods.py"

LINE = "[quantize] int8 {b:<7} {o:<19} max |diff| {mx}  mean {mn}  tolerance 5e-2  {ok}"


def write(d, rc, seconds, checks):
    d.mkdir(parents=True)
    lines = [LINE.format(b=b, o=o, mx=mx, mn=mn, ok="ok" if float(mx) <= 0.05 else "FAILED") for b, o, mx, mn in checks]
    (d / "verify.txt").write_text("\n".join(lines + [f"rc {rc}", f"seconds {seconds}"]) + "\n")


def table_only(artifact, out, *args) -> list[dict]:
    """The bench's --table-only run over what is in OUT; its table.json rows."""
    cmd = [PYTHON, SCRIPT, "--artifacts", artifact, "--out", out, *args, "--table-only"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return json.loads((out / "table.json").read_text())


def test_table_reads_each_methods_verify_figures(tmp_path):
    out = tmp_path / "cal"
    write(
        out / "trikd-seed0" / "minmax-f256",
        0,
        61.5,
        [
            ("tract", "streaming mean", "3.000e-2", "6.000e-3"),
            ("tract", "streaming std", "9.000e-2", "1.000e-3"),  # std rows are not tabulated
            ("tract", "full window mean", "2.500e-2", "5.500e-3"),
            ("ort", "streaming mean", "4.000e-2", "7.000e-3"),
            ("ort", "full window mean", "4.100e-2", "7.100e-3"),
        ],
    )
    write(out / "trikd-seed0" / "entropy-f256", 3, 140.0, [("tract", "streaming mean", "6.354e-2", "1.103e-2")])
    rows = table_only(
        tmp_path / "trikd-seed0" / "artifact", out, "--methods", "minmax,percentile,entropy", "--frames", "256"
    )
    assert [(x["method"], x["packaged"], x["seconds"]) for x in rows] == [
        ("minmax", True, 61.5),
        ("entropy", False, 140.0),
    ]
    assert rows[0]["tract streaming mean"] == [0.03, 0.006]
    assert rows[0]["ort full window mean"] == [0.041, 0.0071]
    assert "tract streaming std" in rows[0]
    md = (out / "table.md").read_text().splitlines()
    assert md[0].startswith("| artifact | method | frames | ort streaming mean: max (mean) abs diff | ort full window")
    assert (
        md[2]
        == "| trikd-seed0 | minmax | 256 | 0.0400 (0.0070) | 0.0410 (0.0071) | 0.0300 (0.0060) | 0.0250 (0.0055) | yes | 62 |"
    )
    assert md[3] == "| trikd-seed0 | entropy | 256 |  |  | 0.0635 (0.0110) |  | no (exit 3) | 140 |"


def test_common_windows_replace_each_runs_own_figures(tmp_path):
    # with --common-windows the figures come from `verify --json` on the shared windows, and
    # "packaged" is whether every max is within the default tolerance
    out = tmp_path / "cal"
    for frames, rc in ((256, 0), (1024, 0)):
        d = out / "rgb-only-seed1" / f"minmax-f{frames}"
        write(d, rc, 30.0, [("tract", "streaming mean", "9.000e-1", "1.000e-3")])  # its own check: ignored
    common = {
        256: [("tract", "streaming mean", 0.07), ("tract", "streaming std", 0.01), ("ort", "streaming mean", 0.02)],
        1024: [("tract", "streaming mean", 0.04), ("tract", "streaming std", 0.01), ("ort", "streaming mean", 0.03)],
    }
    for frames, checks in common.items():
        d = out / "rgb-only-seed1" / f"minmax-f{frames}"
        rows = [
            {"what": "golden rgb sample 0 action mean (tract)", "max_abs_diff": 1e-6, "tolerance": 1e-4, "ok": True}
        ]
        rows += [
            {"what": f"int8 {b} {o} vs fp32 (action units)", "max_abs_diff": v, "tolerance": 1e6, "ok": True}
            for b, o, v in checks
        ]
        (d / "common.json").write_text(json.dumps({"samples": 4, "checks": rows, "ok": True}))
    art = tmp_path / "rgb-only-seed1" / "artifact"
    rows = table_only(art, out, "--methods", "minmax", "--frames", "1024,256", "--common-windows", "64")
    got = [(x["frames"], x["packaged"], x["common_windows"]) for x in rows]
    assert got == [(256, False, True), (1024, True, True)]
    assert rows[0]["tract streaming mean"] == [0.07, None]
    assert rows[1]["ort streaming mean"] == [0.03, None]
    md = (out / "table.md").read_text().splitlines()
    assert (
        md[3] == "| rgb-only-seed1 | minmax | 1024 | 0.0300 |  | 0.0400 |  | yes (common windows, max <= 0.05) | 30 |"
    )
