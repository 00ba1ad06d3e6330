#!/usr/bin/env bash
# Everything tools/device/h100.sh needs, made on this (CPU-only) machine before a device call:
# the CUDA release build xz-compressed at .device/bin/corrmoe-launch.xz (with AUTOTUNE=1 also the
# build with cubecl's autotuning at .device/bin/autotune.xz), the shared libraries it
# links that the device image may lack at .device/lib, the PyTorch reference at .device/torch-ref.
# A cold build takes 30 min on 2 cores; CARGO_TARGET_DIR keeps it apart from the CPU test build.
# Then: device run with carry [".device"] and `bash tools/device/h100.sh STAGE...`.
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-cuda}"
# build FEATURES TARGET_DIR NAME: the release binary, xz-compressed at .device/bin/NAME.xz
build() {
  CARGO_TARGET_DIR="$2" cargo build --release -p corrmoe-launch --features "$1"
  mkdir -p .device/bin
  xz -T2 -6 -c "$2/release/corrmoe-launch" > ".device/bin/$3.xz.tmp"
  mv ".device/bin/$3.xz.tmp" ".device/bin/$3.xz"
}
build cuda "$CARGO_TARGET_DIR" corrmoe-launch
# AUTOTUNE=1: also the build with cubecl's autotuning (h100.sh's stage `tuned`), in a target
# directory of its own (the features differ all the way down to burn-cubecl).
if [ -n "${AUTOTUNE:-}" ]; then build cuda,autotune "$CARGO_TARGET_DIR-autotune" autotune; fi
bin="$CARGO_TARGET_DIR/release/corrmoe-launch"
mkdir -p .device/lib
# The C runtime is the device's own; everything else the binary links (libhdf5 and its needs) travels.
cp -L $(ldd "$bin" | awk '/=>/ {print $3}' | grep -v -E '/lib(c|m|gcc_s|pthread|dl|rt|resolv)\.so') .device/lib/
# The same libraries xz-compressed (6 MB instead of 20), for calls whose carry (64 MiB in all)
# also takes the real training dumps: carry .device/lib.txz instead of .device/lib.
tar -cf - -C .device/lib . | xz -T2 -6 > .device/lib.txz
rm -rf .device/torch-ref && cp -r ../shared/tools/torch-ref .device/torch-ref
du -sh .device/*
