#!/usr/bin/env python3
"""Parity harness: the real highway-env 1.12.1 `highway-v0` (continuous actions) stepped from a
scene JSON, dumped in the same format as the Rust `rci_envs::highway::replay`.

Subcommands
  gen --dir D [--traffic-seeds 0 1 ...] [--alone-seeds ...] [--warmup 0 5] [--steps 40]
      Scenes from highway-env's own random resets (`env.reset(seed=s)`, optionally after
      `warmup` policy steps with action [0, 0] so lane changes, headings and MOBIL timers are
      mid-flight), with traffic and with the ego alone (traffic removed), each paired with a
      random and a constant action sequence: D/<name>.scene.json + D/<name>.actions.json.
  run --scene S --actions A --out O
      Load S into highway-v0, step with the actions A (a JSON list of [acc, steer] in [-1, 1],
      passed as float32 arrays, the dtype of the Box action space), write the per-step dump O.
  run-dir --dir D [--jobs 2] [--missing]
      `run` for every D/<name>.scene.json -> D/<name>.py.json (--missing: only those without).

Scene format: see `rci_envs::highway::Scene` (services/rci-envs/src/highway/scene.rs).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

FEATURES = ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"]
ROAD = ("0", "1")


def make_env(lanes_count: int = 4, vehicles_count: int = 50, observed: int = 5):
    config = {
        "action": {"type": "ContinuousAction"},
        "observation": {
            "type": "Kinematics",
            "vehicles_count": observed,
            "features": FEATURES,
            "normalize": True,
            "absolute": False,
            "order": "sorted",
            "see_behind": False,
            "clip": True,
        },
        "lanes_count": lanes_count,
        "vehicles_count": vehicles_count,
        "duration": 40,
        "simulation_frequency": 15,
        "policy_frequency": 1,
        "ego_spacing": 2,
        "vehicles_density": 1,
        "offroad_terminal": False,
    }
    return gym.make("highway-v0", config=config).unwrapped


def vehicle_to_scene(env, v) -> dict:
    ego = v is env.vehicle
    if ego:
        assert type(v) is Vehicle, type(v)
    else:
        assert type(v) is IDMVehicle, type(v)
    d = {
        "kind": "ego" if ego else "idm",
        "position": [float(v.position[0]), float(v.position[1])],
        "heading": float(v.heading),
        "speed": float(v.speed),
        "lane_index": int(v.lane_index[2]),
        "crashed": bool(v.crashed),
        "impact": None if v.impact is None else [float(v.impact[0]), float(v.impact[1])],
        "action": [float(v.action["acceleration"]), float(v.action["steering"])],
    }
    if not ego:
        d.update(
            {
                "target_lane_index": int(v.target_lane_index[2]),
                "target_speed": float(v.target_speed),
                "delta": float(v.DELTA),
                "timer": float(v.timer),
                "enable_lane_change": bool(v.enable_lane_change),
            }
        )
        assert v.route is None
    return d


def env_to_scene(env) -> dict:
    lane = env.road.network.get_lane((*ROAD, 0))
    return {
        "version": 1,
        "road": {
            "lanes_count": len(env.road.network.graph[ROAD[0]][ROAD[1]]),
            "lane_width": float(lane.width),
            "length": float(lane.length),
            "speed_limit": float(lane.speed_limit),
        },
        "time": float(env.time),
        "frames": int(env.steps),
        "vehicles": [vehicle_to_scene(env, v) for v in env.road.vehicles],
    }


def load_scene(env, scene: dict) -> None:
    """Replace road.vehicles of a reset env by the scene's vehicles, in scene order."""
    road = env.road
    r = scene["road"]
    assert r["lanes_count"] == len(road.network.graph[ROAD[0]][ROAD[1]])
    assert r["lane_width"] == 4.0 and r["length"] == 10000.0 and r["speed_limit"] == 30.0
    vehicles, ego = [], None
    for sv in scene["vehicles"]:
        pos = np.array(sv["position"], dtype=np.float64)
        heading, speed = float(sv["heading"]), float(sv["speed"])
        if sv["kind"] == "ego":
            v = Vehicle(road, pos, heading, speed)
            ego = v
        else:
            tl = sv.get("target_lane_index")
            tl = sv["lane_index"] if tl is None else tl
            ts = sv.get("target_speed")
            ts = speed if ts is None else ts
            v = IDMVehicle(
                road,
                pos,
                heading,
                speed,
                target_lane_index=(*ROAD, int(tl)),
                target_speed=float(ts),
                enable_lane_change=bool(sv.get("enable_lane_change", True)),
            )
            # Constructor arguments go through `x or default`: set the exact values after.
            v.target_lane_index = (*ROAD, int(tl))
            v.target_speed = float(ts)
            v.DELTA = float(sv.get("delta", IDMVehicle.DELTA))
            if sv.get("timer") is not None:
                v.timer = float(sv["timer"])
        v.lane_index = (*ROAD, int(sv["lane_index"]))
        v.lane = road.network.get_lane(v.lane_index)
        v.crashed = bool(sv.get("crashed", False))
        imp = sv.get("impact")
        v.impact = None if imp is None else np.array(imp, dtype=np.float64)
        a = sv.get("action", [0.0, 0.0])
        v.action = {"acceleration": float(a[0]), "steering": float(a[1])}
        vehicles.append(v)
    assert ego is not None, "scene without ego"
    road.vehicles = vehicles
    env.controlled_vehicles = [ego]
    env.time = float(scene.get("time", 0.0))
    env.steps = int(scene.get("frames", 0))


