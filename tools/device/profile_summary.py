"""Sums the kernel tables cubecl's profiler writes (one per device sync) by kernel name and prints
the largest: `python3 profile_summary.py profile.log [top]`."""
import re
import sys
from collections import defaultdict

UNITS = {"ns": 1e-6, "µs": 1e-3, "us": 1e-3, "ms": 1.0, "s": 1e3}


def ms(text):
    m = re.fullmatch(r"([0-9.]+)\s*(ns|µs|us|ms|s)", text.strip())
    return float(m.group(1)) * UNITS[m.group(2)] if m else None


def main():
    path, top = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 40
    total, count = defaultdict(float), defaultdict(int)
    for line in open(path, encoding="utf-8", errors="replace"):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or cells[0] in ("Name", "Total"):
            continue
        t = ms(cells[1])
        if t is None or not cells[2].isdigit():
            continue
        total[cells[0]] += t
        count[cells[0]] += int(cells[2])
    grand = sum(total.values()) or 1.0
    print(f"{'ms':>10} {'calls':>7} {'%':>5}  kernel   (total {grand:.1f} ms, {sum(count.values())} launches)")
    for name, t in sorted(total.items(), key=lambda kv: -kv[1])[:top]:
        print(f"{t:10.2f} {count[name]:7d} {100 * t / grand:5.1f}  {name[:150]}")


if __name__ == "__main__":
    main()
