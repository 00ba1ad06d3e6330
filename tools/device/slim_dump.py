#!/usr/bin/env python3
"""A dump small enough to carry to the device machine (its carry holds 64 MiB in all): only the
groups training reads (xs, ys, Rs, ts, pair_names, scene_names), and with --n at most N
correspondences per pair, a seeded subsample (the loader subsamples to data.n anyway).
Usage: slim_dump.py IN OUT [--n 1000] [--seed 0]    (needs h5py, numpy)"""
import argparse

import h5py
import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("src")
ap.add_argument("dst")
ap.add_argument("--n", type=int, default=0, help="most correspondences per pair (0: all)")
ap.add_argument("--seed", type=int, default=0)
a = ap.parse_args()
rng = np.random.default_rng(a.seed)
with h5py.File(a.src, "r") as src, h5py.File(a.dst, "w") as dst:
    for g in ("xs", "ys", "Rs", "ts"):
        dst.create_group(g)
    for k in src["xs"]:
        xs, ys = src["xs"][k][()], src["ys"][k][()]
        n = xs.shape[1]
        keep = np.sort(rng.choice(n, a.n, replace=False)) if 0 < a.n < n else np.arange(n)
        dst["xs"][k] = xs[:, keep, :]
        dst["ys"][k] = ys[keep]
        dst["Rs"][k] = src["Rs"][k][()]
        dst["ts"][k] = src["ts"][k][()]
    for name in ("pair_names", "scene_names"):
        if name in src:
            dst.create_dataset(name, data=src[name][()], dtype=h5py.string_dtype())
    for key, value in src.attrs.items():
        dst.attrs[key] = value
    dst.attrs["slimmed"] = f"tools/device/slim_dump.py --n {a.n} --seed {a.seed} from {a.src}"
