#!/usr/bin/env bash
# One working session of the hard-task study (issue 16) on a fresh checkout: install what it
# needs (frozen-run.sh builds the frozen commit's own binaries in its worktree), then run study units (scripts/study_units.py, from
# the frozen worktree of the pre-registered commit) until none fits before DEADLINE; then the next
# unit's build runs until DEADLINE and its run directory goes to results/hard-study-carry/ (the
# next session resumes it). Commits results/hard-study-runs/ and results/hard-study-carry/ (those
# paths only) at the end: only what is committed outlives the session.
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
  --out "$root/results/hard-study" --records "$root/results/hard-study-runs" \
  --carry "$root/results/hard-study-carry" --deadline "$deadline" "$@" || status=$?
paths=()
for p in results/hard-study-runs results/hard-study-carry; do
  if [ -e "$p" ] || [ -n "$(git ls-files -- "$p")" ]; then paths+=("$p"); fi
done
if [ ${#paths[@]} -gt 0 ]; then
  git add -A -- "${paths[@]}"
  if ! git diff --cached --quiet -- "${paths[@]}"; then
    n=$(find results/hard-study-runs -name record.json 2>/dev/null | wc -l)
    busy=$(find results/hard-study-carry -name carry.json 2>/dev/null | xargs -r -n1 dirname | xargs -r -n1 basename | paste -sd, -)
    git commit -q -m "Hard study: $n/24 units recorded${busy:+; in progress (carried): $busy}" --only -- "${paths[@]}"
    echo "hard-study-session: committed $(git rev-parse --short HEAD): $(git log -1 --format=%s)"
  fi
fi
exit "${status:-0}"
