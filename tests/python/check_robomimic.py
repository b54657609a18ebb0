"""Checks a dexbridge dataset the way robomimic's loader reads it (h5py only).

Usage: check_robomimic.py DATA.h5 [EXPECTED_EPISODES]
Prints one JSON line with what it read; exits non-zero on any violation.
"""
import json
import os
import sys

import h5py
import numpy as np


def main() -> int:
    path = sys.argv[1]
    expected = int(sys.argv[2]) if len(sys.argv) > 2 else None
    # Open from another working directory: external links must resolve
    # relative to the manifest, not the caller's cwd.
    os.chdir("/")
    with h5py.File(path, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert {"env_name", "type", "env_kwargs"} <= set(env_args), env_args
        demos = list(f["data"].keys())
        inds = np.argsort([int(elem[5:]) for elem in demos])
        demos = [demos[i] for i in inds]
        assert all(d.startswith("demo_") for d in demos), demos
        total = 0
        steps = []
        for ep in demos:
            g = f["data/{}".format(ep)]
            n = int(g.attrs["num_samples"])
            actions = f["data/{}/actions".format(ep)][()]
            assert actions.shape[0] == n, (ep, actions.shape, n)
            assert actions.dtype == np.float32
            assert np.all(actions >= -1.0) and np.all(actions <= 1.0), ep
            assert f["data/{}/actions_raw".format(ep)].shape == actions.shape
            for k in ("rewards", "dones", "states"):
                assert f["data/{}/{}".format(ep, k)].shape[0] == n, (ep, k)
            for k in env_args["env_kwargs"]["obs_keys"]:
                assert f["data/{}/obs/{}".format(ep, k)].shape[0] == n, (ep, k)
                assert f["data/{}/next_obs/{}".format(ep, k)].shape[0] == n, (ep, k)
            bool(g.attrs["success"])
            json.loads(g.attrs["tags"])
            total += n
            steps.append(n)
        assert int(f["data"].attrs["total"]) == total, (f["data"].attrs["total"], total)
        masks = {}
        if "mask" in f:
            for k in f["mask"].keys():
                raw = f["mask/{}".format(k)][:]
                assert raw.dtype.kind == "S", (k, raw.dtype)
                names = [elem.decode("utf-8") for elem in np.array(raw)]
                assert set(names) <= set(demos), (k, names)
                masks[k] = names
        if "train" in masks and "valid" in masks:
            assert not set(masks["train"]) & set(masks["valid"])
        if expected is not None:
            assert len(demos) == expected, (len(demos), expected)
    print(json.dumps({"episodes": len(demos), "total": total, "masks": masks}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
