#!/usr/bin/env python3
"""Where a command's threads wait: runs it, samples /proc/PID/task/*/ every half millisecond
between two lines of its output, and prints, per thread (cubecl's device servers by name), the
share of samples it was running and the share blocked in each system call, with the library that
made the call (the user-space program counter /proc/TID/syscall reports, looked up in
/proc/PID/maps). For the device machines, which have no perf: a spinning wait shows as running,
a parked one as futex or (clock_)nanosleep, a CUDA driver wait as ioctl or sched_yield in libcuda.

Also counts, per sampled step, the lines of the command's output that are not bench's own (cubecl's
memory and streaming loggers, when cubecl.toml sends them to stderr), by their text with the
numbers taken out.

Usage: waits.py --from 'bench: train 4/' --to 'bench: infer 1/' --log FILE -- CMD ARGS...
"""
import argparse
import collections
import os
import re
import subprocess
import sys
import threading
import time

SYSCALLS = {0: "read", 1: "write", 7: "poll", 9: "mmap", 11: "munmap", 16: "ioctl", 23: "select",
            24: "sched_yield", 28: "madvise", 35: "nanosleep", 202: "futex", 230: "clock_nanosleep",
            232: "epoll_wait", 270: "pselect6", 271: "ppoll", 281: "epoll_pwait", 441: "epoll_pwait2"}


def thread_group(pid, tid, comm):
    if tid == pid:
        return "main"
    return re.sub(r"[-_:]?\d+(-\d+)*$", "", comm) or comm


class Maps:
    """The mapped file of an address, from /proc/PID/maps (reread when an address is not found)."""

    def __init__(self, pid):
        self.pid, self.ranges = pid, []

    def reload(self):
        self.ranges = []
        with open(f"/proc/{self.pid}/maps") as f:
            for line in f:
                parts = line.split()
                lo, hi = (int(v, 16) for v in parts[0].split("-"))
                self.ranges.append((lo, hi, os.path.basename(parts[5]) if len(parts) > 5 else "anon"))

    def name(self, addr):
        for attempt in range(2):
            for lo, hi, name in self.ranges:
                if lo <= addr < hi:
                    return name
            if attempt == 0:
                self.reload()
        return "?"


def sample(pid, maps, counts, tids_of):
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return
    for t in tids:
        base = f"/proc/{pid}/task/{t}"
        try:
            with open(base + "/comm") as f:
                comm = f.read().strip()
            with open(base + "/syscall") as f:
                sc = f.read().split()
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        group = thread_group(pid, int(t), comm)
        if not sc or sc[0] == "running":
            what = "running"
        elif sc[0] == "-1":
            what = "blocked outside a system call"
        else:
            nr = int(sc[0])
            what = f"{SYSCALLS.get(nr, f'syscall {nr}')} ({maps.name(int(sc[-1], 16))})"
        counts[group][what] += 1
        tids_of[group].add(t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--from", dest="start", required=True, help="output line that starts sampling")
    ap.add_argument("--to", dest="stop", required=True, help="output line that stops it")
    ap.add_argument("--log", required=True, help="the command's whole output")
    ap.add_argument("--step", default="bench: train ", help="output lines that end a step")
    ap.add_argument("cmd", nargs=argparse.REMAINDER)
    args = ap.parse_args()
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    sampling = threading.Event()
    done = threading.Event()
    counts = collections.defaultdict(collections.Counter)
    tids_of = collections.defaultdict(set)
    extra = []  # (step line, Counter of other lines before it)

    def read_output():
        pending = collections.Counter()
        with open(args.log, "w") as log:
            for line in proc.stdout:
                log.write(line)
                if line.startswith("bench:") or line.startswith("|"):
                    print(line, end="", flush=True)
                if args.start in line:
                    sampling.set()
                if args.stop in line:
                    sampling.clear()
                    done.set()
                if line.startswith(args.step):
                    extra.append((line.split("(")[0].strip(), pending))
                    pending = collections.Counter()
                elif not line.startswith("bench:"):
                    pending[re.sub(r"\d+(\.\d+)?", "N", line.strip())[:100]] += 1
        done.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    maps = Maps(proc.pid)
    sweeps, began = 0, None
    while not done.is_set() and proc.poll() is None:
        if sampling.is_set():
            began = began or time.time()
            sample(proc.pid, maps, counts, tids_of)
            sweeps += 1
            time.sleep(0.0005)
        else:
            time.sleep(0.005)
    seconds = time.time() - began if began else 0.0
    proc.wait()
    reader.join()

    print(f"\n{sweeps} samples of every thread in {seconds:.1f} s, between '{args.start}' and '{args.stop}'")
    print("| thread | threads | state | share of its samples |\n|---|---|---|---|")
    order = sorted(counts, key=lambda g: (g != "main", g))
    for g in order:
        c, total = counts[g], sum(counts[g].values())
        for what, n in c.most_common(6):
            print(f"| {g} | {len(tids_of[g])} | {what} | {100 * n / total:.1f} % |")
    other = [(step, c) for step, c in extra if c]
    if other:
        print("\nother output lines before each step line (numbers as N):")
        for step, c in other:
            print(f"{step}: " + "; ".join(f"{n} x {text}" for text, n in c.most_common(5)))
    sys.exit(proc.returncode)


if __name__ == "__main__":
    main()
