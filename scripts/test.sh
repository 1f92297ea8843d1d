#!/usr/bin/env bash
# Command two: every test, Rust and Python, then a bounded fuzzing run. .ci/run calls it.
#   MONOLIFT_FUZZ_SECONDS  fuzzing time (default 60)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/system-deps.sh
bash scripts/setup.sh
# LeRobot's own environment: the import-lerobot tests write their datasets with it.
bash scripts/setup-lerobot.sh
export MONOLIFT_PYTHON_BIN="$root/.venv/bin/python"
# The onnxruntime the wheel ships: the ort backend loads it at run time.
ORT_DYLIB_PATH="$(ls "$root"/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.* | head -1)"
export ORT_DYLIB_PATH
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# Release profile: the same build the quickstart uses. Both optional backends/sources are
# built and tested: ort (onnxruntime) and camera (OpenCV).
features="monolift-integration/ort,monolift-integration/camera"
echo "== cargo build"
cargo build --release --workspace --features "$features"
echo "== cargo test"
cargo test --release --workspace --features "$features"
echo "== pytest"
# The simulator tests run in their own interpreter: Mesa's EGL (llvmpipe) and the LLVM that
# torch's inductor/triton load do not coexist in one process (it segfaulted when
# torch.use_deterministic_algorithms imported torch._inductor after MuJoCo had rendered).
# The product never mixes them either: collection and evaluation render in worker processes.
(cd train_py && "$root/.venv/bin/python" -m pytest -q --ignore=tests/test_collect.py --ignore=tests/test_eval_sim.py)
(cd train_py && "$root/.venv/bin/python" -m pytest -q tests/test_collect.py tests/test_eval_sim.py)
echo "== fuzz"
bash scripts/fuzz.sh
