#!/usr/bin/env python3
"""Serves any Gymnasium env over rci.v1.Environment, so rci's actors roll it out in place of a
native simulator: same jobs, same stop labels, same redistribution.

    pip install -r examples/python/requirements.txt highway-env==1.12.1
    python examples/python/env_server.py --listen 127.0.0.1:50060 --import highway_env --unsafe highway
    rci job submit --remote-env 127.0.0.1:50060 --remote-name highway-v0 \\
        --remote-config '{"config": {"action": {"type": "ContinuousAction"}}}' --episodes 40 --method rci

The contract is proto/rci/v1/environment.proto: one stream is one session; `create` makes
`slots` envs (`gym.make(name, **config)`: the JSON object's fields are gym.make's keyword
arguments, so highway-env takes `{"config": {...}}`), `reset` and `step` each answer one
timestep for exactly the slots named. Actions arrive in [-1, 1]^A and are mapped onto the
env's Box bounds; observations of any space are flattened (`gymnasium.spaces.flatten`).

The unsafe signal (--unsafe), which the stop labeler reads:
  none     none reported: every episode is unlabeled here, and labels come later
  cost     info["cost"] > 0 (Safety-Gymnasium's convention, as in DSRL's datasets)
  crashed  info["crashed"] (highway-env)
  highway  rci's criterion on highway-env's Kinematics observation (paper A.2.1): an observed
           vehicle within normalized distance 0.2 (x / 200 m, y / 16 m), or a crash; the
           margin is that distance minus 0.2 (-1 when crashed), as in rci's own simulator
           (the same flags and, below 0.8, the same margins: tested in rci-envs'
           highway_parity test; beyond, the observation's clip at +-1 bounds it)

The time limit is --max-steps, else the env's registered `max_episode_steps`, else
highway-env's `duration * policy_frequency`.
"""

import argparse
import importlib
import json
import os
import sys
import threading
from concurrent import futures

HERE = os.path.dirname(os.path.abspath(__file__))
MAX_SLOTS = 1024


class Contract(Exception):
    """A request out of contract (INVALID_ARGUMENT, naming the field)."""


def unsafe_rule(name, env=None):
    """(reports_unsafe, reports_margin, radius, fn(obs, info) -> (unsafe, margin)) for the
    envs of one session (`env` is one of them; None only checks the name)."""
    import numpy as np

    if name == "none":
        return False, False, 0.0, None
    if name == "cost":
        return True, False, 0.0, lambda obs, info: (float(info.get("cost", 0.0)) > 0.0, None)
    if name == "crashed":
        return True, False, 0.0, lambda obs, info: (bool(info.get("crashed", False)), None)
    if name == "highway":
        radius = 0.2
        if env is None:
            return True, True, radius, None
        obs_cfg = getattr(env.unwrapped, "config", {}).get("observation", {})
        features = obs_cfg.get("features", ["presence", "x", "y", "vx", "vy"])
        if obs_cfg.get("type") != "Kinematics" or not {"presence", "x", "y"} <= set(features):
            raise Contract("create.config_json: --unsafe highway reads a Kinematics observation with presence, x and y")
        if obs_cfg.get("absolute", False) or not obs_cfg.get("normalize", True):
            raise Contract("create.config_json: --unsafe highway reads normalized relative coordinates (normalize true, absolute false)")
        p, x, y = (features.index(f) for f in ("presence", "x", "y"))
        width = len(features)

        def highway(obs, info):
            if bool(info.get("crashed", False)):
                return True, -1.0
            rows = np.asarray(obs, dtype=np.float64).reshape(-1, width)[1:]
            seen = rows[rows[:, p] > 0.5]
            if len(seen) == 0:
                return False, float("inf")
            d = float(np.sqrt(seen[:, x] ** 2 + seen[:, y] ** 2).min())
            return d < radius, d - radius

        return True, True, radius, highway
    sys.exit(f"--unsafe {name}: expected none, cost, crashed or highway")


