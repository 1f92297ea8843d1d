#!/usr/bin/env bash
# Bounded fuzzing of decode + validate + inspect + strip (cargo-fuzz / libFuzzer).
#   MONOLIFT_FUZZ_SECONDS  how long to fuzz (default 60)
# New inputs go to a temporary corpus; the committed seeds are only read.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
secs="${MONOLIFT_FUZZ_SECONDS:-60}"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$root/converter/fuzz"
# cargo-fuzz needs nightly flags (-Zsanitizer); RUSTC_BOOTSTRAP lets the stable toolchain take them.
RUSTC_BOOTSTRAP=1 cargo fuzz run decode_inspect_strip --fuzz-dir . "$work" corpus/decode_inspect_strip \
  -- -max_total_time="$secs" -rss_limit_mb=2048 2>&1 | tail -4
echo "fuzz: ${secs} s without a crash"
