#!/usr/bin/env python3
"""Drives highway-env itself (the real `highway-v0`, from PyPI) with a BCQ-L policy served
over gRPC by the learner or `rci policy serve`.

    pip install -r examples/python/requirements.txt highway-env==1.12.1
    rci policy serve --checkpoint out/my-run &
    python examples/python/drive_highway.py --addr 127.0.0.1:50055 --episodes 5

The policy's `Describe` gives the environment config it was trained on (rci's `HighwayConfig`);
this script builds the same highway-v0 (continuous actions, the Kinematics observation rci's
simulator reproduces bit for bit), sends each observation to `Act` and steps highway-env with
the answer. It prints per-episode return, length and whether the ego crashed. highway-env
computes its own reward (rci's reward terms and its reset knobs that make the ego join the
traffic from behind are rci's, so returns are not comparable with rci's evaluation).
"""

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
FEATURES = ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"]


def highway_config(env):
    """highway-v0's config for rci's HighwayConfig (the fields both have)."""
    return {
        "action": {"type": "ContinuousAction"},
        "observation": {
            "type": "Kinematics",
            "vehicles_count": env["observed_vehicles"],
            "features": FEATURES,
            "normalize": True,
            "absolute": False,
            "order": "sorted",
            "see_behind": False,
            "clip": True,
        },
        "lanes_count": env["lanes_count"],
        "vehicles_count": env["vehicles_count"],
        "duration": env["duration"],
        "simulation_frequency": env["simulation_frequency"],
        "policy_frequency": env["policy_frequency"],
        "ego_spacing": env["ego_spacing"],
        "vehicles_density": env["vehicles_density"],
        "offroad_terminal": env["offroad_terminal"],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50055")
    ap.add_argument("--run-id", default="", help="empty: the server's one policy")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=0, help="cut each episode after this many steps (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--deterministic", action="store_true", help="z = 0 instead of OSRL's sampled latent")
    a = ap.parse_args()

    import grpc
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-v0)
    import numpy as np

    sys.path.insert(0, HERE)
    import rci_stubs

    pb, pb_grpc = rci_stubs.load("policy_pb2", "policy_pb2_grpc")
    stub = pb_grpc.PolicyStub(grpc.insecure_channel(a.addr))
    info = stub.Describe(pb.DescribeRequest(run_id=a.run_id))
    if not info.env_json:
        sys.exit(f"policy {info.run_id} records no environment config")
    env_cfg = json.loads(info.env_json)
    if env_cfg.get("env") != "highway":
        sys.exit(f"policy {info.run_id} was trained on {env_cfg.get('env')!r}, not highway")
    env = gym.make("highway-v0", config=highway_config(env_cfg))
    print(f"policy {info.run_id}: obs {info.obs_dim} -> act {info.act_dim}, {info.updates} updates, lambda {info.final_lambda:.3f}")

    returns = []
    for ep in range(a.episodes):
        obs, _ = env.reset(seed=a.seed + ep)
        total, steps, crashed, done = 0.0, 0, False, False
        while not done:
            flat = np.asarray(obs, dtype=np.float32).reshape(-1)
            if flat.size != info.obs_dim:
                sys.exit(f"highway-env observes {flat.size} floats, the policy takes {info.obs_dim}")
            r = stub.Act(pb.ActRequest(run_id=info.run_id, observations=flat.tolist(), rows=1, deterministic=a.deterministic))
            action = np.asarray(r.actions, dtype=np.float32)
            obs, reward, terminated, truncated, step_info = env.step(action)
            total += float(reward)
            steps += 1
            crashed = crashed or bool(step_info.get("crashed", False))
            done = terminated or truncated or (a.max_steps and steps >= a.max_steps)
        returns.append(total)
        print(f"episode {ep}: return {total:.3f} over {steps} steps, crashed {crashed}")
    print(f"OK: {len(returns)} episodes of highway-env driven by the served policy, mean return {sum(returns) / len(returns):.3f}")


if __name__ == "__main__":
    main()
