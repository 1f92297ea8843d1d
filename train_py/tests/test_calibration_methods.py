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


def test_table_reads_each_methods_verify_figures(tmp_path):
    out = tmp_path / "cal"
    write(
        out / "trikd-seed0" / "minmax",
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
    write(out / "trikd-seed0" / "entropy", 3, 140.0, [("tract", "streaming mean", "6.354e-2", "1.103e-2")])
    arts = f"{tmp_path}/trikd-seed0/artifact"
    r = subprocess.run(
        [PYTHON, SCRIPT, "--artifacts", arts, "--out", out, "--methods", "minmax,percentile,entropy", "--table-only"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    rows = json.loads((out / "table.json").read_text())
    assert [(x["method"], x["packaged"], x["seconds"]) for x in rows] == [
        ("minmax", True, 61.5),
        ("entropy", False, 140.0),
    ]
    assert rows[0]["tract streaming mean"] == [0.03, 0.006]
    assert rows[0]["ort full window mean"] == [0.041, 0.0071]
    assert "tract streaming std" in rows[0]
    md = (out / "table.md").read_text().splitlines()
    assert md[0].startswith("| artifact | method | ort streaming mean: max (mean) abs diff | ort full window mean")
    assert (
        md[2]
        == "| trikd-seed0 | minmax | 0.0400 (0.0070) | 0.0410 (0.0071) | 0.0300 (0.0060) | 0.0250 (0.0055) | yes | 62 |"
    )
    assert md[3] == "| trikd-seed0 | entropy |  |  | 0.0635 (0.0110) |  | no (exit 3) | 140 |"
