#!/usr/bin/env bash
# Command two: every test, Rust and Python. This is what .ci/run calls.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
export MONOLIFT_PYTHON_BIN="$root/.venv/bin/python"
echo "== cargo test (release: the same build the quickstart uses)"
cargo test --release --workspace
echo "== pytest"
(cd train_py && "$root/.venv/bin/python" -m pytest -q)
