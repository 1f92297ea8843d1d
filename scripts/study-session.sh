#!/usr/bin/env bash
# One working session of a study run as units across sessions (scripts/study_units.py), on a
# fresh checkout: install what it needs (frozen-run.sh builds the frozen commit's own binaries
# in its worktree), then run the study's units from the frozen worktree of COMMIT until none
# fits before DEADLINE; then the next unit's build runs until DEADLINE and its run directory
# goes to results/NAME-carry/ (the next session resumes it). Records go to results/NAME-runs/,
# working directories to results/NAME/. Commits results/NAME-runs/ and results/NAME-carry/
# (those paths only) at the end: only what is committed outlives the session.
#
#   bash scripts/study-session.sh NAME COMMIT DEADLINE --config C --seeds S --episodes N [run options...]
#
# The studies' own scripts give NAME, COMMIT and the protocol: hard-study-session.sh (the
# pre-registered hard study), hard-explore-session.sh (its exploratory arms).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 3 ] || { echo "usage: $0 NAME COMMIT DEADLINE [study_units.py run options...] (DEADLINE: ISO 8601 local time; no unit starts that would end after it)" >&2; exit 2; }
name="$1" commit="$2" deadline="$3"
shift 3
cd "$root"
for p in "results/$name-runs" "results/$name-carry"; do  # what the session commits: not ignored
  if git check-ignore -q "$p/unit/record.json"; then
    echo "study-session: $p is git-ignored (.gitignore): its records could not be committed" >&2
    exit 2
  fi
done
bash scripts/system-deps.sh
bash scripts/setup.sh
bash scripts/frozen-run.sh "$commit" -- .venv/bin/python "$root/scripts/study_units.py" run \
  --out "$root/results/$name" --records "$root/results/$name-runs" \
  --carry "$root/results/$name-carry" --deadline "$deadline" "$@" || status=$?
paths=()
for p in "results/$name-runs" "results/$name-carry"; do
  if [ -e "$p" ] || [ -n "$(git ls-files -- "$p")" ]; then paths+=("$p"); fi
done
if [ ${#paths[@]} -gt 0 ]; then
  git add -A -- "${paths[@]}"
  if ! git diff --cached --quiet -- "${paths[@]}"; then
    n=$(find "results/$name-runs" -name record.json 2>/dev/null | wc -l)
    busy=$(find "results/$name-carry" -name carry.json 2>/dev/null | xargs -r -n1 dirname | xargs -r -n1 basename | paste -sd, -)
    git commit -q -m "$name: $n units recorded${busy:+; in progress (carried): $busy}" --only -- "${paths[@]}"
    echo "study-session: committed $(git rev-parse --short HEAD): $(git log -1 --format=%s)"
  fi
fi
exit "${status:-0}"
