#!/usr/bin/env bash
# Miri over the code it can run (CONTRIBUTING.md, "Miri"): the allocator's free lists and the
# fork-join pool (with its UnsafeCell job hand-off), the action sampler and clamp, the
# manifest's parsing and self-hash, and the npz reader. Needs a nightly toolchain with the
# miri and rust-src components; a nightly already here is used as it is (not updated), one
# missing is installed. Where none can be had, this says so and skips (exit 0).
#   -Zmiri-disable-isolation   the npz and hash tests read and write temporary files
#   -Zmiri-ignore-leaks        the shared pool's workers live as long as the process
#   -Zmiri-deterministic-floats  the seeded sampler's test compares ln/sin/cos results bit
#                              for bit, which Miri otherwise perturbs on purpose
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if ! cargo +nightly miri --version >/dev/null 2>&1; then
  if ! rustup toolchain install nightly --profile minimal --component miri,rust-src; then
    echo "miri: SKIPPED: no nightly toolchain with miri could be installed on this machine"
    exit 0
  fi
fi
cargo +nightly miri --version
export MIRIFLAGS="-Zmiri-disable-isolation -Zmiri-ignore-leaks -Zmiri-deterministic-floats"
cargo +nightly miri setup
cargo +nightly miri test -p monolift-runtime --no-default-features --lib
cargo +nightly miri test -p monolift-artifact --lib
cargo +nightly miri test -p monolift-converter --no-default-features --lib npz
echo "miri: no undefined behaviour found"
