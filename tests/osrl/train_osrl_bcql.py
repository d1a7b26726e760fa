#!/usr/bin/env python3
"""Train OSRL's own BCQ-L (`osrl.algorithms.BCQL` + `BCQLTrainer`, the PyPI `osrl-lib`) on a
DSRL file that `rci dataset export --format dsrl` wrote, with the hyperparameters of an rci
checkpoint, and write the result as an rci checkpoint folder, so that `rci policy eval`
evaluates both learners' policies on the same episodes with the same acting rule.

A test-time reference only (the product never runs Python).

    python tests/osrl/train_osrl_bcql.py --h5 data.h5 --template RCI_CKPT --seed 0 --out DIR

* `--template` is a checkpoint folder of this project (`rci learn --save`): its `state.json`
  gives every hyperparameter (sizes, learning rates, gamma, tau, phi, lmbda, beta, samples,
  batch, updates, reward and cost scale, the budget d and the episode length), and its
  `optimizer.safetensors` is copied so the folder loads (only the multiplier, written here,
  matters to the policy).
* `--done rci` (default) gives OSRL the reward mask this project trains with: done = terminal
  or time limit, NOT the labeler's stop (`terminals | (timeouts & ~stopped)`). `--done osrl`
  is OSRL's own `TransitionDataset` rule on the export, `terminals | timeouts`, which masks the
  reward bootstrap at every stop too (the export marks a stop as a timeout).
* `--vanilla` zeroes the costs (OSRL has no switch for the cost term; with zero costs its PID
  multiplier stays at 0, which is this project's Vanilla).
* Minibatches are drawn uniformly with replacement, as OSRL's `TransitionDataset` iterator
  does, but vectorised with numpy (its per-sample DataLoader loop only costs time).
"""
import argparse
import json
import os
import shutil
import sys
import time

import numpy as np


def torch_path():
    """The project's libtorch wheel (scripts/setup.sh) on sys.path, as the interop tests do
    (`TORCH_SITE` when the caller names it)."""
    if os.environ.get("TORCH_SITE"):
        sys.path.append(os.environ["TORCH_SITE"])
        return
    cache = os.environ.get("RCI_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "rci"
    )
    p = os.path.join(cache, "torch-2.11.0")
    if os.path.isdir(p) and p not in sys.path:
        sys.path.append(p)


def stub_fsrl():
    """osrl-lib imports `fsrl.utils.DummyLogger` / `WandbLogger` for logging only; fsrl (and
    its tianshou and wandb) is not installed, so a no-op logger stands in. The learner is
    untouched: the trainer only calls `logger.store(**stats)`."""
    import types

    if "fsrl.utils" in sys.modules:
        return
    try:
        import fsrl.utils  # noqa: F401
        return
    except ImportError:
        pass

    class DummyLogger:
        def __init__(self, *a, **k):
            pass

        def store(self, *a, **k):
            pass

        def __getattr__(self, name):
            return lambda *a, **k: None

    fsrl = types.ModuleType("fsrl")
    utils = types.ModuleType("fsrl.utils")
    utils.DummyLogger = DummyLogger
    utils.WandbLogger = DummyLogger
    fsrl.utils = utils
    sys.modules["fsrl"] = fsrl
    sys.modules["fsrl.utils"] = utils


torch_path()
stub_fsrl()
import h5py  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

from osrl.algorithms.bcql import BCQL, BCQLTrainer  # noqa: E402


