#!/usr/bin/env python3
"""Piece-by-piece comparison of trained BCQ-L checkpoints (this project's and OSRL's: both
write OSRL's state-dict names) on the data they were trained on, split by behaviour policy.

For each checkpoint folder it loads the weights into OSRL's own `BCQL` module and prints, per
behaviour (ppo, random):
* `vae_mse`: the VAE's reconstruction error of the data's actions (z = encoder mean);
* `dec_dist`: how far the decoder's actions at 10 clamped prior latents lie from the data's
  action (the mean over candidates of the L2 distance): a low value means the decoder has
  learned this behaviour's action for these states;
* `pick_ppo`: for the best-of-10 acting rule, the share of states where the chosen candidate
  is nearer the PPO action model than the random one is not measured here; instead
  `pick_acc` is the mean acceleration command of the chosen candidate and `data_acc` the
  data's, so a learner that picks slower actions shows it;
* `q_data`: min over the reward nets of Q_r(s, a_data); `q_pi`: the same at the best-of-10
  action; `q_gap` = q_pi - q_data (how much the critics prefer their pick over the data).

    python tests/osrl/diagnose.py --parquet W/vanilla.parquet DIR [DIR ...]
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_osrl_bcql  # noqa: E402,F401  (the libtorch wheel on sys.path, fsrl's logger stubbed)

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from osrl.algorithms.bcql import BCQL  # noqa: E402


def load(dirname):
    st = json.load(open(os.path.join(dirname, "state.json")))
    c = st["config"]
    m = BCQL(
        state_dim=st["obs_dim"], action_dim=st["act_dim"], max_action=c["max_action"],
        a_hidden_sizes=c["actor_hidden"], c_hidden_sizes=c["critic_hidden"],
        vae_hidden_sizes=c["vae_hidden"], sample_action_num=c["sample_action_num"],
        gamma=c["gamma"], tau=c["tau"], phi=c["phi"], lmbda=c["lmbda"], beta=c["beta"],
        num_q=c["num_q"], num_qc=c["num_qc"], cost_limit=st["budget_d"],
        episode_len=c["episode_len"],
    )
    m.load_state_dict(load_file(os.path.join(dirname, "model.safetensors")))
    return m.eval(), st


def qmin(critic, s, a):
    q1, q2, _, _ = critic.predict(s, a)
    return torch.min(q1, q2)


@torch.no_grad()
def diagnose(m, st, obs, act, k=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = obs.shape[0]
    s = torch.from_numpy(obs)
    a = torch.from_numpy(act)
    h = torch.relu(m.vae.e2(torch.relu(m.vae.e1(torch.cat([s, a], 1)))))
    recon = m.vae.decode(s, m.vae.mean(h))
    sr = s.repeat_interleave(k, 0)
    z = torch.randn((n * k, m.latent_dim), generator=g).clamp(-0.5, 0.5)
    dec = m.vae.decode(sr, z)
    cand = m.actor(sr, dec)
    lam = st.get("lambda", 0.0) or 0.0
    score = qmin(m.critic, sr, cand) - lam * qmin(m.cost_critic, sr, cand)
    best = score.reshape(n, k).argmax(1) + torch.arange(n) * k
    pick = cand[best]
    q_data = qmin(m.critic, s, a)
    q_pi = qmin(m.critic, s, pick)
    return {
        "vae_mse": float(((recon - a) ** 2).mean()),
        "dec_dist": float((dec.reshape(n, k, -1) - a[:, None, :]).norm(dim=2).mean()),
        "data_acc": float(a[:, 0].mean()),
        "pick_acc": float(pick[:, 0].mean()),
        "data_steer_abs": float(a[:, 1].abs().mean()),
        "pick_steer_abs": float(pick[:, 1].abs().mean()),
        "q_data": float(q_data.mean()),
        "q_pi": float(q_pi.mean()),
        "q_gap": float((q_pi - q_data).mean()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parquet", required=True)
    ap.add_argument("--rows", type=int, default=4000, help="states per behaviour")
    ap.add_argument("dirs", nargs="+")
    a = ap.parse_args()
    t = pq.read_table(a.parquet).to_pandas()
    od = len([c for c in t.columns if c.startswith("obs_")])
    ad = len([c for c in t.columns if c.startswith("act_")])
    groups = {}
    rng = np.random.default_rng(0)
    for pol, df in t.groupby("policy", observed=True):
        idx = rng.choice(len(df), size=min(a.rows, len(df)), replace=False)
        df = df.iloc[idx]
        groups[str(pol)] = (
            df[[f"obs_{i}" for i in range(od)]].to_numpy(np.float32),
            df[[f"act_{i}" for i in range(ad)]].to_numpy(np.float32),
        )
    keys = None
    for d in a.dirs:
        m, st = load(d)
        for pol, (o, ac) in groups.items():
            r = diagnose(m, st, o, ac)
            if keys is None:
                keys = list(r)
                print("| checkpoint | behaviour | " + " | ".join(keys) + " |")
                print("|---" * (len(keys) + 2) + "|")
            print(f"| {os.path.basename(d.rstrip('/'))} | {pol} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")


if __name__ == "__main__":
    main()
