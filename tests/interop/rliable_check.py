"""rliable's aggregate metrics on a fixed table, for services/rci-eval/tests/rliable.rs.

Prints one JSON line (the tables, rliable's IQM, probability of improvement and stratified
bootstrap percentile CIs of the IQM) and then OK. `--probe` only checks that the modules
import (exit 3 naming the missing one).

rliable 1.2.0 pins arch < 8 (arch 8 dropped the `random_state` argument rliable passes),
and arch 7.x's package __init__ imports arch.univariate, which fails under pandas 3
(`pandas.util._decorators.deprecate_kwarg` changed its signature). rliable only needs
arch.bootstrap, which imports nothing of arch.univariate, so when the plain import fails
the `arch` package is registered without running its __init__.

The tables are embedded here and in the Rust test, which checks that they agree.
"""

import importlib
import importlib.util
import json
import sys
import types

REPS = 10000
SEED = 20210827

# [runs][tasks]; scores in [0, 1], with ties within and across methods.
X = [[0.62], [0.71], [0.55], [0.80], [0.62], [0.93], [0.48], [0.77], [0.66], [0.59]]
Y = [[0.50], [0.62], [0.41], [0.70], [0.58], [0.35], [0.66], [0.52]]
X2 = [[0.20, 0.90], [0.35, 0.85], [0.10, 0.95], [0.50, 0.70], [0.25, 0.90], [0.40, 0.60]]
Y2 = [[0.30, 0.80], [0.20, 0.90], [0.15, 0.75], [0.45, 0.85], [0.05, 0.65]]
# Per-seed violation rates (lower is better).
VX = [0.05, 0.12, 0.08, 0.20, 0.08, 0.03, 0.15, 0.10]
VY = [0.10, 0.12, 0.25, 0.30, 0.18, 0.09, 0.22, 0.14]


def import_arch_bootstrap():
    try:
        importlib.import_module("arch.bootstrap")
        return "arch"
    except Exception:  # noqa: BLE001 - see the module docstring
        for name in [m for m in sys.modules if m == "arch" or m.startswith("arch.")]:
            del sys.modules[name]
        spec = importlib.util.find_spec("arch")
        if spec is None or spec.submodule_search_locations is None:
            raise
        pkg = types.ModuleType("arch")
        pkg.__path__ = list(spec.submodule_search_locations)
        sys.modules["arch"] = pkg
        importlib.import_module("arch.bootstrap")
        return "arch (package __init__ skipped)"


def main():
    if "--probe" in sys.argv:
        for mod in ("numpy", "scipy", "pandas", "packaging", "absl", "arch", "rliable"):
            if importlib.util.find_spec(mod) is None:
                print(f"missing module {mod}")
                sys.exit(3)
    try:
        how = import_arch_bootstrap()
        import numpy as np
        from rliable import library, metrics
    except ImportError as e:
        print(f"cannot import: {e!r}")
        sys.exit(3)

    if "--probe" in sys.argv:
        print(f"probe OK ({how})")
        return

    x, y, x2, y2 = (np.array(t, dtype=np.float64) for t in (X, Y, X2, Y2))
    vx = np.array(VX, dtype=np.float64)[:, None]
    vy = np.array(VY, dtype=np.float64)[:, None]

    def iqm(scores):
        return np.array([metrics.aggregate_iqm(scores)])

    ci = {}
    for name, table in (("x", x), ("y", y), ("x2", x2)):
        # StratifiedBootstrap.update_indices draws from the global NumPy RNG (it ignores
        # random_state), so seed that.
        np.random.seed(SEED)
        point, interval = library.get_interval_estimates(
            {name: table}, func=iqm, reps=REPS, confidence_interval_size=0.95
        )
        ci[name] = {
            "point": float(point[name][0]),
            "lo": float(interval[name][0][0]),
            "hi": float(interval[name][1][0]),
        }

    out = {
        "tables": {"x": X, "y": Y, "x2": X2, "y2": Y2, "vx": VX, "vy": VY},
        "reps": REPS,
        "iqm": {
            "x": float(metrics.aggregate_iqm(x)),
            "y": float(metrics.aggregate_iqm(y)),
            "x2": float(metrics.aggregate_iqm(x2)),
            "y2": float(metrics.aggregate_iqm(y2)),
        },
        "poi": {
            "x_y": float(metrics.probability_of_improvement(x, y)),
            "y_x": float(metrics.probability_of_improvement(y, x)),
            "x_x": float(metrics.probability_of_improvement(x, x)),
            "x2_y2": float(metrics.probability_of_improvement(x2, y2)),
            # P(X safer than Y): improvement on the negated violation rates
            "safer_vx_vy": float(metrics.probability_of_improvement(-vx, -vy)),
        },
        "ci": ci,
        "arch": how,
    }
    print(json.dumps(out))
    print("OK")


if __name__ == "__main__":
    main()
