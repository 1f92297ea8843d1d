"""benches/table2_chart.py: the Table 2 chart drawn from monolift-run bench's table2.json."""

import json
import struct
import subprocess

from conftest import PYTHON, REPO

SCRIPT = REPO / "benches" / "table2_chart.py"


def table(rows):
    return {
        "rows": [
            {"model": m, "p50_ms": t, "p99_ms": t * 1.2, "parameters_m": p, "ratio": t / rows[0][1]} for m, t, p in rows
        ],
        "image": [64, 64],
        "history": 3,
        "backend": "tract",
        "threads": 1,
        "mode": "streaming",
    }


def png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", head
    return struct.unpack(">II", head[16:24])


def test_chart_has_one_bar_row_per_model(tmp_path):
    rows = [("MonoLift", 1.5, 0.8), ("RGB+Depth", 180.0, 25.6), ("RGB-only", 1.4, 0.8)]
    (tmp_path / "table2.json").write_text(json.dumps(table(rows)))
    r = subprocess.run([PYTHON, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # 8 in wide at 100 dpi, 1.4 in + 0.6 in per bar tall
    assert png_size(tmp_path / "table2.png") == (800, 320)
    two = tmp_path / "two"
    two.mkdir()
    (two / "table2.json").write_text(json.dumps(table(rows[:2])))
    assert subprocess.run([PYTHON, str(SCRIPT), str(two)], capture_output=True).returncode == 0
    assert png_size(two / "table2.png") == (800, 260)


def test_missing_or_empty_table_is_exit_2(tmp_path):
    r = subprocess.run([PYTHON, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "table2.json" in r.stderr and "cannot read" in r.stderr, r.stderr
    (tmp_path / "table2.json").write_text(json.dumps({"rows": []}))
    r = subprocess.run([PYTHON, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "no rows" in r.stderr, r.stderr
    assert not (tmp_path / "table2.png").exists()
