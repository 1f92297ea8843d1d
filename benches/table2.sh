#!/usr/bin/env bash
# The paper's Table 2 at the deployed mt15 architecture (8.5M-parameter student, 128x128,
# H = 4) on this machine: MonoLift vs RGB+Depth (Depth Anything V2 at 518x518 + heatmap +
# fused teacher) vs RGB-only, for each depth-estimator size.
#
# Latency does not depend on weight values, so the models are trained only a few steps on
# synthetic frames (the mt15 config with `--set` overrides) and Depth Anything V2 has random
# weights unless MONOLIFT_DA_WEIGHTS names a local checkpoint directory.
#
#   bash benches/table2.sh [OUT]       (default out/table2)
#   MONOLIFT_DA_VARIANTS="vits vitb vitl"  MONOLIFT_BENCH_BACKEND=tract|ort
#   MONOLIFT_BENCH_THREADS=1  MONOLIFT_BENCH_MODE=streaming|full
#   MONOLIFT_BENCH_ITERS (default: 20 for vits, 10 for vitb, 5 for vitl)
# ort needs monolift-run built with --features ort and ORT_DYLIB_PATH (see the README).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out="${1:-out/table2}"
variants="${MONOLIFT_DA_VARIANTS:-vits vitb vitl}"
backend="${MONOLIFT_BENCH_BACKEND:-tract}"
threads="${MONOLIFT_BENCH_THREADS:-1}"
mode="${MONOLIFT_BENCH_MODE:-streaming}"
py=.venv/bin/python
mkdir -p "$out"
# the bench subcommand is behind the runtime's `bench` feature (the controller's build leaves it out)
cargo build --release -p monolift-converter -p monolift-runtime --features monolift-runtime/bench
sets=(--set data.synthetic=true --set "data.tasks=[]" --set "data.path=$out/synthetic128.hdf5" --set train.steps=2
      --set train.batch_size=4 --set train.log_every=1)
for v in trikd rgb-only; do
  echo "== [table2] mt15-architecture $v artifact"
  ./target/release/monolift-compile build --config models/metaworld-mt15.toml --out "$out/$v" \
    "${sets[@]}" --set "loss.variant=$v"
done
for v in $variants; do
  depth="$out/depth-$v.onnx"
  if [[ ! -f "$depth" ]]; then
    echo "== [table2] Depth Anything V2 $v -> $depth"
    weights=()
    if [[ -n "${MONOLIFT_DA_WEIGHTS:-}" ]]; then weights=(--weights "$MONOLIFT_DA_WEIGHTS"); fi
    $py -m monolift_train export-depth --variant "$v" "${weights[@]}" --out "$depth"
  fi
  # No verify here: it would run the estimator on every golden frame; the streaming pair is
  # verified on the tiny estimator in the tests and on vits by the quickstart.
  ./target/release/monolift-compile package "$out/trikd/joint.onnx" -o "$out/rgbd-$v" --target rgbd \
    --depth-model "$depth" --no-verify > /dev/null
  case "$v" in vits) n=20 ;; vitb) n=10 ;; *) n=5 ;; esac
  echo "== [table2] bench with $v"
  ./target/release/monolift-run bench --artifact "$out/trikd/artifact" --baseline "$out/rgbd-$v" \
    --rgb-only "$out/rgb-only/artifact" --iters "${MONOLIFT_BENCH_ITERS:-$n}" --warmup 2 \
    --backend "$backend" --threads "$threads" --mode "$mode" --out "$out/bench-$v-$backend-$mode-${threads}t"
  $py benches/table2_chart.py "$out/bench-$v-$backend-$mode-${threads}t"
done
