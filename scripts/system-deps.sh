#!/usr/bin/env bash
# Debian packages the project needs: OpenCV + clang for monolift-runtime's `camera`
# feature, Mesa EGL for MuJoCo's off-screen rendering, tcmalloc for the hard study's units
# (scripts/study_units.py --preload), g++ for the training GroupNorm kernel (train.fused_norm,
# built on first use). Installs only what is missing.
set -euo pipefail
pkgs=(libopencv-dev clang libclang-dev g++ libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 pkg-config libtcmalloc-minimal4)
missing=()
for p in "${pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  echo "system-deps: all present"
  exit 0
fi
echo "system-deps: installing ${missing[*]}"
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
