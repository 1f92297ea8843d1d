#!/usr/bin/env bash
# LeRobot's own environment, for the import-lerobot tests: they write their datasets with
# the lerobot package itself. lerobot 0.6.1 (writes codebase v3.0) needs Python >= 3.12, so
# it gets its own venv, .venv-lerobot, from train_py/requirements-lerobot.txt (pinned).
# lerobot 0.3.3, the last release that writes v2.1, goes beside it into .lerobot-v21 with
# --no-deps, with the datasets version it needs (3.6.0); it runs on 0.6.1's environment
# with PYTHONPATH=.lerobot-v21. Idempotent, like scripts/setup.sh.
#   MONOLIFT_LEROBOT_INTERPRETER  a Python 3.12+ (default: python3.12, else pyenv's 3.12)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-lerobot"
v21="$root/.lerobot-v21"
req="$root/train_py/requirements-lerobot.txt"
want="$( (cat "$req"; echo "v21: lerobot==0.3.3 datasets==3.6.0") | sha256sum | cut -d' ' -f1)"
stamp="$venv/.monolift-requirements.sha256"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -d "$v21/lerobot" ]; then
  echo "setup-lerobot: .venv-lerobot is up to date"
  exit 0
fi
py="${MONOLIFT_LEROBOT_INTERPRETER:-}"
if [ -z "$py" ]; then
  if command -v python3.12 >/dev/null && python3.12 --version >/dev/null 2>&1; then
    py="$(command -v python3.12)"
  elif command -v pyenv >/dev/null; then
    v="$(pyenv versions --bare | grep -E '^3\.1[2-9](\.|$)' | tail -1)"
    [ -n "$v" ] && py="$(pyenv root)/versions/$v/bin/python3"
  fi
fi
[ -n "$py" ] && "$py" -c 'import sys; assert sys.version_info >= (3, 12)' 2>/dev/null || {
  echo "setup-lerobot: need Python >= 3.12 for lerobot 0.6.1 (set MONOLIFT_LEROBOT_INTERPRETER)" >&2; exit 1; }
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
echo "setup-lerobot: installing lerobot 0.6.1's pinned environment (torch included; a few minutes)"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
rm -rf "$v21"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --target "$v21" lerobot==0.3.3 datasets==3.6.0
"$venv/bin/python" -c 'from lerobot.datasets.dataset_metadata import CODEBASE_VERSION as v; assert v == "v3.0", v'
PYTHONPATH="$v21" "$venv/bin/python" -c 'from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION as v; assert v == "v2.1", v'
echo "$want" > "$stamp"
echo "setup-lerobot: done ($venv, $v21)"
