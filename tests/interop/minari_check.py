"""Open an `rci dataset export --format minari` directory with Minari and check every
episode.

usage: minari_check.py DATASET_DIR EXPECT.json

DATASET_DIR is <root>/<namespace>/<name>-v<N>; EXPECT.json as for dsrl_check.py plus
"dataset_id" and per episode its stop index (null when safe).
"""
import json
import os
import pathlib
import sys

import numpy as np

root_dir, expect_path = pathlib.Path(sys.argv[1]), sys.argv[2]
want = json.load(open(expect_path))
od, ad = want["obs_dim"], want["act_dim"]
dataset_id = want["dataset_id"]

# MINARI_DATASETS_PATH is read when minari is imported
root = root_dir
for _ in dataset_id.split("/"):
    root = root.parent
os.environ["MINARI_DATASETS_PATH"] = str(root)
import minari  # noqa: E402

for ds in [minari.MinariDataset(root_dir / "data"), minari.load_dataset(dataset_id)]:
    assert ds.total_episodes == len(want["episodes"]), ds.total_episodes
    assert ds.total_steps == want["transitions"], ds.total_steps
    assert ds.observation_space.shape == (od,) and ds.action_space.shape == (ad,)
    count = 0
    for ep, (length, r, c, term, stop) in zip(ds.iterate_episodes(), want["episodes"]):
        i = ep.id
        assert ep.observations.shape == (length + 1, od), f"episode {i}: {ep.observations.shape}"
        assert ep.actions.shape == (length, ad), f"episode {i}: {ep.actions.shape}"
        assert len(ep.rewards) == length and abs(ep.rewards.sum() - r) < 1e-3, f"episode {i}"
        assert bool(ep.terminations[-1]) == term and bool(ep.truncations[-1]) != term
        assert not ep.terminations[:-1].any() and not ep.truncations[:-1].any()
        cost = np.asarray(ep.infos["cost"]).reshape(-1)
        stopped = np.asarray(ep.infos["stopped"]).reshape(-1)
        assert cost.shape == (length + 1,), f"episode {i}: infos cost {cost.shape}"
        assert cost[0] == 0 and abs(cost[1:].sum() - c) < 1e-3, f"episode {i}: cost"
        got_stop = int(np.flatnonzero(stopped)[0]) - 1 if stopped.any() else None
        assert got_stop == stop, f"episode {i}: stop {got_stop}, want {stop}"
        count += 1
    assert count == len(want["episodes"])
    sampled = ds.sample_episodes(3)
    assert len(sampled) == 3
print(f"minari {minari.__version__}: {count} episodes, {want['transitions']} steps, OK")
print("OK")
