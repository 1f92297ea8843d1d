#!/usr/bin/env bash
# Command one: the main job end to end on the built-in default, models/quickstart.toml.
# Sets up (apt packages, pinned .venv, release build), collects Meta-World demonstrations,
# trains teacher + student with TriKD on the CPU, exports, compiles and verifies the edge
# artifact, runs it with monolift-run on recorded frames and in closed loop, and prints a
# summary. A second run reuses every stage that is up to date.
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
cargo build --release -p monolift-converter -p monolift-runtime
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
print("  (the RGB-only vs RGB+Depth comparison is not built yet: see the README's status)")
PY
say "done"
