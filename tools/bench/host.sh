#!/usr/bin/env bash
# The host's cost of a training step as the batch grows, on this machine (no GPU needed): `bench`
# over lavapipe (Mesa's Vulkan on the CPU, which runs the same burn-fusion, burn-autodiff and
# cubecl launch code as CUDA) at B = 2, 8, 32, one table row each. The figures that are the
# software's own: operations recorded per step and the blocks fusion runs them in (equal on every
# device), and the main thread's CPU time per step. Over lavapipe the main thread also spins while
# the device catches up, so its CPU time is an upper bound of the host's work; the device threads'
# time is lavapipe's. Usage:
#   tools/bench/host.sh [BIN] [BENCH ARGS...]   (BIN: a build with the `wgpu` feature,
#   default target/debug/corrmoe-launch; BENCH ARGS are added, e.g. --n 256 or --set ...)
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/debug/corrmoe-launch}; shift || true
BATCHES=${BATCHES:-2 8 32}
# The tests' small network by default: the same operations per layer, in fewer layers.
SMALL=(--set model.channels=32 --set model.clusters=16 --set model.width=64 --set model.stack_depth=2
       --set model.stem_resblocks=1)
dir=$(mktemp -d); trap 'rm -rf "$dir"' EXIT
for b in $BATCHES; do
  CUBECL_WGPU_DEFAULT_DEVICE=Cpu "$bin" bench --device wgpu --batch "$b" --n 128 --steps 2 --warmup 3 \
    "${SMALL[@]}" "$@" --json "$dir/$b.json" >/dev/null 2>"$dir/$b.log" ||
    { echo "bench at B=$b failed:"; tail -5 "$dir/$b.log"; exit 1; }
done
python3 - "$dir" $BATCHES <<'PY'
import json, sys
d, batches = sys.argv[1], sys.argv[2:]
print("| B | N | step ms | main thread CPU ms | device threads CPU ms | operations | blocks |")
print("|---|---|---|---|---|---|---|")
for b in batches:
    r = json.load(open(f"{d}/{b}.json"))
    print(f"| {b} | {r['n']} | {r['train_ms']:.0f} | {r['train_host_main_ms']:.0f} | "
          f"{r['train_host_servers_ms']:.0f} | {r['train_ops']} | {r['train_blocks']} |")
PY