class Session:
    """The envs of one stream."""

    def __init__(self, args, create):
        import gymnasium as gym
        import numpy as np

        self.np = np
        self.gym = gym
        if not create.name:
            raise Contract("create.name: is required")
        if not 1 <= create.slots <= MAX_SLOTS:
            raise Contract(f"create.slots: {create.slots} is outside 1..={MAX_SLOTS}")
        kwargs = {}
        if create.config_json.strip():
            try:
                kwargs = json.loads(create.config_json)
            except json.JSONDecodeError as e:
                raise Contract(f"create.config_json: not valid JSON: {e}")
            if not isinstance(kwargs, dict):
                raise Contract("create.config_json: must be a JSON object (gym.make's keyword arguments)")
        try:
            self.envs = [gym.make(create.name, **kwargs) for _ in range(create.slots)]
        except Exception as e:  # an unknown id or bad kwargs: the caller's input
            raise Contract(f"create.name: gym.make({create.name!r}) failed: {type(e).__name__}: {e}")
        env = self.envs[0]
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise Contract(f"create.name: {create.name}'s action space {space} is not a bounded Box")
        self.low = space.low.astype(np.float64).reshape(-1)
        self.high = space.high.astype(np.float64).reshape(-1)
        self.act_shape = space.shape
        self.obs_space = env.observation_space
        self.obs_dim = int(gym.spaces.flatdim(self.obs_space))
        self.act_dim = int(self.low.size)
        self.max_steps = args.max_steps or (env.spec.max_episode_steps if env.spec else None)
        cfg = getattr(env.unwrapped, "config", None)
        if not self.max_steps and isinstance(cfg, dict) and "duration" in cfg:
            self.max_steps = int(cfg["duration"] * cfg.get("policy_frequency", 1))
        if not self.max_steps:
            raise Contract(f"create.name: {create.name} has no time limit; start the server with --max-steps")
        self.reports_unsafe, self.reports_margin, self.radius, self.rule = unsafe_rule(args.unsafe, env)
        self.running = [False] * len(self.envs)
        self.name = create.name

    def spec(self, pb):
        import gymnasium

        return pb.EnvSpec(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            max_steps=int(self.max_steps),
            reports_unsafe=self.reports_unsafe,
            reports_margin=self.reports_margin,
            unsafe_radius=self.radius,
            description=f"{self.name} (gymnasium {gymnasium.__version__}, env_server.py, unsafe: {UNSAFE})",
        )

    def flat(self, obs):
        return self.gym.spaces.flatten(self.obs_space, obs).astype(self.np.float32)

    def check_slots(self, field, slots):
        seen = set()
        for k, i in enumerate(slots):
            if i >= len(self.envs):
                raise Contract(f"{field}.slots[{k}]: slot {i} is outside 0..{len(self.envs)}")
            if i in seen:
                raise Contract(f"{field}.slots[{k}]: slot {i} is named twice")
            seen.add(i)

    def reset(self, pb, r):
        self.check_slots("reset", r.slots)
        if len(r.seeds) != len(r.slots):
            raise Contract(f"reset.seeds: {len(r.seeds)} seeds for {len(r.slots)} slots")
        obs = []
        for i, seed in zip(r.slots, r.seeds):
            o, _ = self.envs[i].reset(seed=int(seed))
            self.running[i] = True
            obs.append(self.flat(o))
        return pb.TimeStep(slots=list(r.slots), observations=self.np.concatenate(obs).tolist())

    def step(self, pb, s):
        np = self.np
        self.check_slots("step", s.slots)
        if len(s.actions) != len(s.slots) * self.act_dim:
            raise Contract(f"step.actions: {len(s.actions)} values for {len(s.slots)} slots of {self.act_dim}")
        actions = np.asarray(s.actions, dtype=np.float64).reshape(len(s.slots), self.act_dim)
        if not np.isfinite(actions).all():
            raise Contract("step.actions: a value is not finite")
        t = pb.TimeStep(slots=list(s.slots))
        obs = []
        for k, i in enumerate(s.slots):
            if not self.running[i]:
                raise Contract(f"step.slots[{k}]: slot {i} has no running episode (reset it first)")
            a = self.low + (np.clip(actions[k], -1.0, 1.0) + 1.0) * 0.5 * (self.high - self.low)
            o, reward, terminated, truncated, info = self.envs[i].step(a.reshape(self.act_shape).astype(np.float32))
            if terminated or truncated:
                self.running[i] = False
            flat = self.flat(o)
            obs.append(flat)
            t.rewards.append(float(reward))
            t.terminated.append(bool(terminated))
            t.truncated.append(bool(truncated))
            if self.rule is not None:
                unsafe, margin = self.rule(flat, info)
                t.unsafe_event.append(bool(unsafe))
                if self.reports_margin:
                    t.margin.append(float(margin))
        t.observations.extend(np.concatenate(obs).tolist())
        return t

    def close(self):
        for e in self.envs:
            e.close()


UNSAFE = "none"


def main():
    global UNSAFE
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", default="127.0.0.1:50060")
    ap.add_argument("--import", dest="imports", action="append", default=[], help="module that registers the envs (e.g. highway_env); repeatable")
    ap.add_argument("--unsafe", default="none", help="none | cost | crashed | highway (see above)")
    ap.add_argument("--max-steps", type=int, default=0, help="episode length limit (0: the env's own)")
    ap.add_argument("--workers", type=int, default=8, help="sessions served at once")
    a = ap.parse_args()
    UNSAFE = a.unsafe
    unsafe_rule(a.unsafe)  # fail at start on a bad choice

    import grpc

    sys.path.insert(0, HERE)
    import rci_stubs

    for m in a.imports:
        importlib.import_module(m)
    pb, pb_grpc = rci_stubs.load("environment_pb2", "environment_pb2_grpc")

    class Environment(pb_grpc.EnvironmentServicer):
        def Session(self, requests, context):
            session = None
            try:
                for req in requests:
                    kind = req.WhichOneof("request")
                    try:
                        if kind == "create":
                            if session is not None:
                                raise Contract("create: this session already has its envs (one create per session)")
                            session = Session(a, req.create)
                            yield pb.EnvResponse(created=session.spec(pb))
                        elif session is None:
                            raise Contract("request: the first request must be `create`")
                        elif kind == "reset":
                            yield pb.EnvResponse(timestep=session.reset(pb, req.reset))
                        elif kind == "step":
                            yield pb.EnvResponse(timestep=session.step(pb, req.step))
                        else:
                            raise Contract("request: none of create, reset, step is set")
                    except Contract as e:
                        context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
            finally:
                if session is not None:
                    session.close()

    opts = [("grpc.max_receive_message_length", 8 << 20), ("grpc.max_send_message_length", 8 << 20)]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=a.workers), options=opts)
    pb_grpc.add_EnvironmentServicer_to_server(Environment(), server)
    port = server.add_insecure_port(a.listen)
    if port == 0:
        sys.exit(f"cannot listen on {a.listen}")
    server.start()
    host = a.listen.rsplit(":", 1)[0]
    # One line the caller can wait for (tests read the port from it).
    print(f"env_server listening on {host}:{port} (unsafe: {a.unsafe})", flush=True)
    stop = threading.Event()
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    server.stop(grace=1)


if __name__ == "__main__":
    main()
