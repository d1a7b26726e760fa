"""PyTorch reference for `rci bench --policy-only`: an exported BCQ-L policy
(`rci policy export`) loaded into examples/python/rci_policy.py's nn.Module, deterministic act
(z = 0) at batch 1 and 256, each rate measured over SECONDS after a warm-up call, the same
protocol as the Rust rows. Prints one JSON line.

    PYTHONPATH=/root/.cache/rci/torch-2.11.0 python3 benchmarks/policy_act.py policy.safetensors 2.0
"""

import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples", "python"))

import torch  # noqa: E402
from rci_policy import BcqlPolicy  # noqa: E402


def rate(policy, n, seconds):
    obs = (torch.arange(n * policy.obs_dim, dtype=torch.float32) * 7919 % 1000 / 500.0 - 1.0).reshape(n, policy.obs_dim)
    policy(obs)
    start, calls = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        policy(obs)
        calls += 1
    return calls * n / (time.perf_counter() - start)


def main():
    path, seconds = sys.argv[1], float(sys.argv[2])
    policy = BcqlPolicy.load(path)
    out = {"torch": torch.__version__, "threads": torch.get_num_threads()}
    for n in (1, 256):
        out[f"batch{n}"] = rate(policy, n, seconds)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
