"""h5py side of the datasets benchmark: the reads behind `info`, `filter` and
`split`, done the way a robomimic-style script does them, on the same file.

Usage: datasets_h5py.py DATA.h5   (prints JSON; best of 3 runs each)
"""
import json
import os
import shutil
import sys
import time

import h5py
import numpy as np


def demos_of(f):
    names = list(f["data"].keys())
    return sorted(names, key=lambda e: int(e[5:]))


def info_attrs(path):
    """Per-demo attributes through the links (robomimic get_dataset_info style)."""
    with h5py.File(path, "r") as f:
        demos = demos_of(f)
        lens = [int(f["data/" + d].attrs["num_samples"]) for d in demos]
        succ = [bool(f["data/" + d].attrs["success"]) for d in demos]
        return len(demos), sum(lens), float(np.mean(succ))


def info_actions(path):
    """Action ranges: read every demo's actions (what robomimic's info tool does)."""
    with h5py.File(path, "r") as f:
        lo, hi = None, None
        for d in demos_of(f):
            a = f["data/{}/actions".format(d)][()]
            lo = a.min(0) if lo is None else np.minimum(lo, a.min(0))
            hi = a.max(0) if hi is None else np.maximum(hi, a.max(0))
        return lo, hi


def info_index(path):
    """The same summary from our index table (the reads `dataset info` does)."""
    with h5py.File(path, "r") as f:
        n = f["index/num_samples"][()]
        s = f["index/success"][()]
        lo = f["index/action_min"][()].min(0)
        hi = f["index/action_max"][()].max(0)
        return len(n), int(n.sum()), float(s.mean()), lo, hi


def filter_and_split(path):
    """Select successful demos by attribute, write a mask, split 80/20."""
    with h5py.File(path, "r+") as f:
        demos = demos_of(f)
        good = [d for d in demos if bool(f["data/" + d].attrs["success"])]
        if "mask/bench_good" in f:
            del f["mask/bench_good"]
        f["mask/bench_good"] = np.array(good, dtype="S")
        rng = np.random.default_rng(0)
        perm = rng.permutation(len(demos))
        n_val = int(round(0.2 * len(demos)))
        for k, sel in (("bench_valid", perm[:n_val]), ("bench_train", perm[n_val:])):
            if "mask/" + k in f:
                del f["mask/" + k]
            f["mask/" + k] = np.array(sorted((demos[i] for i in sel), key=lambda e: int(e[5:])), dtype="S")


def best(fn, *a):
    t = []
    for _ in range(3):
        s = time.perf_counter()
        fn(*a)
        t.append(time.perf_counter() - s)
    return min(t)


def main():
    path = sys.argv[1]
    out = {
        "h5py_info_attrs_s": best(info_attrs, path),
        "h5py_info_actions_s": best(info_actions, path),
        "h5py_info_index_s": best(info_index, path),
    }
    # In-place edit on a copy of the manifest beside it (external links are
    # relative to the manifest's folder); h5py edits are not atomic, so the
    # benchmark file itself is left alone.
    copy = path + ".h5pycopy.h5"
    shutil.copy(path, copy)
    try:
        out["h5py_filter_split_s"] = best(filter_and_split, copy)
    finally:
        os.remove(copy)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
