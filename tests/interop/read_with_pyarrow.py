#!/usr/bin/env python3
"""Read an RCI dataset (services/rci-data) with nothing but pyarrow and pandas.

Usage: python3 tests/interop/read_with_pyarrow.py DATASET.parquet

Checks the column names, types and nullability against services/rci-data/SCHEMA.md,
the row count, the `rci.dataset` / `rci.stats` metadata JSON, and that the stop labels are
consistent episode by episode; prints a short summary. Exits 1 on any failed check and
2 on bad usage.
"""

import json
import sys

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

SCALARS = [
    ("episode_id", pa.uint64(), False),
    ("step", pa.uint32(), False),
    ("policy", pa.dictionary(pa.int32(), pa.string()), False),
    ("reward", pa.float32(), False),
    ("cost", pa.float32(), False),
    ("terminated", pa.bool_(), False),
    ("truncated", pa.bool_(), False),
    ("stopped", pa.bool_(), False),
    ("gt_unsafe", pa.bool_(), False),
    ("gt_margin", pa.float32(), False),
    ("episode_label", pa.float32(), False),
    ("raw_len", pa.uint32(), False),
    ("true_first_unsafe", pa.uint32(), True),
    ("stop_index", pa.uint32(), True),
]
PER_EPISODE = ["policy", "episode_label", "raw_len", "true_first_unsafe", "stop_index"]


class CheckFailed(Exception):
    pass


def check(cond, msg):
    if not cond:
        raise CheckFailed(msg)


# Vectors wider than this are one fixed-size-list column (format 3, SCHEMA.md).
WIDE_VECTOR_DIM = 256


def expected_columns(obs_dim, act_dim):
    cols = list(SCALARS)
    for prefix, dim in (("obs_", obs_dim), ("next_obs_", obs_dim), ("act_", act_dim)):
        if dim > WIDE_VECTOR_DIM:
            item = pa.field("item", pa.float32(), nullable=False)
            cols.append((prefix.rstrip("_"), pa.list_(item, dim), False))
        else:
            cols += [(f"{prefix}{j}", pa.float32(), False) for j in range(dim)]
    return cols


def vectors(table, df, prefix, dim):
    """A vector as a (rows, dim) float32 matrix, from either layout."""
    if dim > WIDE_VECTOR_DIM:
        flat = table.column(prefix.rstrip("_")).combine_chunks().flatten().to_numpy()
        return flat.reshape(-1, dim)
    if not len(df):
        return np.zeros((0, dim), np.float32)
    return np.column_stack([df[f"{prefix}{j}"].to_numpy() for j in range(dim)])