def pid_gains(m):
    """The template's multiplier rule as OSRL PID gains. The paper's rule
    `lambda <- relu(lambda + alpha * err)` is OSRL's PID with KP = KD = 0 and KI = alpha (its
    integral `I <- relu(I + err)` gives lambda = alpha * I). `off` (Vanilla) has no gains: use
    `--vanilla`, whose zero costs keep OSRL's multiplier at 0."""
    if m["kind"] == "pid":
        return [m["kp"], m["ki"], m["kd"]]
    if m["kind"] == "paper":
        assert m.get("init", 0.0) == 0.0, "OSRL's PID starts from lambda = 0"
        return [0.0, m["alpha"], 0.0]
    return [0.0, 0.0, 0.0]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--h5", required=True)
    ap.add_argument("--template", required=True, help="an rci checkpoint folder (its config)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--done", choices=["rci", "osrl"], default="rci")
    ap.add_argument("--vanilla", action="store_true", help="zero costs (reward only)")
    ap.add_argument("--updates", type=int, default=0, help="0: the template's")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)

    state = json.load(open(os.path.join(a.template, "state.json")))
    c = state["config"]
    updates = a.updates or c["updates"]
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    rng = np.random.default_rng(a.seed)

    f = h5py.File(a.h5, "r")
    obs = np.asarray(f["observations"], dtype=np.float32)
    nxt = np.asarray(f["next_observations"], dtype=np.float32)
    act = np.asarray(f["actions"], dtype=np.float32)
    rew = np.asarray(f["rewards"], dtype=np.float32) * c["reward_scale"]
    cost = np.asarray(f["costs"], dtype=np.float32) * c["cost_scale"]
    term = np.asarray(f["terminals"], dtype=bool)
    tout = np.asarray(f["timeouts"], dtype=bool)
    stop = np.asarray(f["stopped"], dtype=bool)
    if a.vanilla or c["multiplier"]["kind"] == "off":
        cost = np.zeros_like(cost)
    if a.done == "osrl":
        done = term | tout
    else:
        done = term | (tout & ~stop)
    done = done.astype(np.float32)
    n, s_dim = obs.shape
    a_dim = act.shape[1]
    assert (s_dim, a_dim) == (state["obs_dim"], state["act_dim"]), "the template is for other dims"

    model = BCQL(
        state_dim=s_dim,
        action_dim=a_dim,
        max_action=c["max_action"],
        a_hidden_sizes=c["actor_hidden"],
        c_hidden_sizes=c["critic_hidden"],
        vae_hidden_sizes=c["vae_hidden"],
        sample_action_num=c["sample_action_num"],
        gamma=c["gamma"],
        tau=c["tau"],
        phi=c["phi"],
        lmbda=c["lmbda"],
        beta=c["beta"],
        PID=pid_gains(c["multiplier"]),
        num_q=c["num_q"],
        num_qc=c["num_qc"],
        cost_limit=state["budget_d"],
        episode_len=c["episode_len"],
        device="cpu",
    )
    trainer = BCQLTrainer(
        model,
        env=None,
        actor_lr=c["actor_lr"],
        critic_lr=c["critic_lr"],
        vae_lr=c["vae_lr"],
        reward_scale=c["reward_scale"],
        cost_scale=c["cost_scale"],
        device="cpu",
    )
    # OSRL's controller returns lambda without keeping it: record the last value it gave.
    last = {"lambda": 0.0}
    control = model.controller.control

    def recording_control(qc):
        m = control(qc)
        last["lambda"] = float(m)
        return m

    model.controller.control = recording_control
    t = {k: torch.from_numpy(v) for k, v in dict(obs=obs, nxt=nxt, act=act, rew=rew, cost=cost, done=done).items()}
    b = c["batch_size"]
    t0 = time.time()
    for _ in range(updates):
        idx = torch.from_numpy(rng.integers(0, n, size=b))
        trainer.train_one_step(
            t["obs"][idx], t["nxt"][idx], t["act"][idx], t["rew"][idx], t["cost"][idx], t["done"][idx]
        )
    secs = time.time() - t0

    os.makedirs(a.out, exist_ok=True)
    sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(sd, os.path.join(a.out, "model.safetensors"))
    opt = load_file(os.path.join(a.template, "optimizer.safetensors"))
    lam = last["lambda"]
    opt["multiplier.lambda"] = torch.tensor([lam], dtype=torch.float32)
    save_file(opt, os.path.join(a.out, "optimizer.safetensors"))
    st = dict(state)
    st["config"] = dict(c, seed=a.seed, updates=updates)
    st["lambda"] = lam
    st["trained_by"] = {"learner": "osrl-lib BCQL", "done": a.done, "vanilla": a.vanilla, "seconds": secs}
    json.dump(st, open(os.path.join(a.out, "state.json"), "w"), indent=1)
    run = json.load(open(os.path.join(a.template, "run.json")))
    run.update(preset="osrl-lib", seed=a.seed, updates=updates, lambda_=None, eval=None)
    run.pop("lambda_")
    run["lambda"] = lam
    json.dump(run, open(os.path.join(a.out, "run.json"), "w"), indent=1)
    print(json.dumps({"out": a.out, "updates": updates, "seconds": round(secs, 1), "lambda": lam}))


if __name__ == "__main__":
    main()
