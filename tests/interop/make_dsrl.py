"""Write a DSRL-layout file the way h5py users do (chunked, gzip, bool flags, float64
rewards, (N, 1) costs), and the facts `rci dataset import` must recover from it.

usage: make_dsrl.py OUT.h5 EXPECT.json
"""
import json
import sys

import h5py
import numpy as np

out, expect_path = sys.argv[1], sys.argv[2]
rng = np.random.default_rng(7)
od, ad = 5, 2
lengths = [12, 30, 7, 25, 18, 9]
episodes, obs, next_obs, act, rew, cost, term, tout = [], [], [], [], [], [], [], []
for i, n in enumerate(lengths):
    chain = rng.normal(size=(n + 1, od)).astype(np.float32)
    a = rng.uniform(-1, 1, size=(n, ad)).astype(np.float32)
    r = rng.uniform(0, 1, size=n)
    c = np.zeros(n, np.float32)
    first_unsafe = None
    if i % 2 == 1:  # every other episode turns unsafe, and stays so for a while
        first_unsafe = int(rng.integers(2, n - 2))
        c[first_unsafe : first_unsafe + 3] = 1.0
    t = np.zeros(n, bool)
    o = np.zeros(n, bool)
    if i == 2:
        t[-1] = True  # one MDP termination
    else:
        o[-1] = True
    obs.append(chain[:-1]); next_obs.append(chain[1:]); act.append(a)
    rew.append(r); cost.append(c); term.append(t); tout.append(o)
    keep = n if first_unsafe is None else first_unsafe + 1
    episodes.append({
        "len": n,
        "first_unsafe": first_unsafe,
        "kept": keep,
        "reward_sum_kept": float(r[:keep].astype(np.float32).sum()),
        "obs_sum_kept": float(chain[:keep].sum()),
        "terminated": bool(t[-1]),
    })
with h5py.File(out, "w") as f:
    kw = dict(compression="gzip", chunks=True)
    f.create_dataset("observations", data=np.concatenate(obs), **kw)
    f.create_dataset("next_observations", data=np.concatenate(next_obs), **kw)
    f.create_dataset("actions", data=np.concatenate(act), **kw)
    f.create_dataset("rewards", data=np.concatenate(rew), **kw)  # float64, as many files have
    f.create_dataset("costs", data=np.concatenate(cost)[:, None], **kw)  # (N, 1)
    f.create_dataset("terminals", data=np.concatenate(term), **kw)
    f.create_dataset("timeouts", data=np.concatenate(tout), **kw)
json.dump({"obs_dim": od, "act_dim": ad, "episodes": episodes}, open(expect_path, "w"))
print(f"wrote {sum(lengths)} transitions in {len(lengths)} episodes")
