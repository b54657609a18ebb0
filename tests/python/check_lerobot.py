"""Loads a `dexbridge dataset export --format lerobot` directory with the real
LeRobot package (LeRobotDataset(repo_id, root=DIR), offline) and compares it
with the HDF5 dataset it came from, read with h5py.

usage: check_lerobot.py DIR DATA.h5
       check_lerobot.py make DIR
The first form checks frame and episode counts, episode boundaries, states, actions,
rewards, dones and success labels (float32-exact), meta.stats against numpy
and against LeRobot's own aggregate of the per-episode stats, the task text,
and action chunks with padding at episode ends (delta_timestamps).
Prints a JSON summary; exits non-zero with the first mismatch.
The second writes DIR with LeRobot's own writer (LeRobotDataset.create,
add_frame, save_episode, finalize): 3 episodes of 5, 7 and 6 frames at 30
fps, with state [e, t, e*t, 0.5], action [0.1 t, -e, t + e], reward t/10 and
done on the last frame, for the import test.
"""

import json
import sys

import h5py
import numpy as np
from lerobot.datasets.compute_stats import aggregate_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset
import pandas as pd


def fail(msg):
    print(msg, file=sys.stderr)
    sys.exit(1)


def same(name, got, want):
    got, want = np.asarray(got), np.asarray(want)
    if got.shape != want.shape:
        fail(f"{name}: shape {got.shape}, expected {want.shape}")
    if not np.array_equal(got.astype(np.float32), want.astype(np.float32)):
        fail(f"{name}: values differ (max |diff| {np.max(np.abs(got - want))})")


def close(name, got, want, tol=1e-5):
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    if got.shape != want.shape or not np.allclose(got, want, rtol=tol, atol=tol):
        fail(f"{name}: {got} != {want}")


def main():
    root, h5path = sys.argv[1], sys.argv[2]
    ds = LeRobotDataset("dexbridge/export", root=root)
    meta = ds.meta
    fps = meta.fps
    cols = ds.hf_dataset.with_transform(None).with_format("numpy")
    frames = {k: np.asarray(cols[k]) for k in cols.column_names}
    if ds.num_frames != len(cols):
        fail(f"num_frames {ds.num_frames} but {len(cols)} rows")
    state_keys = [k["key"] for k in meta.info["dexbridge"]["state_keys"]]
    with h5py.File(h5path, "r") as f:
        for i in range(ds.num_episodes):
            ep = meta.episodes[i]
            demo = ep["dexbridge/demo"]
            g = f["data"][demo]
            n = int(g.attrs["num_samples"])
            a, b = ep["dataset_from_index"], ep["dataset_to_index"]
            if (b - a, ep["length"]) != (n, n):
                fail(f"episode {i} ({demo}): [{a}, {b}) length {ep['length']}, HDF5 has {n} steps")
            rows = slice(a, b)
            if not (frames["episode_index"][rows] == i).all():
                fail(f"episode {i}: rows {a}..{b} carry other episode indices")
            same(f"{demo} frame_index", frames["frame_index"][rows], np.arange(n))
            same(f"{demo} index", frames["index"][rows], np.arange(a, b))
            same(f"{demo} timestamp", frames["timestamp"][rows], np.arange(n) / fps)
            obs = np.concatenate([g["obs"][k][()] for k in state_keys], axis=1)
            nxt = np.concatenate([g["next_obs"][k][()] for k in state_keys], axis=1)
            same(f"{demo} observation.state", frames["observation.state"][rows], obs)
            same(f"{demo} next.observation.state", frames["next.observation.state"][rows], nxt)
            same(f"{demo} observation.environment_state",
                 frames["observation.environment_state"][rows], g["states"][()])
            same(f"{demo} action", frames["action"][rows], g["actions_raw"][()])
            same(f"{demo} next.reward", frames["next.reward"][rows], g["rewards"][()])
            same(f"{demo} next.done", frames["next.done"][rows], g["dones"][()] != 0)
            success = bool(g.attrs["success"])
            want = np.zeros(n, dtype=bool)
            want[-1] = success
            same(f"{demo} next.success", frames["next.success"][rows], want)
        # Through LeRobot's own item access (torch tensors), first and last frames.
        for idx in (0, ds.num_frames - 1):
            item = ds[idx]
            same(f"ds[{idx}] action", item["action"].numpy(), frames["action"][idx])
            same(f"ds[{idx}] observation.state", item["observation.state"].numpy(),
                 frames["observation.state"][idx])

    # meta.stats: numpy over all frames, and LeRobot's aggregate of the
    # per-episode stats in meta/episodes.
    stats = meta.stats
    for k in ("observation.state", "action", "next.reward", "observation.environment_state"):
        x = frames[k].astype(np.float64)
        if x.ndim == 1:
            x = x[:, None]
        close(f"stats {k} mean", stats[k]["mean"], x.mean(axis=0))
        close(f"stats {k} std", stats[k]["std"], x.std(axis=0))
        same(f"stats {k} min", stats[k]["min"], x.min(axis=0))
        same(f"stats {k} max", stats[k]["max"], x.max(axis=0))
        if int(stats[k]["count"][0]) != ds.num_frames:
            fail(f"stats {k} count {stats[k]['count']} != {ds.num_frames}")
    ep_table = pd.concat(pd.read_parquet(p) for p in sorted((ds.root / "meta/episodes").glob("*/*.parquet")))
    per_episode = []
    for _, row in ep_table.iterrows():
        s = {}
        for c in ep_table.columns:
            if c.startswith("stats/"):
                _, feat, stat = c.split("/")
                s.setdefault(feat, {})[stat] = np.asarray(row[c])
        per_episode.append(s)
    agg = aggregate_stats(per_episode)
    for feat, st in agg.items():
        for stat, v in st.items():
            close(f"aggregate {feat}/{stat}", stats[feat][stat], v)

    # Action chunks, as ACT or Diffusion Policy load them, padded past the end.
    chunk = [t / fps for t in range(4)]
    dsc = LeRobotDataset("dexbridge/export", root=root, delta_timestamps={"action": chunk})
    last = meta.episodes[0]["dataset_to_index"] - 1
    item = dsc[last]
    pad = item["action_is_pad"].numpy().tolist()
    if pad != [False, True, True, True]:
        fail(f"action_is_pad at the last frame of episode 0: {pad}")

    print(json.dumps({
        "frames": ds.num_frames,
        "episodes": ds.num_episodes,
        "fps": fps,
        "splits": meta.info["splits"],
        "task": ds[0]["task"],
        "features": sorted(meta.features),
    }))


def make(root):
    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["a", "b", "c", "d"]},
        "action": {"dtype": "float32", "shape": (3,), "names": ["j0", "j1", "j2"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("dexbridge/foreign", fps=30, features=features, root=root,
                               robot_type="so100", use_videos=False)
    for e, n in enumerate((5, 7, 6)):
        for t in range(n):
            ds.add_frame({
                "observation.state": np.array([e, t, e * t, 0.5], dtype=np.float32),
                "action": np.array([0.1 * t, -e, t + e], dtype=np.float32),
                "next.reward": np.array([t / 10], dtype=np.float32),
                "next.done": np.array([t == n - 1]),
                "task": "pick the cube",
            })
        ds.save_episode()
    ds.finalize()


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(sys.argv[2])
    else:
        main()
