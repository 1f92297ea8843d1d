#!/usr/bin/env bash
# Run a long command (a study, a pilot) from a clean checkout of one commit, so that work
# on the main checkout meanwhile never changes the code it runs and every run it trains
# records that commit, clean.
#
#   bash scripts/frozen-run.sh COMMIT -- .venv/bin/python -m monolift_train study hard ... --out /abs/dir
#
# The checkout is a git worktree beside this one (../frozen-<sha12>), created once and reused;
# it shares this checkout's .venv and data/ (symlinks; ignored paths, so the tree stays clean)
# and gets the release binaries copied from target/release when the Rust sources at COMMIT
# are those of this working tree, else builds them itself. Give --out as an absolute path
# (e.g. under this checkout's results/) so the results outlive the worktree.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 3 ] && [ "$2" = "--" ] || { echo "usage: $0 COMMIT -- COMMAND..." >&2; exit 2; }
commit="$(git -C "$root" rev-parse --verify "$1^{commit}")" || { echo "frozen-run: no commit $1" >&2; exit 2; }
shift 2
wt="$(dirname "$root")/frozen-${commit:0:12}"
if [ ! -d "$wt" ]; then
  git -C "$root" worktree add --detach "$wt" "$commit" >&2
fi
[ "$(git -C "$wt" rev-parse HEAD)" = "$commit" ] || { echo "frozen-run: $wt is not at $commit" >&2; exit 2; }
mkdir -p "$root/data"  # a fresh checkout has none yet; the link must not dangle
for p in .venv data; do
  [ -e "$wt/$p" ] || ln -s "$root/$p" "$wt/$p"
done
mkdir -p "$wt/target/release"
rust_same=1
git -C "$root" diff --quiet "$commit" -- converter runtime tests Cargo.toml Cargo.lock || rust_same=0
for b in monolift-compile monolift-run; do
  if [ ! -x "$wt/target/release/$b" ]; then
    if [ $rust_same = 1 ] && [ -x "$root/target/release/$b" ]; then
      cp "$root/target/release/$b" "$wt/target/release/$b"
    else
      (cd "$wt" && cargo build --release -p monolift-converter -p monolift-runtime >&2)
    fi
  fi
done
if [ -n "$(git -C "$wt" status --porcelain --untracked-files=all -- . ':!results' ':!logs')" ]; then
  echo "frozen-run: $wt is not clean:" >&2
  git -C "$wt" status --short >&2
  exit 2
fi
cd "$wt"
export PYTHONPATH="$wt/train_py" MONOLIFT_ROOT="$wt" MONOLIFT_PYTHON_BIN="$wt/.venv/bin/python"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYTHONUNBUFFERED=1
echo "frozen-run: $wt at ${commit:0:12}: $*" >&2
exec "$@"
