#!/usr/bin/env python3
"""Loads a `rci policy export` file into examples/python/rci_policy.py's nn.Module with plain
PyTorch and compares its actions with the ones Rust computed.

    policy_check.py POLICY.safetensors IO.json
IO.json: {"obs": [[...], ...], "actions": [[...], ...] (Rust, z = 0), "z": [...] (n * K latents),
"best": [[...], ...] (Rust's best of K by the critics on those latents)}. TORCH_SITE (optional)
is a site-packages directory holding torch (the project's libtorch wheel), appended to sys.path.
"""
import json
import os
import sys

if os.environ.get("TORCH_SITE"):
    sys.path.append(os.environ["TORCH_SITE"])
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "examples", "python"))

import torch  # noqa: E402
from rci_policy import BcqlPolicy  # noqa: E402


def main():
    path, io_path = sys.argv[1], sys.argv[2]
    io = json.load(open(io_path))
    policy = BcqlPolicy.load(path)
    obs = torch.tensor(io["obs"], dtype=torch.float32)
    want = torch.tensor(io["actions"], dtype=torch.float32)
    assert tuple(obs.shape) == (len(io["obs"]), policy.obs_dim), obs.shape
    got = policy(obs)
    assert got.shape == want.shape, (got.shape, want.shape)
    err = (got - want).abs().max().item()
    print(f"max |torch - rust| = {err:.3g} over {want.numel()} action components")
    assert err < 1e-5, err
    # the training's rule with Rust's latents: best of K by the critics
    k = policy.candidates
    z = torch.tensor(io["z"], dtype=torch.float32).reshape(len(obs) * k, policy.latent_dim)
    best = policy.act(obs, z)
    want_best = torch.tensor(io["best"], dtype=torch.float32)
    err_best = (best - want_best).abs().max().item()
    print(f"best of {k}: max |torch - rust| = {err_best:.3g}")
    assert err_best < 1e-5, err_best
    # drawn here: the latent is clipped, the actions stay in the box
    zs = policy.sample_latent(len(obs) * k, generator=torch.Generator().manual_seed(0))
    assert zs.abs().max().item() <= policy.latent_clip
    a = policy.act(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == want.shape and a.abs().max().item() <= policy.max_action + 1e-6
    n_params = sum(p.numel() for p in policy.parameters())
    print(f"OK: {policy.obs_dim}->{policy.act_dim}, {n_params} parameters, run {policy.meta.get('run_id')}")


if __name__ == "__main__":
    main()
