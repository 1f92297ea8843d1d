#!/usr/bin/env bash
# Command two: the style checks, every test, Rust and Python, then a bounded fuzzing run. .ci/run calls it.
#   MONOLIFT_FUZZ_SECONDS  fuzzing time (default 60)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
# Each stage heading says how long the run has taken so far (CI has 90 minutes and should take
# well under 40): where the time goes, read off one log.
stage() { echo "== $1 ($((SECONDS / 60)) min $((SECONDS % 60)) s so far)"; }
stage setup
bash scripts/system-deps.sh
bash scripts/setup.sh
# LeRobot's own environment: the import-lerobot tests write their datasets with it.
bash scripts/setup-lerobot.sh
export MONOLIFT_PYTHON_BIN="$root/.venv/bin/python"
# This checkout's package, whatever .venv's .pth names: a frozen worktree that shares the venv
# (scripts/frozen-run.sh) points it at its own copy when its setup runs.
export PYTHONPATH="$root/train_py${PYTHONPATH:+:$PYTHONPATH}"
# The onnxruntime the wheel ships: the ort backend loads it at run time.
ORT_DYLIB_PATH="$(ls "$root"/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.* | head -1)"
export ORT_DYLIB_PATH
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# Release profile: the same build the quickstart uses. Both optional backends/sources are
# built and tested: ort (onnxruntime) and camera (OpenCV).
features="monolift-integration/ort,monolift-integration/camera"
stage "lint"
# One line width (120) and one style: rustfmt.toml, ruff.toml; CONTRIBUTING.md says how to fix.
cargo fmt --all --check
(cd converter/fuzz && cargo fmt --check)
"$root/.venv/bin/python" -m pip install --quiet --disable-pip-version-check -r train_py/requirements-dev.txt
"$root/.venv/bin/ruff" check train_py benches scripts
"$root/.venv/bin/ruff" format --check train_py benches scripts
stage "cargo build"
cargo build --release --workspace --features "$features"
stage "clippy"
# Every crate, target and optional feature; a warning fails CI (the release profile, so the
# build scripts' outputs, OpenCV's bindings among them, are the build's).
cargo clippy --release --workspace --all-targets --features "$features" -- -D warnings
stage "cargo test"
cargo test --release --workspace --features "$features"
stage "pytest"
# The simulator tests run in their own interpreter: Mesa's EGL (llvmpipe) and the LLVM that
# torch's inductor/triton load do not coexist in one process (it segfaulted when
# torch.use_deterministic_algorithms imported torch._inductor after MuJoCo had rendered).
# The product never mixes them either: collection and evaluation render in worker processes.
(cd train_py && "$root/.venv/bin/python" -m pytest -q --ignore=tests/test_collect.py --ignore=tests/test_eval_sim.py)
(cd train_py && "$root/.venv/bin/python" -m pytest -q tests/test_collect.py tests/test_eval_sim.py)
stage "miri"
bash scripts/miri.sh
stage "fuzz"
bash scripts/fuzz.sh
stage done
