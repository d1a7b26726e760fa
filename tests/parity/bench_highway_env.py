"""Steps/s of the real highway-env 1.12.1 highway-v0 (continuous actions, the same config as
the native port), printed as one number. Used by `rci bench` as the side-by-side reference."""
import sys
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 40
env = gym.make(
    "highway-v0",
    config={
        "action": {"type": "ContinuousAction"},
        "observation": {"type": "Kinematics", "vehicles_count": 5},
        "vehicles_count": 50,
    },
)
rng = np.random.default_rng(0)
env.reset(seed=0)
env.step(rng.uniform(-1, 1, 2))  # warm-up
start = time.perf_counter()
for _ in range(steps):
    _, _, terminated, truncated, _ = env.step(np.array([0.2, 0.0]))
    if terminated or truncated:
        env.reset()
print(steps / (time.perf_counter() - start))
