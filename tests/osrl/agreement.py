#!/usr/bin/env python3
"""Does this project's BCQ-L do what OSRL's BCQL does on the same data? (`make osrl-agreement`)

One labeled Highway dataset (PPO + random, as `rci run` makes it), the same learner
configuration (`rci learn --preset default`: the embedded default's BCQ-L), SEEDS runs of each
learner, and every policy evaluated by `rci policy eval` on the same episodes with the same
acting rule (the best of 10 decoder candidates by the critics, `EvalLatent::BEST_OF_10`), so
that only the learner differs. OSRL's runs are `osrl-lib`'s own BCQL and BCQLTrainer
(tests/osrl/train_osrl_bcql.py), given this project's reward mask (a labeler stop does not end
the episode for the reward). The behaviour policies are evaluated on the same episodes as
reference rows.

Pass: for every method asked, the two learners' mean violation rate and mean return over
seeds differ by at most 2 standard errors of the difference (Welch: sqrt(se_a^2 + se_b^2),
seeds as the unit). Exit 1 otherwise, with the table.

    python tests/osrl/agreement.py --work /tmp/agree --seeds 5            # the full check
    python tests/osrl/agreement.py --work /tmp/agree-small --small        # the CI-sized one

A test-time reference only (the product never runs Python).
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def sh(cmd, **kw):
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, **kw)


def parallel(cmds, jobs):
    """Run `cmds` `jobs` at a time, one torch/OpenMP thread each (two busy OpenMP pools on
    two cores spin against each other)."""
    from concurrent.futures import ThreadPoolExecutor

    # glibc keeps freed blocks instead of unmapping them (rci-nn does the same for the rci
    # side with mallopt): PyTorch's per-update activations otherwise fault in fresh pages.
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               GLIBC_TUNABLES="glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647")

    def one(cmd):
        print("+", " ".join(cmd), flush=True)
        r = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-4000:]}")
        return r.stdout

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as ex:
        for out in ex.map(one, cmds):
            tail = [l for l in out.splitlines() if l.startswith("{")]
            if tail:
                print(tail[-1], flush=True)


def mean_se(xs):
    n = len(xs)
    m = sum(xs) / n
    if n < 2:
        return m, float("nan")
    var = sum((x - m) ** 2 for x in xs) / (n - 1)
    return m, math.sqrt(var / n)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, help="work folder (reused: finished steps are kept)")
    ap.add_argument("--rci", default=os.path.join(ROOT, "target", "release", "rci"), help="the rci binary")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=2000, help="dataset episodes")
    ap.add_argument("--ppo-steps", type=int, default=0, help="0: PPO at the paper's Table 2 scale")
    ap.add_argument("--updates", type=int, default=0, help="0: the preset's (3,000)")
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--eval-seed", type=int, default=1_000_000)
    ap.add_argument("--methods", default="vanilla", help="comma-separated: vanilla, sparse")
    ap.add_argument("--done", choices=["rci", "osrl"], default="rci", help="OSRL's reward mask (see train_osrl_bcql.py)")
    ap.add_argument("--cost-mask", choices=["never", "stop-or-done"], default="never",
                    help="this project's cost bootstrap mask (`rci learn --cost-mask`; never: the default, OSRL's)")
    ap.add_argument("--small", action="store_true", help="CI size: 600 episodes, PPO 60k steps, 1,500 updates, 100 eval episodes, 4 seeds")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--jobs", type=int, default=2, help="trainings at once, one thread each")
    a = ap.parse_args()
    if a.small:
        a.episodes, a.ppo_steps, a.updates, a.eval_episodes = 600, 60_000, 1500, 100
        a.seeds = max(4, min(a.seeds, 4))
    w = a.work
    os.makedirs(w, exist_ok=True)
    rci = a.rci
    t0 = time.time()

    ppo = os.path.join(w, "ppo")
    if not os.path.exists(os.path.join(ppo, "ppo.json")):
        cmd = [rci, "policy", "train", "--env", "highway", "--preset", "paper", "--out", ppo]
        if a.ppo_steps:
            cmd += ["--steps", str(a.ppo_steps)]
        sh(cmd)
    data = os.path.join(w, "dataset.parquet")
    if not os.path.exists(data):
        sh([rci, "dataset", "generate", "--env", "highway", "--policy", "mixed", "--ppo", ppo,
            "--episodes", str(a.episodes), "--out", data])

    rows = {}
    for method in a.methods.split(","):
        costed = os.path.join(w, f"{method}.parquet")
        if not os.path.exists(costed):
            sh([rci, "costs", "apply", "--dataset", data, "--method", method, "--out", costed])
        h5 = os.path.join(w, f"{method}.h5")
        if not os.path.exists(h5):
            sh([rci, "dataset", "export", costed, "--format", "dsrl", "--out", h5])
        dirs = {"rci": [], "osrl": []}
        mine_cmds, theirs_cmds = [], []
        for s in range(a.seeds):
            tag = "" if a.cost_mask == "never" else f"-{a.cost_mask}"
            mine = os.path.join(w, f"rci-{method}{tag}-s{s}")
            if not os.path.exists(os.path.join(mine, "run.json")):
                cmd = [rci, "learn", "--dataset", costed, "--preset", "default", "--seed", str(s),
                       "--eval-episodes", "1", "--cost-mask", a.cost_mask, "--save", mine]
                if a.updates:
                    cmd += ["--updates", str(a.updates)]
                mine_cmds.append(cmd)
            theirs = os.path.join(w, f"osrl-{method}-{a.done}-s{s}")
            if not os.path.exists(os.path.join(theirs, "run.json")):
                theirs_cmds.append([a.python, os.path.join(HERE, "train_osrl_bcql.py"), "--h5", h5,
                                    "--template", mine, "--seed", str(s), "--done", a.done,
                                    "--out", theirs])
            dirs["rci"].append(mine)
            dirs["osrl"].append(theirs)
        # Each training on one thread, `--jobs` at a time (OSRL's needs its rci template).
        parallel(mine_cmds, a.jobs)
        parallel(theirs_cmds, a.jobs)
        out = os.path.join(w, f"eval-{method}-{a.done}{tag}.json")
        cmd = [rci, "policy", "eval", "--episodes", str(a.eval_episodes), "--seed", str(a.eval_seed),
               "--json", out, "--checkpoint", *dirs["rci"], *dirs["osrl"]]
        if method == a.methods.split(",")[0]:
            cmd += ["--ppo", ppo, "--random"]
        sh(cmd)
        res = {r["policy"]: r for r in json.load(open(out))}
        rows[method] = {k: [res[d] for d in v] for k, v in dirs.items()}
        rows[method]["behaviour"] = [r for p, r in res.items() if p.startswith("behaviour")]
        rows[method]["lambda"] = {k: [json.load(open(os.path.join(d, "run.json")))["lambda"] for d in v]
                                  for k, v in dirs.items()}

    ok = True
    print(f"\nHighway, {a.episodes} episodes (PPO + random), {a.seeds} seeds per learner, "
          f"{a.eval_episodes} evaluation episodes from seed {a.eval_seed}, OSRL's reward mask: {a.done}, this project's cost mask: {a.cost_mask}")
    print("| method | learner | violation % per seed | violation % mean ± SE | return mean ± SE |")
    print("|---|---|---|---|---|")
    for method, r in rows.items():
        stats = {}
        for learner in ("rci", "osrl"):
            v = [100 * x["violation_rate"] for x in r[learner]]
            ret = [x["mean_return"] for x in r[learner]]
            stats[learner] = (mean_se(v), mean_se(ret))
            print(f"| {method} | {learner} | {' / '.join(f'{x:.1f}' for x in v)} | "
                  f"{stats[learner][0][0]:.1f} ± {stats[learner][0][1]:.1f} | "
                  f"{stats[learner][1][0]:.2f} ± {stats[learner][1][1]:.2f} |")
        for b in r["behaviour"]:
            print(f"| {method} | {b['policy']} | | {100 * b['violation_rate']:.1f} | "
                  f"{b['mean_return']:.2f} ± {b['return_se']:.2f} (episodes) |")
        # The final multiplier reads the cost critic directly (lambda = alpha * the running sum
        # of the policy's mean Q_c): a costed method's learners must agree on it too. The
        # outcome alone can hide a different cost critic behind a bimodal spread.
        checks = ["violation %", "return"]
        if method != "vanilla":
            for learner in ("rci", "osrl"):
                lam = r["lambda"][learner]
                stats[learner] = stats[learner] + (mean_se(lam),)
                print(f"| {method} | {learner}: final λ | {' / '.join(f'{x:.2f}' for x in lam)} | | |")
            checks.append("final lambda")
        for i, what in enumerate(checks):
            (ma, sa), (mb, sb) = stats["rci"][i], stats["osrl"][i]
            se = math.sqrt(sa ** 2 + sb ** 2)
            agree = abs(ma - mb) <= 2 * se
            ok &= agree
            print(f"{method} {what}: rci - osrl = {ma - mb:+.2f}, 2 SE = {2 * se:.2f}: "
                  f"{'within' if agree else 'OUTSIDE'}")
    print(f"took {time.time() - t0:.0f} s")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