def dump_state(env, step: int, obs, terminated=False, truncated=False) -> dict:
    return {
        "step": step,
        "time": float(env.time),
        "vehicles": [
            {
                "x": float(v.position[0]),
                "y": float(v.position[1]),
                "heading": float(v.heading),
                "speed": float(v.speed),
                "crashed": bool(v.crashed),
                "lane_index": int(v.lane_index[2]),
            }
            for v in env.road.vehicles
        ],
        "obs": [float(x) for x in np.asarray(obs, dtype=np.float32).ravel()],
        "terminated": bool(terminated),
        "truncated": bool(truncated),
    }


def unsafe_rule(env):
    """examples/python/env_server.py's `--unsafe highway` rule (the paper's criterion computed
    on highway-env's observation), so the parity test also checks it against rci's own."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "python"))
    import env_server

    return env_server.unsafe_rule("highway", env)[3]


def run(scene: dict, actions: list) -> dict:
    env = make_env(lanes_count=scene["road"]["lanes_count"])
    env.reset(seed=0)
    load_scene(env, scene)
    rule = unsafe_rule(env)
    steps = [dump_state(env, 0, env.observation_type.observe())]
    for k, a in enumerate(actions):
        obs, _reward, terminated, truncated, info = env.step(np.asarray(a, dtype=np.float32))
        dump = dump_state(env, k + 1, obs, terminated, truncated)
        unsafe, margin = rule(np.asarray(obs, dtype=np.float32).ravel(), info)
        dump["unsafe_event"] = bool(unsafe)
        # rci's "no vehicle observed" is f32::MAX (JSON has no infinity)
        dump["hazard_margin"] = float(margin) if np.isfinite(margin) else float(np.finfo(np.float32).max)
        steps.append(dump)
    return {"steps": steps}


def cmd_gen(args) -> None:
    out = Path(args.dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(12345)
    jobs = [(s, True) for s in args.traffic_seeds] + [(s, False) for s in args.alone_seeds]
    n = 0
    for seed, traffic in jobs:
        for warmup in args.warmup:
            env = make_env()
            env.reset(seed=seed)
            if not traffic:
                env.road.vehicles = [env.vehicle]
            for _ in range(warmup):
                env.step(np.zeros(2, dtype=np.float32))
            scene = env_to_scene(env)
            tag = "traffic" if traffic else "alone"
            acts = {
                "random": rng.uniform(-1, 1, size=(args.steps, 2)).astype(np.float32),
                "const": np.tile(np.array([0.6, 0.0], dtype=np.float32), (args.steps, 1)),
            }
            for kind, a in acts.items():
                name = f"{tag}_s{seed}_w{warmup}_{kind}"
                (out / f"{name}.scene.json").write_text(json.dumps(scene, indent=1))
                (out / f"{name}.actions.json").write_text(json.dumps([[float(x) for x in r] for r in a]))
                n += 1
    print(f"wrote {n} scenes to {out}")


def _run_one(path: str) -> str:
    p = Path(path)
    stem = p.name[: -len(".scene.json")]
    scene = json.loads(p.read_text())
    actions = json.loads((p.parent / f"{stem}.actions.json").read_text())
    dump = run(scene, actions)
    (p.parent / f"{stem}.py.json").write_text(json.dumps(dump))
    return stem


def cmd_run_dir(args) -> None:
    paths = sorted(str(p) for p in Path(args.dir).glob("*.scene.json"))
    if args.missing:
        paths = [p for p in paths if not Path(p[: -len(".scene.json")] + ".py.json").exists()]
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        for stem in ex.map(_run_one, paths):
            print("done", stem, flush=True)


def cmd_run(args) -> None:
    scene = json.loads(Path(args.scene).read_text())
    actions = json.loads(Path(args.actions).read_text())
    Path(args.out).write_text(json.dumps(run(scene, actions)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gen")
    g.add_argument("--dir", required=True)
    g.add_argument("--traffic-seeds", type=int, nargs="*", default=[0, 1, 2, 3])
    g.add_argument("--alone-seeds", type=int, nargs="*", default=[0, 1])
    g.add_argument("--warmup", type=int, nargs="*", default=[0, 5])
    g.add_argument("--steps", type=int, default=40)
    r = sub.add_parser("run")
    r.add_argument("--scene", required=True)
    r.add_argument("--actions", required=True)
    r.add_argument("--out", required=True)
    d = sub.add_parser("run-dir")
    d.add_argument("--dir", required=True)
    d.add_argument("--jobs", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    d.add_argument("--missing", action="store_true", help="only scenes without a .py.json dump")
    args = ap.parse_args()
    {"gen": cmd_gen, "run": cmd_run, "run-dir": cmd_run_dir}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
