#!/usr/bin/env python3
"""The GPU-step table of docs/performance.md from one `tools/device/h100.sh` run's results.

Usage: report.py DIR   (DIR holds corrmoe_bench.{txt,json}, optionally warm_bench.{txt,json},
tuned_bench.{txt,json} and torch_bench.json, as the `opt`, `warm`, `tuned` and `torch` stages
write them). The first step's time is
read from bench's progress lines (seconds since launch at the end of training step 1, with what
it compiled and tuned); steady ms/step, it/s and peak memory from the JSON files (a run cut off
before its JSON, by a stage's time limit, gets the median of the timed training steps it printed
and no peak). Peak memory is
what the allocators reserved (cubecl's pools, PyTorch's caching allocator). The ratio is PyTorch's
ms/step over corrmoe's cold-run steady ms/step: above 1, corrmoe is faster.
"""
import json
import re
import sys
from pathlib import Path

FIRST = re.compile(r"bench: train 1/\d+ \(warm-up\): [\d.]+ ms \(([\d.]+) s since launch"
                   r"(?:, (\d+) kernels compiled, (\d+) autotune runs)?(?:; [^)]*)?\)")
TIMED = re.compile(r"bench: train \d+/\d+: ([\d.]+) ms")
# a timed training step's end, in seconds since launch
TIMED_END = re.compile(r"bench: train \d+/\d+: ([\d.]+) ms \(([\d.]+) s since launch")


def corrmoe(d, name):
    """(first step s, kernels, tunes, ms/step, peak GiB) of one bench run, or None."""
    txt, js = d / f"{name}.txt", d / f"{name}.json"
    if not txt.exists():
        return None
    log = txt.read_text(errors="replace")
    m = FIRST.search(log)
    first = (float(m[1]), m[2], m[3]) if m else (None, None, None)
    if js.exists():
        r = json.loads(js.read_text())
        return (*first, r.get("train_ms"), r.get("train_peak_gib"))
    timed = sorted(float(t) for t in TIMED.findall(log))
    return (*first, timed[len(timed) // 2] if timed else None, None)


def utilization(d, name):
    """(mean GPU utilization %, samples) over the timed training steps of the bench run whose
    nvidia-smi samples the `opt` stage kept (smi_opt.csv, launch_opt.txt), or None."""
    smi, launch, txt = d / "smi_opt.csv", d / "launch_opt.txt", d / f"{name}.txt"
    if not (smi.exists() and launch.exists() and txt.exists()):
        return None
    from datetime import datetime
    t0 = float(launch.read_text())
    steps = [(float(e) - float(ms) / 1e3, float(e)) for ms, e in TIMED_END.findall(txt.read_text(errors="replace"))]
    if not steps:
        return None
    start, end = t0 + steps[0][0], t0 + steps[-1][1]
    util = []
    for line in smi.read_text().splitlines():
        parts = [p.strip() for p in line.split(",")]
        try:
            t = datetime.strptime(parts[0], "%Y/%m/%d %H:%M:%S.%f").timestamp()
            u = float(parts[1])
        except (ValueError, IndexError):
            continue
        if start <= t <= end:
            util.append(u)
    return (sum(util) / len(util), len(util)) if util else None


def num(x, f="{:.1f}"):
    return "n/a" if x is None else f.format(x)


def main(d):
    torch = json.loads((d / "torch_bench.json").read_text()) if (d / "torch_bench.json").exists() else {}
    card = torch.get("env", {}).get("gpu", "?")
    cmd = "corrmoe-launch bench --device cuda --batch 32 --n 2000 --steps 10 --warmup 3"
    print(f"card: {card}")
    print("| run | command | first step since launch s (kernels / autotunes) | steady ms/step | it/s | peak GiB |")
    print("|---|---|---|---|---|---|")
    base = None
    runs = (("corrmoe, cold", "corrmoe_bench"), ("corrmoe, warm (caches of the cold run)", "warm_bench"),
            ("corrmoe built with autotune, cold", "tuned_bench"))
    for label, name in runs:
        r = corrmoe(d, name)
        if r is None:
            continue
        first, k, t, ms, peak = r
        base = base or ms
        built = f" ({k} / {t})" if k is not None else ""
        it = None if ms is None else 1e3 / ms
        print(f"| {label} | `{cmd}` | {num(first)}{built} | {num(ms)} | {num(it, '{:.2f}')} | {num(peak, '{:.2f}')} |")
    for m in torch.get("modes", []):
        moe = m.get("config", {}).get("moe_impl")
        label = f"PyTorch {m['mode']}" + (f" ({moe} MoE)" if moe else "")
        if "error" in m:
            print(f"| {label} | `bench.py --B 32 --N 2000` | skipped: {m['error'][:60]} | | | |")
            continue
        first = m.get("train_first_step_ms")
        print(f"| {label} | `bench.py --B 32 --N 2000 --modes {m['mode']}` | {num(first and first / 1e3)} (first step) "
              f"| {num(m['train_ms'])} | {num(m['train_it_s'], '{:.2f}')} | {num(m.get('train_peak_reserved_gib'), '{:.2f}')} |")
    js = d / "corrmoe_bench.json"
    if js.exists():
        r = json.loads(js.read_text())
        if r.get("train_host_main_ms") is not None and r.get("train_ms"):
            print(f"corrmoe, cold, per timed step: main thread CPU {r['train_host_main_ms']:.0f} ms "
                  f"({100 * r['train_host_main_ms'] / r['train_ms']:.0f} % of the step), device threads "
                  f"{r['train_host_servers_ms']:.0f} ms, {r.get('train_ops')} operations in {r.get('train_blocks')} blocks")
    u = utilization(d, "corrmoe_bench")
    if u:
        print(f"corrmoe, cold: GPU utilization over the timed steps (nvidia-smi, 200 ms): mean {u[0]:.1f} % of {u[1]} samples")
    if base and torch.get("modes"):
        ratios = [f"{m['mode']} {m['train_ms'] / base:.2f}x" for m in torch["modes"] if "error" not in m]
        print("PyTorch ms/step over corrmoe's (above 1: corrmoe faster): " + ", ".join(ratios))


if __name__ == "__main__":
    if len(sys.argv) != 2 or not Path(sys.argv[1]).is_dir():
        sys.exit("usage: report.py DIR (the $OUT of tools/device/h100.sh)")
    main(Path(sys.argv[1]))
