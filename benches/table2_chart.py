"""Draw Table 2's chart from `monolift-run bench`'s table2.json.

One horizontal bar per model: its p50 time per step on a log axis (the students take
milliseconds, the RGB+Depth baseline with Depth Anything V2 up to seconds), each bar labelled
with its time, parameters and ratio to MonoLift. The title names the backend, threads and
mode the table was measured with.

usage: .venv/bin/python benches/table2_chart.py DIR    (reads DIR/table2.json, writes DIR/table2.png)
exit 2: no readable table2.json in DIR, or one without rows.
"""

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# 8 in at 100 dpi wide; 0.6 in tall per bar plus 1.4 in for the title and the axis
DPI = 100
WIDTH_IN = 8.0


def read_table(path: Path) -> dict:
    try:
        table = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"table2_chart: {path}: cannot read the bench's table ({e})") from None
    rows = table.get("rows") if isinstance(table, dict) else None
    if not rows:
        raise SystemExit(f"table2_chart: {path}: no rows (write it with `monolift-run bench --out DIR`)")
    return table


def draw(table: dict, out: Path) -> None:
    rows = table["rows"]
    fig, ax = plt.subplots(figsize=(WIDTH_IN, 1.4 + 0.6 * len(rows)), dpi=DPI)
    names = [r["model"] for r in rows][::-1]  # first row on top
    p50 = [r["p50_ms"] for r in rows][::-1]
    bars = ax.barh(names, p50, color=["#4c72b0" if n == "MonoLift" else "#999999" for n in names])
    ax.set_xscale("log")
    ax.set_xlabel("ms per step (p50, log scale)")
    ax.set_xlim(min(p50) / 2, max(p50) * 8)  # room for the labels right of the bars
    for bar, r in zip(bars, rows[::-1]):
        ax.text(
            bar.get_width() * 1.1,
            bar.get_y() + bar.get_height() / 2,
            f"{r['p50_ms']:.1f} ms, {r['parameters_m']:.1f}M, {r['ratio']:.2f}×",
            va="center",
            fontsize=9,
        )
    size = "×".join(str(v) for v in table["image"])
    ax.set_title(
        f"Per-step time, {table['backend']} {table['threads']}t {table['mode']}, {size} frames, H = {table['history']}",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dir", type=Path, help="the bench's --out directory")
    a = p.parse_args(argv)
    try:
        table = read_table(a.dir / "table2.json")
    except SystemExit as e:
        print(e, file=sys.stderr)
        return 2
    out = a.dir / "table2.png"
    draw(table, out)
    print(f"table2_chart: wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