def run(path):
    table = pq.read_table(path)
    md = pq.read_metadata(path).metadata or {}  # the Parquet key-value metadata
    check(b"rci.dataset" in md, "no `rci.dataset` key in the file metadata")
    schema_md = table.schema.metadata or {}
    check(schema_md.get(b"rci.dataset") == md[b"rci.dataset"],
          "table.schema.metadata lacks the `rci.dataset` JSON of the file metadata")
    meta = json.loads(md[b"rci.dataset"])
    wide = any(d > WIDE_VECTOR_DIM for d in (meta.get("obs_dim", 0), meta.get("act_dim", 0)))
    want_version = 3 if wide else 2
    check(meta.get("format_version") == want_version,
          f"format_version is {meta.get('format_version')!r}, expected {want_version}")
    for key in ("env", "env_config", "policy_mix", "labeler", "seed", "episodes", "obs_dim",
                "act_dim", "created_by", "versions", "extra"):
        check(key in meta, f"rci.dataset lacks `{key}`")
    stats = json.loads(md[b"rci.stats"]) if b"rci.stats" in md else None
    obs_dim, act_dim = meta["obs_dim"], meta["act_dim"]

    # schema: names in order, types, nullability
    want = expected_columns(obs_dim, act_dim)
    names = table.schema.names
    check(names == [n for n, _, _ in want],
          f"columns differ: missing {sorted(set(n for n, _, _ in want) - set(names))}, "
          f"unexpected {sorted(set(names) - set(n for n, _, _ in want))}")
    for name, typ, nullable in want:
        field = table.schema.field(name)
        check(field.type == typ, f"column `{name}` has type {field.type}, expected {typ}")
        check(field.nullable == nullable, f"column `{name}` nullable={field.nullable}, expected {nullable}")
        if not nullable:
            check(table.column(name).null_count == 0, f"column `{name}` has nulls")

    if stats is not None:
        check(table.num_rows == stats["all"]["steps"],
              f"{table.num_rows} rows, rci.stats says {stats['all']['steps']} steps")

    df = table.to_pandas()
    check(len(df) == table.num_rows, "pandas lost rows")
    ids = df["episode_id"]
    starts = ids.ne(ids.shift())
    n_episodes = int(starts.sum()) if len(df) else 0
    check(n_episodes == ids.nunique(), "episode rows are not contiguous")
    check(n_episodes == meta["episodes"], f"{n_episodes} episodes, rci.dataset says {meta['episodes']}")
    if stats is not None:
        check(n_episodes == stats["all"]["episodes"], "episode count disagrees with rci.stats")

    # dense ground truth: where the margin is known, it is negative exactly on unsafe steps
    known = df["gt_margin"].notna()
    check(((df["gt_margin"][known] < 0) == df["gt_unsafe"][known]).all(),
          "gt_margin < 0 disagrees with gt_unsafe")

    g = df.groupby("episode_id", sort=False, observed=True)
    check((g.cumcount().to_numpy() == df["step"].to_numpy()).all(), "steps are not 0, 1, 2, ... per episode")
    for col in PER_EPISODE:
        check((g[col].nunique(dropna=False) == 1).all(), f"`{col}` varies within an episode")

    ep = g.agg(
        length=("step", "size"),
        raw_len=("raw_len", "first"),
        stop_index=("stop_index", "first"),
        label=("episode_label", "first"),
        cost_ones=("cost", lambda c: int((c == 1).sum())),
        cost_sum=("cost", "sum"),
        stops=("stopped", "sum"),
    )
    last = df[ids.ne(ids.shift(-1))].set_index("episode_id")
    stopped = ep["stop_index"].notna()
    check((ep["label"] == stopped.astype("float32")).all(), "episode_label disagrees with stop_index")
    check((ep["length"] <= ep["raw_len"]).all(), "an episode is longer than its raw_len")
    s, l = ep[stopped], last[stopped]
    check((s["cost_ones"] == 1).all() and (s["cost_sum"] == 1).all(),
          "a stopped episode does not have exactly one cost == 1")
    check((l["cost"] == 1).all() and l["stopped"].all(), "a stopped episode does not end at its stop with cost 1")
    check((s["stops"] == 1).all(), "a stopped episode has more than one stop flag")
    check((s["length"] == s["stop_index"] + 1).all(), "a stopped episode does not end at stop_index")
    safe = ep[~stopped]
    check((safe["cost_sum"] == 0).all() and (safe["stops"] == 0).all(), "a safe episode has a cost or a stop flag")

    # the vectors as plain numpy matrices
    obs = vectors(table, df, "obs_", obs_dim)
    act = vectors(table, df, "act_", act_dim)
    check(obs.shape == (len(df), obs_dim), f"observation matrix has shape {obs.shape}")
    check(np.isfinite(obs).all() and np.isfinite(act).all(), "non-finite observation or action")

    policies = df.groupby("policy", observed=True)["episode_id"].nunique().to_dict()
    print(f"{path}: {len(df)} rows, {n_episodes} episodes "
          f"({int(stopped.sum())} stopped, {int((~stopped).sum())} safe), env {meta['env']!r}, "
          f"obs {obs.shape} {obs.dtype}, act {act.shape}, policies {policies}, "
          f"created by {meta['created_by']}, pandas {pd.__version__}, pyarrow {pa.__version__}: OK")


def main(argv):
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    try:
        run(argv[1])
    except CheckFailed as e:
        print(f"{argv[1]}: FAILED: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
