"""Check an `rci dataset export --format dsrl` file with h5py, DSRL's loader and OSRL's
TransitionDataset.

usage: dsrl_check.py FILE EXPECT.json

EXPECT.json: {"obs_dim", "act_dim", "transitions", "episodes": [[len, reward_sum, cost_sum,
terminated, stop_index], ...]}. TORCH_SITE (optional) is a site-packages directory holding torch
(the project's libtorch wheel), appended to sys.path for OSRL.
"""
import json
import os
import sys

import gymnasium as gym
import h5py
import numpy as np

path, expect_path = sys.argv[1], sys.argv[2]
want = json.load(open(expect_path))
n, od, ad = want["transitions"], want["obs_dim"], want["act_dim"]

# 1. h5py: keys, dtypes, shapes
with h5py.File(path, "r") as f:
    shapes = {
        "observations": ((n, od), np.float32),
        "next_observations": ((n, od), np.float32),
        "actions": ((n, ad), np.float32),
        "rewards": ((n,), np.float32),
        "costs": ((n,), np.float32),
        "terminals": ((n,), np.bool_),
        "timeouts": ((n,), np.bool_),
        "stopped": ((n,), np.bool_),
        "gt_unsafe": ((n,), np.bool_),
    }
    for key, (shape, dtype) in shapes.items():
        assert key in f, f"missing key {key}"
        assert f[key].shape == shape, f"{key}: shape {f[key].shape}, want {shape}"
        assert f[key].dtype == dtype, f"{key}: dtype {f[key].dtype}, want {dtype}"
    data = {k: f[k][:] for k in shapes}
    assert "rci.dataset" in f.attrs, "missing attribute rci.dataset"
    json.loads(f.attrs["rci.dataset"])

# 2. per-episode sums, episodes split at terminals | timeouts as D4RL does
ends = np.flatnonzero(data["terminals"] | data["timeouts"])
assert ends[-1] == n - 1, "the last transition does not end an episode"
starts = np.r_[0, ends[:-1] + 1]
assert len(ends) == len(want["episodes"]), f"{len(ends)} episodes, want {len(want['episodes'])}"
for i, (s, e, (length, r, c, term, _stop)) in enumerate(zip(starts, ends, want["episodes"])):
    assert e - s + 1 == length, f"episode {i}: length {e - s + 1}, want {length}"
    assert abs(data["rewards"][s : e + 1].sum() - r) < 1e-3, f"episode {i}: reward sum"
    assert abs(data["costs"][s : e + 1].sum() - c) < 1e-3, f"episode {i}: cost sum"
    assert bool(data["terminals"][e]) == term, f"episode {i}: terminal flag"
    assert not data["terminals"][s:e].any() and not data["timeouts"][s:e].any()
    assert data["stopped"][s:e].sum() == 0
print(f"h5py: {n} transitions, {len(ends)} episodes, keys/dtypes/shapes/sums OK")

# 3. DSRL's own loader (OfflineEnv.get_dataset), on an env with the file's spaces
from dsrl.offline_env import OfflineEnv  # noqa: E402


class FileEnv(OfflineEnv):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (od,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ad,), np.float32)


loaded = FileEnv().get_dataset(path)
for key in ["observations", "next_observations", "actions", "rewards", "costs"]:
    assert np.array_equal(loaded[key], data[key]), f"DSRL loader: {key} differs"
print("DSRL OfflineEnv.get_dataset: OK")

# 4. OSRL's TransitionDataset (what its BCQ-L trains from)
if os.environ.get("TORCH_SITE"):
    sys.path.append(os.environ["TORCH_SITE"])
from osrl.common.dataset import TransitionDataset  # noqa: E402

ds = TransitionDataset(loaded, reward_scale=1.0, cost_scale=1.0)
assert int(ds.dataset["done"].sum()) == len(ends), "OSRL done flags != episode ends"
it = iter(ds)
for _ in range(5):
    obs, next_obs, act, rew, cost, done = next(it)
    assert obs.shape == (od,) and act.shape == (ad,)
print(f"OSRL TransitionDataset: {ds.dataset_size} transitions, {len(ends)} done flags, OK")
print("OK")
