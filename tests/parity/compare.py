#!/usr/bin/env python3
"""Compare highway-env dumps (<name>.py.json) with Rust dumps (<name>.rs.json) in a directory.

Prints, per group (traffic / alone x random / const actions), the largest absolute deviation
over all vehicles and scenes of position (x, y), heading and speed, and of the observation,
after 1, 10 and 40 steps, plus crash-flag mismatches; then, per scene, the first step where
a position differs by more than --tol and the vehicle concerned.

  python tests/parity/compare.py --dir out/parity [--tol 1e-6] [--steps 1 10 40]
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def load(p: Path) -> list[dict]:
    return json.loads(p.read_text())["steps"]


def step_dev(a: dict, b: dict) -> dict:
    va, vb = a["vehicles"], b["vehicles"]
    assert len(va) == len(vb)
    pos = max((max(abs(x["x"] - y["x"]), abs(x["y"] - y["y"])) for x, y in zip(va, vb)), default=0.0)
    hd = max((abs(x["heading"] - y["heading"]) for x, y in zip(va, vb)), default=0.0)
    sp = max((abs(x["speed"] - y["speed"]) for x, y in zip(va, vb)), default=0.0)
    crash = sum(x["crashed"] != y["crashed"] for x, y in zip(va, vb))
    lane = sum(x["lane_index"] != y["lane_index"] for x, y in zip(va, vb))
    oa = np.asarray(a["obs"], dtype=np.float32).astype(np.float64)
    ob = np.asarray(b["obs"], dtype=np.float32).astype(np.float64)
    obs = float(np.max(np.abs(oa - ob))) if oa.size else 0.0
    flags = (a["terminated"] != b["terminated"]) + (a["truncated"] != b["truncated"])
    return {"pos": pos, "heading": hd, "speed": sp, "obs": obs, "crash": crash, "lane": lane, "flags": flags}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", required=True)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--steps", type=int, nargs="*", default=[1, 10, 40])
    args = ap.parse_args()
    d = Path(args.dir)
    groups: dict[tuple[str, str], dict[int, dict]] = defaultdict(lambda: defaultdict(lambda: defaultdict(float)))
    counts: dict[tuple[str, str], int] = defaultdict(int)
    firsts = []
    for py in sorted(d.glob("*.py.json")):
        stem = py.name[: -len(".py.json")]
        rs = d / f"{stem}.rs.json"
        if not rs.exists():
            print(f"missing Rust dump for {stem}")
            continue
        a, b = load(py), load(rs)
        assert len(a) == len(b), stem
        tag = stem.split("_")[0]
        kind = stem.split("_")[-1]
        key = (tag, kind)
        counts[key] += 1
        for k in args.steps:
            if k < len(a):
                dev = step_dev(a[k], b[k])
                g = groups[key][k]
                for m, v in dev.items():
                    g[m] = max(g[m], v) if m not in ("crash", "lane", "flags") else g[m] + v
        first = None
        for k in range(len(a)):
            va, vb = a[k]["vehicles"], b[k]["vehicles"]
            devs = [max(abs(x["x"] - y["x"]), abs(x["y"] - y["y"])) for x, y in zip(va, vb)]
            if devs and max(devs) > args.tol:
                i = int(np.argmax(devs))
                first = (k, i, devs[i], va[i], vb[i])
                break
        firsts.append((stem, first))
    hdr = f"{'group':<16}{'n':>3}{'step':>6}{'pos [m]':>11}{'heading':>11}{'speed':>11}{'obs':>11}{'crash!=':>8}{'lane!=':>7}{'flags!=':>8}"
    print(hdr)
    print("-" * len(hdr))
    for key in sorted(groups):
        for k in args.steps:
            g = groups[key].get(k)
            if g is None:
                continue
            print(
                f"{key[0] + '/' + key[1]:<16}{counts[key]:>3}{k:>6}{g['pos']:>11.2e}{g['heading']:>11.2e}"
                f"{g['speed']:>11.2e}{g['obs']:>11.2e}{int(g['crash']):>8}{int(g['lane']):>7}{int(g['flags']):>8}"
            )
    print()
    print(f"first step with a position deviation > {args.tol:g}:")
    for stem, first in firsts:
        if first is None:
            print(f"  {stem:<28} none")
        else:
            k, i, dev, va, vb = first
            print(f"  {stem:<28} step {k:>2}, vehicle {i:>2}: {dev:.2e} m (py lane {va['lane_index']} crashed {va['crashed']}; rs lane {vb['lane_index']} crashed {vb['crashed']})")


if __name__ == "__main__":
    main()
