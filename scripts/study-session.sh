#!/usr/bin/env bash
# One working session of a study run as units across sessions (scripts/study_units.py), on a
# fresh checkout: install what it needs (frozen-run.sh builds the frozen commit's own binaries
# in its worktree), then run the study's units from the frozen worktree of COMMIT until none
# fits before DEADLINE; then the next unit's build runs until DEADLINE and its run directory
# goes to results/NAME-carry/ (the next session resumes it). Records go to results/NAME-runs/,
# working directories to results/NAME/, a planned look (run --look-seeds) to results/NAME-look/.
# Commits those three (those paths only; scripts/study-commit.sh) every 10 minutes while the
# units train and at the end: only what is committed outlives the session.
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
kept=("results/$name-runs" "results/$name-carry")
case " $* " in *" --look-seeds "*) kept+=("results/$name-look") ;; esac
for p in "${kept[@]}"; do  # what the session commits: not ignored
  if git check-ignore -q "$p/unit/record.json"; then
    echo "study-session: $p is git-ignored (.gitignore): its records could not be committed" >&2
    exit 2
  fi
done
bash scripts/system-deps.sh
bash scripts/setup.sh
# Commit what the units left every STUDY_COMMIT_EVERY seconds while they train (records as they
# land, the carry's snapshots: study_units.py --snapshot-every), so that a session cut off by a
# restart keeps them; then once at the end.
(
  while sleep "${STUDY_COMMIT_EVERY:-600}"; do
    bash scripts/study-commit.sh "$name" mid-session || echo "study-session: a mid-session commit failed" >&2
  done
) &
committer=$!
bash scripts/frozen-run.sh "$commit" -- .venv/bin/python "$root/scripts/study_units.py" run \
  --out "$root/results/$name" --records "$root/results/$name-runs" \
  --carry "$root/results/$name-carry" --deadline "$deadline" "$@" || status=$?
kill "$committer" 2>/dev/null || true
wait "$committer" 2>/dev/null || true
bash scripts/study-commit.sh "$name"
exit "${status:-0}"
