#!/usr/bin/env python3
"""One training step's kernels from Nsight Compute's launches (h100.sh's stage ncu: `ncu --metrics
gpu__time_duration.sum --csv --page raw` over `bench --warmup 1 --steps 1`): finds the step by
the period with which the launch sequence repeats (the warm-up step and the timed one launch the
same kernels in the same order), and prints the timed step's GPU time by kind of kernel and its
largest kernels, one row each.

Usage: ncu_summary.py ncu.csv [top]
"""
import collections
import csv
import re
import sys

KINDS = ("matmul", "reduce_kernel_fused", "reduce_with_indices", "reduce_kernel", "elemwise_fuse",
         "kernel_binop", "kernel_scalar_binop", "copy_kernel", "slice", "select_assign", "select",
         "scatter", "gather", "full_kernel")


def launches(path):
    """(kernel name, nanoseconds, grid, block) of every profiled launch, in launch order."""
    with open(path, encoding="utf-8", errors="replace") as f:
        rows = csv.reader(line for line in f if not line.startswith("=="))
        header, units = next(rows), next(rows)
        name, time, grid, block = (header.index(k) for k in
                                   ("Kernel Name", "gpu__time_duration.sum", "Grid Size", "Block Size"))
        assert units[time] == "ns", f"gpu__time_duration in {units[time]}, not ns"
        return [(r[name], float(r[time].replace(",", "")), r[grid], r[block]) for r in rows]


def step_period(names, shortest=500):
    """The period of the launch sequence and where it starts repeating: the shift under which
    most launches (sampled) meet the same kernel, then the first launch from which 100 in a row do."""
    n = len(names)
    best = max(range(shortest, n // 2),
               key=lambda p: sum(names[i] == names[i + p] for i in range(0, n - p, 7)) / len(range(0, n - p, 7)))
    same = [names[i] == names[i + best] for i in range(n - best)]
    start = next(i for i in range(len(same) - 100) if all(same[i:i + 100]))
    return best, start


def base_name(name):
    """A kernel's name without its argument list."""
    return re.sub(r"\(.*", "", name)


def kind(name):
    return next((k for k in KINDS if base_name(name).startswith(k)), "other")


def main():
    path, top = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 15
    rows = launches(path)
    period, start = step_period([r[0] for r in rows])
    warm_up = rows[start:start + period]
    step = rows[start + period:start + 2 * period]
    if len(step) < period:
        # the profiled launches end inside the timed step: the warm-up step, whole, instead
        print(f"{path}: {len(rows)} launches hold one step of {period} and part of the next "
              "(more with NCU_LAUNCHES): the warm-up step's kernels")
        step, start = warm_up, start - period
    total = sum(r[1] for r in step) / 1e6
    print(f"one training step: {period} launches from launch {start + period}, {total:.1f} ms of GPU time "
          f"(kernels one at a time; the warm-up step: {sum(r[1] for r in warm_up) / 1e6:.1f} ms)\n")
    by_kind = collections.defaultdict(lambda: [0, 0.0])
    for r in step:
        k = by_kind[kind(r[0])]
        k[0] += 1
        k[1] += r[1] / 1e6
    print("| kind | launches | ms | share |\n|---|---|---|---|")
    for k, (count, ms) in sorted(by_kind.items(), key=lambda kv: -kv[1][1]):
        print(f"| {k} | {count} | {ms:.1f} | {100 * ms / total:.1f} % |")
    short = sum(1 for r in step if r[1] < 1e4)
    print(f"\n{short} launches under 10 us: {sum(r[1] for r in step if r[1] < 1e4) / 1e6:.1f} ms")
    by_kernel = collections.defaultdict(lambda: [0, 0.0, set()])
    for r in step:
        k = by_kernel[base_name(r[0])]
        k[0] += 1
        k[1] += r[1] / 1e6
        k[2].add(r[2])
    print(f"\nthe {top} kernels that took the most time:\n| kernel | launches | ms | grids |\n|---|---|---|---|")
    for name, (count, ms, grids) in sorted(by_kernel.items(), key=lambda kv: -kv[1][1])[:top]:
        shown = ", ".join(sorted(grids)[:3]) + (", ..." if len(grids) > 3 else "")
        print(f"| `{name[:72]}` | {count} | {ms:.1f} | {shown} |")


if __name__ == "__main__":
    main()
