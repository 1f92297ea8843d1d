#!/usr/bin/env bash
# One working session of the hard-task study (issue 16) on a fresh checkout: install what it
# needs (frozen-run.sh builds the frozen commit's own binaries in its worktree), then run study units (scripts/study_units.py, from
# the frozen worktree of the pre-registered commit) until none fits before DEADLINE. Commit
# results/hard-study-runs/ afterwards: only what is committed outlives the session.
#
#   bash scripts/hard-study-session.sh 2026-12-18T05:20 [--expect rgb-only=55 ...] [>> logs/hard-study.log]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 1 ] || { echo "usage: $0 DEADLINE [--expect VARIANT=MINUTES ...] (ISO 8601 local time: no unit starts that would end after it)" >&2; exit 2; }
deadline="$1"
shift
cd "$root"
commit=de9c492  # results/hard-study.md: the pre-registration
bash scripts/system-deps.sh
bash scripts/setup.sh
bash scripts/frozen-run.sh "$commit" -- .venv/bin/python "$root/scripts/study_units.py" run \
  --config models/hard.toml --seeds 0,1,2,3,4,5 --episodes 30 \
  --out "$root/results/hard-study" --records "$root/results/hard-study-runs" --deadline "$deadline" "$@"
