#!/usr/bin/env python3
"""highway-env stepped in-process with random actions: the reference `rci bench --env-rpc-only`
sets beside the same env served over rci.v1.Environment by examples/python/env_server.py.

    python benchmarks/env_step.py CONFIG_JSON EPISODES SEED

CONFIG_JSON holds gym.make's keyword arguments (as a job's remote config does). Prints one
JSON line: steps, seconds, versions.
"""

import json
import sys
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import numpy as np


def main():
    kwargs, episodes, seed = json.loads(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    env = gym.make("highway-v0", **kwargs)
    rng = np.random.default_rng(seed)
    steps, start = 0, time.perf_counter()
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, size=2).astype(np.float32))
            steps += 1
            done = terminated or truncated
    secs = time.perf_counter() - start
    print(json.dumps({"steps": steps, "seconds": secs, "highway_env": highway_env.__version__ if hasattr(highway_env, "__version__") else "1.12.1"}))


if __name__ == "__main__":
    main()
