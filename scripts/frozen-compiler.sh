#!/usr/bin/env bash
# Build monolift-compile from COMMIT with PATCH applied, in a worktree of its own
# (../frozen-<sha12>-<patch name>), and print the binary's path. The study's frozen worktree
# (scripts/frozen-run.sh) stays clean: its trainer, exporter and runtime are untouched, and
# the patched compiler, given as `study_units.py run --compiler PATH`, runs with
# MONOLIFT_ROOT at the frozen worktree (frozen-run.sh sets it: its Python stages, its commit
# in the manifest).
#
#   bash scripts/frozen-compiler.sh de9c492 scripts/frozen-patches/de9c492/verify-token-scale.patch
#
# Used by the hard study for one deviation (README: the hard study's "Deviation"): the encoder check of
# `verify` at de9c492 has an absolute tolerance that one float32 ulp of large tokens exceeds.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -eq 2 ] || { echo "usage: $0 COMMIT PATCH (prints the patched monolift-compile's path)" >&2; exit 2; }
commit="$(git -C "$root" rev-parse --verify "$1^{commit}")" || { echo "frozen-compiler: no commit $1" >&2; exit 2; }
patch="$(cd "$(dirname "$2")" && pwd)/$(basename "$2")"
[ -f "$patch" ] || { echo "frozen-compiler: no patch $2" >&2; exit 2; }
name="$(basename "$patch" .patch)"
wt="$(dirname "$root")/frozen-${commit:0:12}-$name"
if [ ! -d "$wt" ]; then
  git -C "$root" worktree add --detach "$wt" "$commit" >&2
fi
[ "$(git -C "$wt" rev-parse HEAD)" = "$commit" ] || { echo "frozen-compiler: $wt is not at $commit" >&2; exit 2; }
if git -C "$wt" apply --reverse --check "$patch" 2>/dev/null; then
  :  # applied before
elif [ -z "$(git -C "$wt" status --porcelain --untracked-files=no)" ]; then
  git -C "$wt" apply "$patch"
else
  echo "frozen-compiler: $wt has changes other than $patch:" >&2
  git -C "$wt" status --short >&2
  exit 2
fi
# The frozen worktree's build, when there is one, saves the dependencies' cold build.
frozen="$(dirname "$root")/frozen-${commit:0:12}/target"
if [ ! -d "$wt/target" ] && [ -d "$frozen/release" ]; then
  cp -a "$frozen" "$wt/target"
fi
(cd "$wt" && cargo build --release -p monolift-converter --bin monolift-compile >&2)
echo "$wt/target/release/monolift-compile"
