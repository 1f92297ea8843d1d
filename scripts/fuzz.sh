#!/usr/bin/env bash
# Bounded fuzzing (cargo-fuzz / libFuzzer) of the converter's decode + validate + inspect +
# strip, then of the runtime's artifact loader (manifest and model files together).
#   MONOLIFT_FUZZ_SECONDS  how long to fuzz each target (default 60)
# New inputs go to a temporary corpus; the committed seeds are only read.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
secs="${MONOLIFT_FUZZ_SECONDS:-60}"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$root/converter/fuzz"
# cargo-fuzz needs nightly flags (-Zsanitizer); RUSTC_BOOTSTRAP lets the stable toolchain take them.
for target in decode_inspect_strip artifact_load; do
  mkdir -p "$work/$target"
  RUSTC_BOOTSTRAP=1 cargo fuzz run "$target" --fuzz-dir . "$work/$target" "corpus/$target" \
    -- -max_total_time="$secs" -rss_limit_mb=2048 2>&1 | tail -4
  echo "fuzz: $target ${secs} s without a crash"
done
