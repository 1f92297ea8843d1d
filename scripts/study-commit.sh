#!/usr/bin/env bash
# Commit a study's records, carry and look (results/NAME-runs/, results/NAME-carry/,
# results/NAME-look/; those paths only) if they changed, under the lock study_units.py holds
# while it moves a unit between them, so a commit never holds half a move, and under one lock of
# the checkout's, so that two studies' sessions side by side never meet in git's index.
# study-session.sh calls it every few minutes while the units train (an environment restart
# loses whatever is not committed) and once at the end.
#
#   bash scripts/study-commit.sh NAME [NOTE]    # NOTE: appended to the message, e.g. "mid-session"
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 1 ] || { echo "usage: $0 NAME [NOTE]" >&2; exit 2; }
name="$1" note="${2:-}"
cd "$root"
paths=()
for p in "results/$name-runs" "results/$name-carry" "results/$name-look"; do
  if [ -e "$p" ] || [ -n "$(git ls-files -- "$p")" ]; then paths+=("$p"); fi
done
[ ${#paths[@]} -gt 0 ] || exit 0
mkdir -p results
exec 8>>"results/.study-commit.lock"  # one commit at a time in this checkout (two studies' sessions side by side)
flock 8
exec 9>>"results/.$name-carry.lock"  # study_units.py's carry_lock
flock 9
git add -A -- "${paths[@]}"
# Only the paths git knows (in the index, or in HEAD: a removal): a folder left with nothing but
# ignored files (the last carry recorded, a unit being written) would fail `commit --only`.
known=()
for p in "${paths[@]}"; do
  if [ -n "$(git ls-files -- "$p")$(git ls-tree -r --name-only HEAD -- "$p" 2>/dev/null)" ]; then known+=("$p"); fi
done
[ ${#known[@]} -gt 0 ] || exit 0
paths=("${known[@]}")
if ! git diff --cached --quiet -- "${paths[@]}"; then
  # (either folder may be absent: find fails there, and pipefail would end the script)
  n=$(find "results/$name-runs" -name record.json -not -path '*/.*' 2>/dev/null | wc -l) || true
  busy=$(find "results/$name-carry" -mindepth 2 -maxdepth 2 -name carry.json -not -path '*/.*' 2>/dev/null |
    xargs -r -n1 dirname | xargs -r -n1 basename | paste -sd, -) || true
  git commit -q -m "$name: $n units recorded${busy:+; in progress (carried): $busy}${note:+ ($note)}" --only -- "${paths[@]}"
  echo "study-commit: committed $(git rev-parse --short HEAD): $(git log -1 --format=%s)"
fi
