#!/usr/bin/env bash
# Everything tools/device/h100.sh needs, made on this (CPU-only) machine before a device call:
# the CUDA release build xz-compressed at .device/bin/corrmoe-launch.xz, the shared libraries it
# links that the device image may lack at .device/lib, the PyTorch reference at .device/torch-ref.
# A cold build takes 30 min on 2 cores; CARGO_TARGET_DIR keeps it apart from the CPU test build.
# Then: device run with carry [".device"] and `bash tools/device/h100.sh STAGE...`.
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-cuda}"
cargo build --release -p corrmoe-launch --features cuda
bin="$CARGO_TARGET_DIR/release/corrmoe-launch"
mkdir -p .device/bin .device/lib
xz -T2 -6 -c "$bin" > .device/bin/corrmoe-launch.xz.tmp
mv .device/bin/corrmoe-launch.xz.tmp .device/bin/corrmoe-launch.xz
# The C runtime is the device's own; everything else the binary links (libhdf5 and its needs) travels.
cp -L $(ldd "$bin" | awk '/=>/ {print $3}' | grep -v -E '/lib(c|m|gcc_s|pthread|dl|rt|resolv)\.so') .device/lib/
rm -rf .device/torch-ref && cp -r ../shared/tools/torch-ref .device/torch-ref
du -sh .device/*
