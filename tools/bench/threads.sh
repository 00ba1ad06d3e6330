#!/usr/bin/env bash
# Where a GPU training step's host time goes, on this machine (no GPU needed): `bench` of the
# paper's network over lavapipe under `perf record`, the samples of the timed steps counted per
# thread, with those spent waiting in cubecl's channel (a full queue's spin, yield and sleep, a
# server's idle loop) set apart from the work. The main thread records the operations; DSU-* is
# burn-fusion's server; DSD-* is cubecl's runtime and, over lavapipe, the kernels themselves.
# A `burn.toml` in the working directory changes burn's configuration as in any run (e.g.
# `[fusion.beam_search]` / `max_blocks = 5`, burn's default). Needs `perf` (Debian: linux-perf).
# Usage:
#   tools/bench/threads.sh [BIN] [BENCH ARGS...]   (BIN: a build with the `wgpu` feature,
#   default target/debug/corrmoe-launch; BENCH ARGS are added, e.g. --set ...)
set -euo pipefail
bin=$(realpath "${1:-target/debug/corrmoe-launch}"); shift || true
STEPS=${STEPS:-4}
dir=$(mktemp -d); trap 'rm -rf "$dir"' EXIT
CUBECL_WGPU_DEFAULT_DEVICE=Cpu perf record -q -F 999 -o "$dir/perf.data" -- "$bin" bench \
  --device wgpu --batch 1 --n 32 --steps "$STEPS" --warmup 2 "$@" >"$dir/bench.txt" 2>&1 ||
  { echo "bench failed:"; tail -5 "$dir/bench.txt"; exit 1; }
# The timed steps' window: each line gives the step's length and the seconds since launch at its end.
first=$(perf script -i "$dir/perf.data" -F time 2>/dev/null | head -1 | tr -d ' :' || true)
window=$(python3 - "$dir/bench.txt" "$first" <<'PY'
import re, sys
steps = [(float(m[1]), float(m[2])) for m in re.finditer(
    r"bench: train \d+/\d+: ([0-9.]+) ms \(([0-9.]+) s since launch", open(sys.argv[1]).read())]
t0 = float(sys.argv[2])
print(f"{t0 + steps[0][1] - steps[0][0] / 1e3:.6f},{t0 + steps[-1][1]:.6f}")
PY
)
perf script -i "$dir/perf.data" --time "$window" -F comm,ip,sym 2>/dev/null | python3 -c '
import collections, re, sys
steps = int(sys.argv[1])
wait = re.compile(r"enqueue|submit_inner|sched_yield|nanosleep|Server::start|finish_task_switch|__schedule")
count = collections.Counter()
for line in sys.stdin:
    parts = line.split(None, 2)
    if not parts:
        continue
    thread = re.sub(r"-\d+-\d+$", "-*", parts[0])
    count[(thread, bool(wait.search(parts[2] if len(parts) > 2 else "")))] += 1
ms = lambda n: n / steps / 0.999
print(f"| thread | work, ms a step | waiting, ms a step |")
print(f"|---|---|---|")
for thread in sorted({t for t, _ in count}):
    print(f"| {thread} | {ms(count[(thread, False)]):.0f} | {ms(count[(thread, True)]):.0f} |")
' "$STEPS"
grep -E "^operations per training step" "$dir/bench.txt"
