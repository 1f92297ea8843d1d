#!/usr/bin/env bash
# Command one: the main job end to end on the built-in default, models/quickstart.toml.
# Sets up (apt packages, pinned .venv, release build), collects Meta-World demonstrations,
# trains teacher + student with TriKD on the CPU, exports, compiles and verifies the edge
# artifact, runs it with monolift-run on recorded frames and in closed loop, times it beside
# the RGB-only variant and the RGB+Depth baseline, and prints a summary. A second run reuses every stage that is up to date.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
cfg="models/quickstart.toml"
out="out/quickstart"
episodes="${MONOLIFT_EVAL_EPISODES:-5}"
t0=$(date +%s)
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYTHONUNBUFFERED=1
say() { echo "== [quickstart $(( $(date +%s) - t0 )) s] $*"; }

say "system packages"; bash scripts/system-deps.sh
say "python environment"; bash scripts/setup.sh
say "release build (tract only: the default, pure-Rust runtime)"
cargo build --release -p monolift-converter -p monolift-runtime --features monolift-runtime/bench
say "collect -> train -> export -> strip/split/package -> verify"
./target/release/monolift-compile build --config "$cfg" --out "$out"

say "monolift-run on recorded frames (demo 0)"
info=$(.venv/bin/python -m monolift_train frames --config "$cfg" --demo 0 --out "$out/frames")
instruction=$(echo "$info" | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["instruction"])')
for mode in streaming full; do
  ./target/release/monolift-run run --artifact "$out/artifact" --source "images:$out/frames" \
    --instruction "$instruction" --mode "$mode" --rate 0 --summary-json "$out/run-$mode.json" \
    > "$out/actions-$mode.jsonl"
done

say "closed loop in Meta-World through monolift-run ($episodes episodes per task)"
.venv/bin/python -m monolift_train eval --config "$cfg" --artifact "$out/artifact" \
  --episodes "$episodes" --out "$out/eval"

say "RGB-only vs RGB+Depth latency (paper Table 2 on this machine)"
# RGB-only: the same architecture trained without depth or distillation (a short run: it
# is here for its cost, which must equal MonoLift's).
./target/release/monolift-compile build --config "$cfg" --out "$out/rgb-only" \
  --set loss.variant=rgb-only --set "train.steps=${MONOLIFT_RGB_ONLY_STEPS:-200}"
# RGB+Depth: Depth Anything V2 (vits, random weights: latency does not depend on them) +
# heatmap + the TriKD run's teacher, one RGB-in artifact.
depth="$out/depth-vits.onnx"
[[ -f "$depth" ]] || .venv/bin/python -m monolift_train export-depth --variant vits --out "$depth"
if [[ ! "$out/rgbd/manifest.json" -nt "$out/joint.onnx" || ! "$out/rgbd/manifest.json" -nt "$depth" ]]; then
  ./target/release/monolift-compile package "$out/joint.onnx" -o "$out/rgbd" --target rgbd \
    --depth-model "$depth" --no-verify > /dev/null
fi
./target/release/monolift-run bench --artifact "$out/artifact" --baseline "$out/rgbd" \
  --rgb-only "$out/rgb-only/artifact" --iters 10 --warmup 2 --out "$out/bench" > /dev/null
.venv/bin/python benches/table2_chart.py "$out/bench"

.venv/bin/python - "$out" <<'PY'
import json, sys
out = sys.argv[1]
m = json.load(open(f"{out}/artifact/manifest.json"))
r = json.load(open(f"{out}/eval/results.json"))
print("\n==================== MonoLift quickstart ====================")
print(f"artifact:    {out}/artifact  (student {m['models']['full']['parameters']:,} parameters)")
a = r["average"]
print(f"closed loop: {a['success']}/{a['episodes']} episodes = {a['rate']:.0%} "
      f"(95% CI {a['ci95'][0]:.0%}-{a['ci95'][1]:.0%}); per task in {out}/eval/results.md")
print("latency per step, tract, 1 thread, this machine:")
print("  | mode        | p50 ms | p99 ms |")
for mode in ("streaming", "full"):
    s = json.load(open(f"{out}/run-{mode}.json"))
    print(f"  | {mode:<11} | {s['p50_ms']:6.2f} | {s['p99_ms']:6.2f} |")
print(f"\nRGB-only vs RGB+Depth ({out}/bench/table2.{{md,json,png}}):")
print(open(f"{out}/bench/table2.md").read())
PY
say "done"
